#!/usr/bin/env bash
# One-time (idempotent) set-up for pedreg on a fresh machine.
#
# Installs the libtorch that `tch` 0.27 links against (from the PyPI torch 2.15.0 wheel) into a
# Python environment outside the clone, so fresh clones reuse it, and points the repository at it
# through the `.libtorch` symlink that `.cargo/config.toml` names. protoc is vendored by the build
# (protoc-bin-vendored), so nothing else is needed for `cargo build`.
#
#   scripts/setup.sh          CPU-only torch (about 1.3 GB, default)
#   scripts/setup.sh --cuda   full CUDA torch with its nvidia-* wheels (about 5.3 GB)
#   scripts/setup.sh --python also a second environment with the full PyPI torch (importable from
#                             Python) plus grpcio, grpcio-tools, protobuf, safetensors, numpy, for
#                             examples/ (the Python client and the PyTorch reference benchmark);
#                             linked as .venv-python
#
# PEDREG_HOME (default ~/.cache/pedreg) says where the environments live.
set -euo pipefail

TORCH_VERSION=2.15.0
CUDA_WHEELS_VERSION=13.2.86
flavour=cpu
with_python=0
for arg in "$@"; do
  case "$arg" in
    --cuda) flavour=cuda ;;
    --cpu) flavour=cpu ;;
    --python) with_python=1 ;;
    -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
    *) echo "setup.sh: unknown option '$arg' (expected --cpu, --cuda or --python)" >&2; exit 2 ;;
  esac
done

repo=$(cd "$(dirname "$0")/.." && pwd)
home=${PEDREG_HOME:-$HOME/.cache/pedreg}
venv="$home/torch-$TORCH_VERSION-$flavour"
python=${PYTHON:-python3}

if [ ! -x "$venv/bin/python" ]; then
  echo "setup: creating Python environment $venv"
  mkdir -p "$home"
  "$python" -m venv "$venv"
fi
py="$venv/bin/python"
marker="$venv/.pedreg-ready"

if [ ! -f "$marker" ]; then
  "$py" -m pip install --quiet --disable-pip-version-check --no-warn-conflicts --upgrade pip
  if [ "$flavour" = cpu ]; then
    # libtorch_cpu.so needs only these two CUDA runtime libraries; skip the other nvidia-* wheels.
    "$py" -m pip install --quiet --disable-pip-version-check --no-warn-conflicts --no-deps \
      "torch==$TORCH_VERSION" \
      "nvidia-cuda-runtime==$CUDA_WHEELS_VERSION" "nvidia-cuda-cupti==$CUDA_WHEELS_VERSION"
  else
    "$py" -m pip install --quiet --disable-pip-version-check --no-warn-conflicts "torch==$TORCH_VERSION"
  fi
  # What the Python reference benchmark and the Python client example import.
  "$py" -m pip install --quiet --disable-pip-version-check --no-warn-conflicts \
    numpy safetensors grpcio grpcio-tools protobuf \
    filelock typing-extensions sympy networkx jinja2 fsspec
  touch "$marker"
fi

torch_dir=$("$py" - <<'PY'
import importlib.util, os
spec = importlib.util.find_spec("torch")
print(os.path.dirname(spec.origin))
PY
)
if [ ! -f "$torch_dir/lib/libtorch_cpu.so" ]; then
  echo "setup: $torch_dir/lib/libtorch_cpu.so is missing; remove $venv and rerun" >&2
  exit 1
fi
ln -sfn "$torch_dir" "$repo/.libtorch"
ln -sfn "$venv" "$repo/.venv"
echo "setup: libtorch $TORCH_VERSION ($flavour) at $torch_dir"
echo "setup: .libtorch and .venv in $repo point there; cargo build and cargo test now work"

if [ "$with_python" = 1 ]; then
  pyvenv="$home/python-torch-$TORCH_VERSION"
  if [ ! -x "$pyvenv/bin/python" ]; then
    echo "setup: creating Python environment $pyvenv"
    "$python" -m venv "$pyvenv"
  fi
  if [ ! -f "$pyvenv/.pedreg-ready-2" ]; then
    "$pyvenv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip
    "$pyvenv/bin/python" -m pip install --quiet --disable-pip-version-check \
      "torch==$TORCH_VERSION" numpy safetensors grpcio grpcio-tools protobuf kubernetes-validate
    "$pyvenv/bin/python" -c "import torch, grpc, grpc_tools, safetensors, numpy"
    touch "$pyvenv/.pedreg-ready-2"
  fi
  ln -sfn "$pyvenv" "$repo/.venv-python"
  echo "setup: Python with torch $TORCH_VERSION at $pyvenv (.venv-python)"
fi
