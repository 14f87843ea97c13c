#!/usr/bin/env bash
# K seeds of one training configuration, one after the other, each trained for a fixed wall time
# on both cores (the main job: learner serve with its actors), then evaluated with deploy eval
# against the HRI maps, then one report over the seeds (interquartile mean per case and start with
# its 95% stratified bootstrap interval, as % of the oracle's gain; the time-to-90% curves).
# Resumable: a seed whose evaluation exists is skipped; a seed cut off mid-training resumes.
#
#   scripts/seeds.sh NAME K MINUTES [learner serve flags...]
#   scripts/seeds.sh baseline 3 30
#   scripts/seeds.sh advantage 3 30 --set train.munchausen=0 --set train.advantage_learning=0.9
# Environment: PEDREG_EVAL_RUNS (10), PEDREG_EVAL_CASES (1,2,3), PEDREG_BOUNDARY_STARTS (10),
# PEDREG_MAPS (the default calibration's maps: docs/hri), PEDREG_ACTORS (2),
# PEDREG_EVAL_RESOLUTION (unset: the checkpoint's input size), PEDREG_BASELINE (a published
# study, e.g. docs/training/cpu-closed-v2-30min: the report is then also compared with its seeds),
# PEDREG_SELECT (last: the final checkpoint's policy, its weight average under
# train.average_from (the cpu preset's), else its main weights: docs/training/cpu-swa40k-30min;
# best: the weights of the best in-training evaluation, the final weights' included, as the
# seed's best.json records them, how the studies of 2026-12-17 to 2026-12-22 were scored),
# PEDREG_EVAL_SEED (0: the final evaluation's crowds; the in-training
# evaluation chooses on evaluation.seed, 1), PEDREG_BIN (the binaries' folder; unset: this script
# builds the release binaries and uses target/release), PEDREG_SEEDS_DIR (runs/seeds: where the
# studies go), PEDREG_LISTEN (127.0.0.1:50051: the learner's address), PEDREG_FIRST_SEED (0: the
# seeds are FIRST..FIRST+K-1, so a study can add seeds to a configuration's first ones).
# scripts/publish-seeds.sh NAME copies what the study keeps into docs/training/NAME.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 3 ] || { sed -n 2,24p "$0"; exit 2; }
name=$1 k=$2 minutes=$3 first=${PEDREG_FIRST_SEED:-0}
shift 3
case "$k$minutes$first" in
  *[!0-9]*) echo "seeds: K, MINUTES and PEDREG_FIRST_SEED must be whole numbers (got $k, $minutes, $first)"; exit 2;;
esac
source scripts/seeds-lib.sh
actors=${PEDREG_ACTORS:-2}
out=${PEDREG_SEEDS_DIR:-runs/seeds}/$name
mkdir -p "$out"
# A study resumes only with the settings it was started with (they are its record).
select=${PEDREG_SELECT:-last}
case "$select" in last|best) ;; *) echo "seeds: PEDREG_SELECT is last or best (got $select)"; exit 2;; esac
info=$(printf '%s\n' "configuration: $*" "minutes per seed: $minutes" "maps: $maps")
[ "$select" = last ] || info=$(printf '%s\n' "$info" "evaluated: $select")
[ "$first" = 0 ] || info=$(printf '%s\n' "$info" "seeds from: $first")
# Since 2026-12-17 the learner ends each seed itself and evaluates its final weights too.
info=$(printf '%s\n' "$info" "final weights evaluated: yes")
[ -z "${PEDREG_EVAL_SEED:-}" ] || info=$(printf '%s\n' "$info" "evaluation seed: $PEDREG_EVAL_SEED")
# The final evaluation's other settings, where they are set (a study resumes only with them).
for v in $EVAL_SETTINGS; do
  [ -z "${!v:-}" ] || info=$(printf '%s\n' "$info" "$v: ${!v}")
done
if [ -e "$out/README.txt" ] && [ "$(cat "$out/README.txt")" != "$info" ]; then
  echo "seeds: $out was started with other settings:"; cat "$out/README.txt"
  echo "(now: $*, $minutes min, $maps, evaluated: $select); give this study another NAME, or"
  echo "PEDREG_SELECT=best for a study scored by best.json (those of 2026-12-17 to 2026-12-22);"
  echo "one without 'final weights evaluated' ran under an older scripts/seeds.sh"; exit 2
fi
echo "$info" > "$out/README.txt"
[ -n "${PEDREG_BIN:-}" ] || cargo build --release -p pedreg-learner -p pedreg-actor -p pedreg-deploy
for s in $(seq "$first" $((first + k - 1))); do
  dir=$out/seed-$s
  if [ -e "$dir/eval/results.csv" ]; then echo "seeds: seed $s already evaluated"; continue; fi
  # The wall-time budget counts across resumes: what the seed has used is kept in its folder.
  used=$(cat "$dir/seconds-trained" 2>/dev/null || echo 0)
  # A run cut off without its shutdown (a machine stop) left training-started behind: what it
  # trained up to its last checkpoint counts, and the learner resumes from that checkpoint.
  if [ -e "$dir/training-started" ]; then
    cut_t0=$(cat "$dir/training-started")
    last=$(ls -d "$dir"/checkpoints/ckpt-*/state.json 2>/dev/null | sort | tail -1)
    saved=$([ -n "$last" ] && stat -c %Y "$last" || echo 0)
    [ "$saved" -le "$cut_t0" ] || used=$((used + saved - cut_t0))
    echo "seeds: seed $s was cut off; $used s of its budget used up to its last checkpoint"
    echo "$used" > "$dir/seconds-trained"
    rm "$dir/training-started"
  fi
  left=$((minutes * 60 - used))
  if [ "$left" -gt 0 ]; then
    # The host's speed varies: a short bench before the seed trains, on the idle machine, goes
    # in the report beside the seed's updates (deploy seeds-report reads machine.txt), with the
    # share of the cores other work kept busy meanwhile (machine-other.txt: the report flags a
    # probe that was not alone).
    mkdir -p "$dir"
    if [ ! -s "$dir/machine.txt" ]; then
      before=$(cpu_times)
      probe=$("$bin"/learner bench --sizes 84 --updates 100 --threads 1 -q |
        awk '$2 == "px:" {print $3}')
      other_work "$before" "$(cpu_times)" > "$dir/machine-other.txt"
      echo "$probe" > "$dir/machine.txt"
    fi
    echo "seeds: seed $s, training for $left s more (machine probe: $(cat "$dir/machine.txt") updates/s, other work $(cat "$dir/machine-other.txt" 2>/dev/null || echo ?)% of the cores)"
    t0=$(date +%s)
    echo "$t0" > "$dir/training-started"
    # The actors it spawns get --run-seed = train.seed: their crowds differ between seeds too.
    # The learner stops itself after `left` seconds and evaluates its final weights; the timeout
    # only guards against a hang.
    timeout -s TERM --kill-after 60 $((left + 1800)) "$bin"/learner serve --preset cpu \
      --insecure-no-auth --listen "${PEDREG_LISTEN:-127.0.0.1:50051}" --run-dir "$dir" \
      --spawn-actors "$actors" --resume --set train.seed="$s" --set train.max_seconds="$left" "$@"
    spent=$(($(date +%s) - t0))
    echo $((used + (spent < left ? spent : left))) > "$dir/seconds-trained"
    rm "$dir/training-started"
  fi
  weights=$(final_weights "$dir" "$select")
  echo "seeds: seed $s, evaluating $weights"
  evaluate "$weights" "$dir"
done
report "$out" "$name"
