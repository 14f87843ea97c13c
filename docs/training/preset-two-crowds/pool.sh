#!/usr/bin/env bash
# The cpu preset's six seeds (0-2: cpu-swa40k-pilot-case-ratios75-30min, 3-5:
# cpu-swa40k-preset-seeds3to5-30min) scored on the crowds of evaluation seed 2 (each study's final
# evaluation), of seed 3 (docs/training/case1-other-crowds/run.sh's replays) and on both pooled
# (deploy pool-results: 20 runs per start), one report over the six seeds for each.
#   docs/training/preset-two-crowds/pool.sh OUT   (from the project's root)
set -euo pipefail
out=$1
source scripts/seeds-lib.sh
old=cpu-swa40k-pilot-case-ratios75-30min new=cpu-swa40k-preset-seeds3to5-30min
for s in 0 1 2 3 4 5; do
  study=$old seed3=(runs/case{1,2,3}-seed3/$old/seed-$s/eval)
  [ "$s" -lt 3 ] || study=$new seed3=(runs/all-seed3/$new/seed-$s/eval)
  from=runs/seeds/$study/seed-$s
  for crowds in seed2 seed3 pooled; do
    mkdir -p "$out/$crowds/seed-$s"
    link_training "$from" "$out/$crowds/seed-$s"
  done
  mkdir -p "$out/seed2/seed-$s/eval"
  cp "$from/eval/results.csv" "$out/seed2/seed-$s/eval/"
  # One case per replay: pooling them only puts the cases side by side.
  "$bin"/deploy pool-results --out "$out/seed3/seed-$s/eval" "${seed3[@]}" > /dev/null
  "$bin"/deploy pool-results --out "$out/pooled/seed-$s/eval" "$from/eval" "${seed3[@]}" > /dev/null
done
for crowds in seed2 seed3 pooled; do
  "$bin"/deploy seeds-report --out "$out/$crowds/report" "$out/$crowds"/seed-*
done
