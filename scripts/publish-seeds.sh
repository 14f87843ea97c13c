#!/usr/bin/env bash
# Copies what a seeds study (scripts/seeds.sh NAME ...) should keep into docs/training/NAME/: the
# report over the seeds, each seed's final evaluation (results.csv and .md) and training curve,
# the study's README.txt (its configuration) as configuration.txt. Checkpoints stay in runs/.
#   scripts/publish-seeds.sh NAME
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -eq 1 ] || { sed -n 2,5p "$0"; exit 2; }
from=runs/seeds/$1 to=docs/training/$1
[ -d "$from/report" ] || { echo "publish-seeds: no report in $from (has scripts/seeds.sh $1 finished?)"; exit 1; }
mkdir -p "$to"
cp -r "$from"/report/* "$to"/
cp "$from/README.txt" "$to/configuration.txt"
for seed in "$from"/seed-*; do
  s=$(basename "$seed")
  [ -e "$seed/eval/results.csv" ] || { echo "publish-seeds: $s has no evaluation"; exit 1; }
  cp "$seed/eval/results.csv" "$to/$s-results.csv"
  cp "$seed/eval/results.md" "$to/$s-results.md"
  [ -e "$seed/training-curve.png" ] && cp "$seed/training-curve.png" "$to/$s-training-curve.png"
done
ls "$to"
