#!/usr/bin/env bash
# Smoke test of the image built by scripts/build-image.sh: the image's learner starts and answers
# Status, an actor from the same image feeds it over gRPC, and the learner's Status then counts that
# actor's transitions. Both containers use the host's network (loopback only).
#   scripts/image-smoke.sh [IMAGE]
set -euo pipefail
image=${1:-pedreg:latest}
name=pedreg-smoke-$$
# Raising rlimits is not permitted in some sandboxes: ask for what the tests need.
run_opts=(--network host --ulimit nofile=4096:4096 --ulimit nproc=4096:4096)
engine=(podman)
# crun refuses hosts with cgroup v1 controllers and a v2 entry ("hybrid"); runc runs there.
if ! podman run --rm "${run_opts[@]}" "$image" sim --help >/dev/null 2>&1; then
  engine=(podman --runtime runc --cgroup-manager cgroupfs)
  "${engine[@]}" run --rm "${run_opts[@]}" "$image" sim --help >/dev/null
  echo "image-smoke: crun cannot run containers here; using runc"
fi
cleanup() { "${engine[@]}" rm -f "$name-learner" >/dev/null 2>&1 || true; }
trap cleanup EXIT
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
addr=127.0.0.1:$port

"${engine[@]}" run -d --name "$name-learner" "${run_opts[@]}" "$image" \
  learner serve --preset cpu --listen "$addr" --insecure-no-auth --run-dir /tmp/run --prometheus "" \
  --set network.input_size=36 --set replay.frame.size=36 --set replay_source.shm=false \
  --set replay.min_size_to_sample=32 --set train.min_replay=32 --set evaluation.every_s=0 >/dev/null
status() { "${engine[@]}" run --rm "${run_opts[@]}" "$image" learner status --learner "$addr"; }
for _ in $(seq 60); do
  status >/dev/null 2>&1 && break
  sleep 2
done
status >/dev/null || { "${engine[@]}" logs "$name-learner" | tail -20; echo "image-smoke: FAILED: the learner never answered Status"; exit 1; }
echo "image-smoke: the image's learner answers Status on $addr"

"${engine[@]}" run --rm "${run_opts[@]}" "$image" \
  actor --count 1 --transport grpc --learner "$addr" --seconds 20 --max-episodes 2 --hang-timeout-s 60
after=$(status)
echo "$after"
if echo "$after" | grep -Eq 'actor 0: [1-9][0-9]* transitions'; then
  echo "image-smoke: passed: an actor from the image fed the image's learner"
else
  "${engine[@]}" logs "$name-learner" | tail -20
  echo "image-smoke: FAILED: no transitions from actor 0 in the learner's Status"; exit 1
fi
