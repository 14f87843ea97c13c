"""Uniform average of Q-network weights (SWA over saved iterates): average.py OUT IN..."""
import sys
from safetensors import safe_open
from safetensors.torch import save_file

out, ins = sys.argv[1], sys.argv[2:]
total, meta = None, None
for path in ins:
    with safe_open(path, "pt") as f:
        m = f.metadata()
        if meta is None:
            meta = m
        elif m != meta:
            sys.exit(f"{path}: another network than {ins[0]} ({m} against {meta})")
        t = {k: f.get_tensor(k).double() for k in f.keys()}
    total = t if total is None else {k: total[k] + t[k] for k in total}
save_file({k: (v / len(ins)).float().contiguous() for k, v in total.items()}, out, metadata=meta)
print(f"{out}: mean of {len(ins)}")
