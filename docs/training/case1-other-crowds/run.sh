#!/usr/bin/env bash
# Studies' final averages replayed on crowds none was scored on (evaluation seed 3), some cases:
#   docs/training/case1-other-crowds/run.sh CASES OUT STUDY...   (from the project's root)
# case1-other-crowds: 1 runs/case1-seed3 with the preset's, the 0.6 and the switching study;
# case3-other-crowds: 3 runs/case3-seed3 with the preset's and the switching study;
# preset-two-crowds: 2 runs/case2-seed3 with the preset's, 1,2,3 runs/all-seed3 with its seeds 3-5.
set -euo pipefail
cases=$1 out=$2
shift 2
export PEDREG_EVAL_SEED=3 PEDREG_EVAL_CASES=$cases PEDREG_EVAL_RUNS=10
source scripts/seeds-lib.sh
for study in "$@"; do
  for from in runs/seeds/"$study"/seed-*; do
    s=${from##*seed-} to=$out/$study/seed-$s
    [ -e "$to/eval/results.csv" ] && continue
    mkdir -p "$to"
    link_training "$from" "$to"
    weights=$(final_weights "$from" last)
    echo "$(date -u +%T) $study seed $s: $weights"
    evaluate "$weights" "$to" --no-plots -q
  done
  report "$out/$study" "$study"
done
