"""The PyTorch reference for `learner bench`: the same double-DQN update of the paper network
(MSE weighted by importance weights of 1, Adam lr 1e-4 betas (0.9, 0.999) eps 1e-8, batch 32,
gamma 0.99) on random in-memory u8 batches, sampled and converted in the loop, loss, mean Q and
|TD error| read back every update (as the learner does).

    .venv-python/bin/python examples/reference_update.py --sizes 84,200 --updates 50

--threads sets torch's intra-op threads (0: torch's default, which is what `learner bench` uses
too: one per core); --adam picks PyTorch's Adam implementation: `default` (on the CPU the
single-tensor loop), `foreach` or `fused` (one kernel per parameter, PyTorch >= 2.4 on the CPU).
"""

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from qnet_torch import QNet, images_to_input, paper_config  # noqa: E402


def bench(size, batch, updates, device, adam="default", warm_up=5):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    n = 256
    obs = torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=gen)
    nxt = torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=gen)
    actions = torch.arange(n) % 4
    rewards = (torch.arange(n) % 7).float() * 0.5
    not_done = ((torch.arange(n) % 50) != 49).float()
    main = QNet(paper_config(size)).to(device)
    target = QNet(paper_config(size)).to(device)
    target.load_state_dict(main.state_dict())
    impl = {"default": {}, "foreach": {"foreach": True}, "fused": {"fused": True}}[adam]
    opt = torch.optim.Adam(main.parameters(), lr=1e-4, betas=(0.9, 0.999), eps=1e-8, **impl)
    gamma = 0.99

    def update():
        idx = torch.randint(0, n, (batch,))
        x = images_to_input(obs[idx].to(device))
        x1 = images_to_input(nxt[idx].to(device))
        a, r, nd = actions[idx].to(device), rewards[idx].to(device), not_done[idx].to(device)
        w = torch.ones(batch, device=device)
        with torch.no_grad():
            best = main(x1).argmax(1, keepdim=True)
            y = r + gamma * nd * target(x1).gather(1, best).squeeze(1)
        q = main(x).gather(1, a.unsqueeze(1)).squeeze(1)
        loss = (((q - y) ** 2) * w).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        td_abs = (y - q.detach()).abs().tolist()
        stats = torch.stack([loss.detach(), q.detach().mean()]).tolist()
        return stats[0], td_abs

    for _ in range(warm_up):
        update()
    start = time.perf_counter()
    for _ in range(updates):
        update()
    seconds = time.perf_counter() - start
    return updates / seconds, 1000 * seconds / updates


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--sizes", default="84,200")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--updates", type=int, default=50)
    p.add_argument("--device", default="auto")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--adam", choices=["default", "foreach", "fused"], default="default")
    args = p.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    print(f"pytorch reference: torch {torch.__version__}, batch {args.batch}, {args.updates} timed updates, "
          f"device {device}, {torch.get_num_threads()} threads, Adam {args.adam}")
    for size in [int(s) for s in args.sizes.split(",")]:
        rate, ms = bench(size, args.batch, args.updates, device, args.adam)
        print(f"  {size} px: {rate:.2f} updates/s ({ms:.1f} ms/update)")


if __name__ == "__main__":
    main()
