#!/usr/bin/env bash
# Actor throughput (issue 6): environment steps per second per actor and in total for N actors,
# over shared memory and over gRPC, and where an actor's time goes. For each transport and N it
# starts a release `learner serve` (CPU preset, 84 px; training off via a huge train.min_replay,
# so the cores go to the actors), runs `actor --count N --duration-s D`, and prints the
# supervisor's JSON summary line.
#
# With TRAIN=1 the learner trains (from 200 transitions on) and publishes new weights every
# PUBLISH_EVERY (default 100) updates, so the summary's adoption_ms_* fields measure the policy
# lag in time: from the learner publishing weights to an actor acting with them (p50, p99, max).
# ACTOR_ARGS adds flags to the actors, e.g. ACTOR_ARGS="--shaping 0.5 --pilot-map 2:1=docs/hri/2-1/map.csv".
#
#   [TRAIN=1] scripts/bench-actors.sh [DURATION_S] [COUNTS] [TRANSPORTS]   defaults: 30 "1 2 4" "shm grpc"
set -euo pipefail
cd "$(dirname "$0")/.."
duration=${1:-30}
counts=${2:-1 2 4}
transports=${3:-shm grpc}
if [[ ${TRAIN:-0} == 1 ]]; then
  hold=(--set train.min_replay=200 --set replay.min_size_to_sample=200
    --set "server.publish_every=${PUBLISH_EVERY:-100}")
else
  hold=(--set train.min_replay=100000 --set replay.min_size_to_sample=100000)
fi
cargo build --release -q -p pedreg-learner -p pedreg-actor
run=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$run"' EXIT
for transport in $transports; do
  for n in $counts; do
    port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
    shm="pedreg-bench-$$-$transport-$n"
    target/release/learner serve --preset cpu --insecure-no-auth --listen "127.0.0.1:$port" --set evaluation.every_s=0 \
      --run-dir "$run/$transport-$n" --prometheus "" "${hold[@]}" \
      --set "replay_source.shm_service=$shm" \
      >"$run/learner-$transport-$n.log" 2>&1 &
    learner=$!
    sleep 2
    kill -0 "$learner" 2>/dev/null || { cat "$run/learner-$transport-$n.log" >&2; exit 1; }
    RUST_LOG=warn target/release/actor --count "$n" --learner "127.0.0.1:$port" \
      --transport "$transport" --shm-service "$shm" --duration-s "$duration" ${ACTOR_ARGS:-} \
      | grep '^{' | sed "s/^{/{\"transport\":\"$transport\",/"
    kill -TERM "$learner"; wait "$learner" 2>/dev/null || true
  done
done
