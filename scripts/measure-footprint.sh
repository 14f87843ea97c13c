#!/usr/bin/env bash
# Memory footprint of a training run (issue 9: the figures behind deploy/k8s resource requests).
# Starts a release `learner serve --preset cpu` (training, Prometheus on) and `actor --count N
# --transport grpc` on loopback, as the Kubernetes manifests run them, and every 5 s prints one
# CSV row: seconds, replay size and bytes (from the learner's /metrics), the learner's RSS and
# peak RSS, the actor supervisor's RSS and the largest worker RSS (MiB, from /proc).
#
#   scripts/measure-footprint.sh [SECONDS] [ACTORS]   defaults: 300 2
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-300}
actors=${2:-2}
cargo build --release -q -p pedreg-learner -p pedreg-actor
run=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; sleep 1; rm -rf "$run"' EXIT
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
port=$(free_port)
prom=$(free_port)
target/release/learner serve --preset cpu --insecure-no-auth --listen "127.0.0.1:$port" \
  --run-dir "$run/run" --prometheus "127.0.0.1:$prom" --set replay_source.shm=false \
  >"$run/learner.log" 2>&1 &
learner=$!
sleep 2
kill -0 "$learner" 2>/dev/null || { cat "$run/learner.log" >&2; exit 1; }
RUST_LOG=warn target/release/actor --count "$actors" --learner "127.0.0.1:$port" \
  --transport grpc >"$run/actor.log" 2>&1 &
supervisor=$!

mib() { awk -v k="$2:" '$1 == k { printf "%.1f", $2 / 1024 }' "/proc/$1/status" 2>/dev/null || echo 0; }
metric() { curl -s "127.0.0.1:$prom/metrics" | awk -v k="$1" '$1 == k { print $2 }'; }
echo "seconds,replay_size,replay_mib,learner_rss_mib,learner_peak_mib,supervisor_rss_mib,worker_max_rss_mib"
start=$(date +%s)
while (($(date +%s) - start < seconds)); do
  sleep 5
  worker_max=0
  for pid in $(pgrep -P "$supervisor" || true); do
    rss=$(mib "$pid" VmRSS)
    worker_max=$(awk -v a="$worker_max" -v b="$rss" 'BEGIN { print (b > a) ? b : a }')
  done
  bytes=$(metric pedreg_replay_bytes)
  echo "$(($(date +%s) - start)),$(metric pedreg_replay_size),$(awk -v b="${bytes:-0}" 'BEGIN { printf "%.1f", b / 1048576 }'),$(mib "$learner" VmRSS),$(mib "$learner" VmHWM),$(mib "$supervisor" VmRSS),$worker_max"
done
