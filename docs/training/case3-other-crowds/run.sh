#!/usr/bin/env bash
# Case 3 only, on crowds no study chose on (evaluation seed 3): the preset and the switching study.
set -euo pipefail
cd /work/main
export PEDREG_EVAL_SEED=3 PEDREG_EVAL_CASES=3 PEDREG_EVAL_RUNS=10
source scripts/seeds-lib.sh
for study in cpu-swa40k-pilot-case-ratios75-30min cpu-swa40k-switch25-30min; do
  for s in 0 1 2; do
    from=runs/seeds/$study/seed-$s to=runs/case3-seed3/$study/seed-$s
    [ -e "$to/eval/results.csv" ] && continue
    mkdir -p "$to"
    for f in metrics.jsonl seconds-trained machine.txt machine-other.txt; do
      [ -e "$from/$f" ] && ln -sf "$PWD/$from/$f" "$to/$f"
    done
    last=$(ls -d "$from"/checkpoints/ckpt-* | sort | tail -1)
    echo "$(date -u +%T) $study seed $s: $last/average.safetensors"
    evaluate "$last/average.safetensors" "$to" --no-plots -q
  done
  report runs/case3-seed3/$study $study
done
