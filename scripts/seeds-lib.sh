# Sourced by scripts/seeds.sh, scripts/select-best.sh and scripts/two-crowds.sh: one seed's
# final weights and evaluation, and the report over a study's seeds. Environment: PEDREG_MAPS
# (docs/hri), PEDREG_EVAL_RUNS (10), PEDREG_EVAL_CASES (1,2,3), PEDREG_BOUNDARY_STARTS (10),
# PEDREG_EVAL_RESOLUTION (unset: the checkpoint's input size), PEDREG_BASELINE (a published
# study to compare with), PEDREG_EVAL_SEED (0: the crowds and boundary starts of the final
# evaluation; set it to compare studies on crowds neither chose on), PEDREG_BIN (target/release:
# the binaries' folder), PEDREG_EVAL_SECONDS (unset: the paper's episodes; shorter ones only to
# check the pipeline quickly).
maps=${PEDREG_MAPS:-docs/hri}
bin=${PEDREG_BIN:-target/release}

# best SEED_DIR FIELD: a field of the seed's best.json (updates, score, seed, weights: the best
# in-training evaluation, as the learner records it); nothing when there is no best.json.
best() {
  python3 -c 'import json, sys
try:
    print(json.load(open(sys.argv[1] + "/best.json"))[sys.argv[2]])
except FileNotFoundError:
    pass' "$1" "$2"
}

# The final evaluation's settings a study records where they are set (seeds.sh refuses to resume
# a study with others; two-crowds.sh replays with them).
EVAL_SETTINGS="PEDREG_EVAL_RUNS PEDREG_EVAL_CASES PEDREG_BOUNDARY_STARTS PEDREG_EVAL_SECONDS
  PEDREG_EVAL_RESOLUTION"

# link_training FROM TO: links a seed's training record (what seeds-report reads beside an
# evaluation) from seed folder FROM into TO, for a report over evaluations made elsewhere.
link_training() {
  local f
  for f in metrics.jsonl seconds-trained machine.txt machine-other.txt; do
    [ ! -e "$1/$f" ] || ln -sf "$PWD/$1/$f" "$2/$f"
  done
}

# final_weights SEED_DIR SELECT: the weights a seed's final evaluation plays (SELECT last: the
# last checkpoint's average where it has one, else its main weights; best: best.json's).
final_weights() {
  if [ "$2" = best ]; then
    local weights
    weights=$(best "$1" weights)
    [ -n "$weights" ] || { echo "seeds: $1 has no best.json (no evaluation finished?)" >&2; return 1; }
    echo "$weights"
    return
  fi
  local last
  last=$(ls -d "$1"/checkpoints/ckpt-* | sort | tail -1)
  if [ -e "$last/average.safetensors" ]; then echo "$last/average.safetensors"; else echo "$last/main.safetensors"; fi
}

# evaluate WEIGHTS DIR [deploy eval flags...]: WEIGHTS against no robot and the maps' oracle,
# at seed PEDREG_EVAL_SEED (0), into DIR/eval (DIR/eval.partial until it is complete).
evaluate() {
  local weights=$1 dir=$2
  shift 2
  "$bin"/deploy eval --policy "checkpoint:$weights" --baselines none,oracle \
    ${PEDREG_EVAL_RESOLUTION:+--resolution "$PEDREG_EVAL_RESOLUTION"} \
    --hri-map "1:3=$maps/1-3/map.csv" --hri-map "2:1=$maps/2-1/map.csv" \
    --hri-map "5:1=$maps/5-1/map.csv" --hri-map "1:11=$maps/1-11-stride2/map.csv" \
    --hri-map "case3=$maps/case3-stride2/map.csv" --cases "${PEDREG_EVAL_CASES:-1,2,3}" \
    --runs "${PEDREG_EVAL_RUNS:-10}" --boundary-starts "${PEDREG_BOUNDARY_STARTS:-10}" \
    --seed "${PEDREG_EVAL_SEED:-0}" ${PEDREG_EVAL_SECONDS:+--seconds "$PEDREG_EVAL_SECONDS"} "$@" \
    --out "$dir/eval.partial"
  mv "$dir/eval.partial" "$dir/eval"
  # deploy eval named the folder it wrote, which is gone now.
  echo "seeds: evaluation complete in $dir/eval"
}

# report OUT NAME: the report over OUT's seeds, and with PEDREG_BASELINE its comparison.
report() {
  local out=$1 name=$2
  "$bin"/deploy seeds-report --out "$out/report" "$out"/seed-*
  if [ -n "${PEDREG_BASELINE:-}" ]; then
    local base
    base=$(basename "$PEDREG_BASELINE")
    "$bin"/deploy seeds-compare --baseline "$PEDREG_BASELINE"/seed-*-results.csv \
      --candidate "$out"/seed-* --baseline-name "$base" --candidate-name "$name" \
      --out "$out/report/against-$base"
  fi
}

# cpu_times: the cores' total and idle jiffies so far (/proc/stat), as "TOTAL IDLE".
cpu_times() {
  awk '/^cpu / {t = 0; for (i = 2; i <= 9; i++) t += $i; print t, $5 + $6}' /proc/stat
}

# other_work BEFORE AFTER: the % of the cores other work kept busy between two cpu_times, less
# the one thread of the probe that ran between them (0 on an idle host, up to 100 - 100/cores).
other_work() {
  echo "$1 $2 $(nproc)" | awk '{busy = 100 * (1 - ($4 - $2) / ($3 - $1)) - 100 / $5
    printf "%.0f\n", (busy > 0 ? busy : 0)}'
}
