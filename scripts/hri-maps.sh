#!/usr/bin/env bash
# The default calibration's HRI maps (docs/hri/; another calibration's go to docs/hri/<calibration>/): full 800 x 5 x 400 s maps at 1:3,
# 2:1 and 5:1; 1:11 and case 3 (600 s: 5:1, then 1:11 from 300 s) at stride 2. All five run at
# once, one thread each, so that each fills coarse-first (sim hri-map's order) and a stop leaves
# five complete coarser maps; running this again resumes every map where it stopped.
#   scripts/hri-maps.sh [CALIBRATION]   (at nice 19: other work on the machine goes first)
set -euo pipefail
cd "$(dirname "$0")/.."
cal=${1:-closed-v2}
cargo build --release -p pedreg-sim-cli
# The maps run a copy of the binary, so that rebuilding the workspace while they run (hours)
# cannot change the simulator under them halfway through a map.
sim=target/hri-maps/sim
mkdir -p target/hri-maps && cp target/release/sim "$sim"
out=docs/hri
[ "$cal" = closed-v2 ] || out=docs/hri/$cal
mkdir -p "$out"
run() { # NAME RATIO STRIDE SECONDS
  nice -n 19 "$sim" hri-map --calibration "$cal" --ratio "$2" --stride "$3" --seconds "$4" --threads 1 \
    --out "$out/$1" > "$out/$1.log" 2>&1
}
run 1-3 1:3 1 400 &
run 2-1 2:1 1 400 &
run 5-1 5:1 1 400 &
run 1-11-stride2 1:11 2 400 &
run case3-stride2 case3 2 600 &
wait
tail -n 14 "$out"/*.log
