#!/usr/bin/env bash
# CI check: start `learner serve` (cpu preset, tokens on, no data so the weights stay put), run
# examples/python_client.py against it with the robot token, stop the learner with SIGTERM.
# Needs `scripts/setup.sh --python` (the .venv-python environment).
set -euo pipefail
cd "$(dirname "$0")/.."
python=.venv-python/bin/python
[ -x "$python" ] || { echo "run scripts/setup.sh --python first" >&2; exit 2; }
cargo build -q -p pedreg-learner --bin learner
port=$("$python" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
run=$(mktemp -d)
export PEDREG_ACTOR_TOKEN=ci-actor-token PEDREG_ROBOT_TOKEN=ci-robot-token
target/debug/learner serve --preset cpu --listen "127.0.0.1:$port" --run-dir "$run" \
  --prometheus "" --device cpu --set replay_source.shm=false &
pid=$!
trap 'kill -TERM $pid 2>/dev/null || true; wait $pid 2>/dev/null || true; rm -rf "$run"' EXIT
"$python" examples/python_client.py --endpoint "127.0.0.1:$port" --token "$PEDREG_ROBOT_TOKEN"
