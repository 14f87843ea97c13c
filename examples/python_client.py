"""A Python client of `learner serve`: fetch the newest main weights over gRPC (grpcio), load the
safetensors blob into an equivalent PyTorch module, and check its Q-values against the learner's
own (`qnet`, through the Plan RPC) for the same image. Exit status 1 if they differ by 1e-5 or more.

    python examples/python_client.py --endpoint 127.0.0.1:50051 --token <robot or actor token>

Stubs are generated from proto/pedreg.proto with grpcio-tools at run time, into a temp dir.
"""

import argparse
import importlib
import os
import sys
import tempfile
import time
import zlib

import grpc
import safetensors.torch
import torch
from grpc_tools import protoc

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from qnet_torch import QNet, config_from_safetensors, images_to_input  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_stubs():
    out = tempfile.mkdtemp(prefix="pedreg-stubs-")
    proto_dir = os.path.join(REPO, "proto")
    args = ["protoc", f"-I{proto_dir}", f"--python_out={out}", f"--grpc_python_out={out}",
            os.path.join(proto_dir, "pedreg.proto")]
    if protoc.main(args) != 0:
        raise SystemExit("grpc_tools.protoc failed on proto/pedreg.proto")
    sys.path.insert(0, out)
    return importlib.import_module("pedreg_pb2"), importlib.import_module("pedreg_pb2_grpc")


def fetch_weights(stub, pb, metadata, kind=0, min_version=0):
    info, parts, size = None, [], 0
    for chunk in stub.GetWeights(pb.GetWeightsRequest(kind=kind, min_version=min_version), metadata=metadata):
        if chunk.HasField("info"):
            info, parts, size = chunk.info, [], 0
        assert chunk.offset == size, f"chunk at {chunk.offset}, expected {size}"
        parts.append(chunk.data)
        size += len(chunk.data)
        if chunk.last:
            break
    blob = b"".join(parts)
    assert len(blob) == info.total_bytes, "length differs from the header"
    assert zlib.crc32(blob) == info.crc32, "CRC-32 differs from the header"
    return info, blob


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--endpoint", default="127.0.0.1:50051")
    parser.add_argument("--token", default=os.environ.get("PEDREG_ROBOT_TOKEN"))
    parser.add_argument("--wait", type=float, default=120.0, help="seconds to wait for the server")
    args = parser.parse_args()
    pb, pb_grpc = load_stubs()
    channel = grpc.insecure_channel(args.endpoint)
    grpc.channel_ready_future(channel).result(timeout=args.wait)
    stub = pb_grpc.LearnerStub(channel)
    metadata = [("authorization", f"Bearer {args.token}")] if args.token else []

    deadline = time.time() + args.wait
    while True:
        try:
            info, blob = fetch_weights(stub, pb, metadata)
            break
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.UNAVAILABLE or time.time() > deadline:
                raise
            time.sleep(0.5)
    config = config_from_safetensors(blob)
    model = QNet(config)
    model.load_state_dict(safetensors.torch.load(blob))
    model.eval()
    print(f"weights version {info.version} ({len(blob)} bytes), network {config}")

    size, channels = config["input_size"], config["input_channels"]
    n = channels * size * size
    image = bytes((i * 31 + (i // size) * 7) % 256 for i in range(n))
    with torch.no_grad():
        x = images_to_input(torch.frombuffer(bytearray(image), dtype=torch.uint8).reshape(1, channels, size, size))
        q_torch = model(x)[0].tolist()
    frame = pb.Frame(channels=channels, height=size, width=size, data=image)
    plan = stub.Plan(pb.PlanRequest(image=frame), metadata=metadata)
    if plan.weights_version != info.version:
        raise SystemExit(f"the learner moved on ({info.version} -> {plan.weights_version}); rerun with training paused")
    diff = max(abs(a - b) for a, b in zip(q_torch, plan.q_values))
    print(f"PyTorch Q = {q_torch}")
    print(f"qnet    Q = {list(plan.q_values)}")
    print(f"max |difference| = {diff:.3g}")
    if diff >= 1e-5:
        raise SystemExit("Q-values differ by 1e-5 or more")
    print("python client: OK")


if __name__ == "__main__":
    main()
