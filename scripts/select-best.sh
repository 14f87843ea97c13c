#!/usr/bin/env bash
# Scores each seed of a finished study (scripts/seeds.sh NAME ...) by the weights of its best
# in-training evaluation instead of its last checkpoint, on crowds the choice was not made on.
# The learner records the best evaluation in the seed's best.json; for runs made before it did,
# the best is taken from metrics.jsonl by the same score (the mean % of the oracle over the
# evaluation's cases and starts). The chosen weights play `deploy eval` as seeds.sh does, at the
# first evaluation seed of 0, 1 that the in-training evaluation did not play (or at
# PEDREG_EVAL_SEED, which must not be that one), into runs/seeds/NAME-best/seed-N/
# (NAME-best-seedS/ with PEDREG_EVAL_SEED=S; with the seed's metrics.jsonl, for the time-to-90
# curves), then the report over the seeds. Resumable: an evaluated seed is skipped.
#   scripts/select-best.sh NAME
# Environment: as scripts/seeds.sh (PEDREG_EVAL_RUNS, PEDREG_BOUNDARY_STARTS, PEDREG_MAPS,
# PEDREG_BASELINE, PEDREG_EVAL_RESOLUTION, PEDREG_EVAL_SEED).
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -eq 1 ] || { sed -n 2,13p "$0"; exit 2; }
from=runs/seeds/$1 out=runs/seeds/$1-best${PEDREG_EVAL_SEED:+-seed$PEDREG_EVAL_SEED}
[ -d "$from/seed-0" ] || { echo "select-best: no study in $from"; exit 1; }
source scripts/seeds-lib.sh
mkdir -p "$out"
printf '%s\n' "$(cat "$from/README.txt")" "evaluated: the best in-training evaluation's weights (scripts/select-best.sh)" > "$out/README.txt"
for seed in "$from"/seed-*; do
  s=$(basename "$seed") dir=$out/$(basename "$seed")
  if [ -e "$dir/eval/results.csv" ]; then echo "select-best: $s already evaluated"; continue; fi
  mkdir -p "$dir"
  cp "$seed/metrics.jsonl" "$dir/"
  [ -e "$seed/training-curve.png" ] && cp "$seed/training-curve.png" "$dir/"
  if [ -e "$seed/best.json" ]; then
    updates=$(best "$seed" updates) score=$(best "$seed" score) played=$(best "$seed" seed)
  else
    # A run from before best.json: the best evaluation in metrics.jsonl by the same score (the
    # mean % of the oracle), played on evaluation seed 0.
    read -r updates score played < <(python3 - "$seed" <<'PY'
import json, sys, collections
seed = sys.argv[1]
shares = collections.defaultdict(list)
for line in open(f"{seed}/metrics.jsonl"):
    e = json.loads(line)
    if e.get("event") == "evaluation" and e.get("percent_of_oracle") is not None:
        shares[e["updates"]].append(e["percent_of_oracle"])
if not shares:
    sys.exit(f"select-best: {seed} has no in-training evaluation")
updates = max(shares, key=lambda u: sum(shares[u]) / len(shares[u]))
print(updates, round(sum(shares[updates]) / len(shares[updates]), 2), 0)
PY
    )
  fi
  heldout=0; [ "$played" = 0 ] && heldout=1
  heldout=${PEDREG_EVAL_SEED:-$heldout}
  if [ "$heldout" = "$played" ]; then
    echo "select-best: $s was chosen on seed $played; PEDREG_EVAL_SEED must be another seed"; exit 2
  fi
  weights=$seed/evaluations/$(printf '%012d' "$updates")/main.safetensors
  [ -e "$weights" ] || { echo "select-best: $weights is missing"; exit 1; }
  printf 'updates %s\nscore %s (mean %% of the oracle, evaluation seed %s)\nweights %s\nheld-out seed %s\n' \
    "$updates" "$score" "$played" "$weights" "$heldout" > "$dir/selected.txt"
  echo "select-best: $s, the evaluation at $updates updates ($score%), evaluated at seed $heldout"
  PEDREG_EVAL_SEED=$heldout evaluate "$weights" "$dir"
done
report "$out" "$1-best"
