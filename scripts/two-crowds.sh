#!/usr/bin/env bash
# A seeds study (scripts/seeds.sh NAME ...) read on two crowd sets: each seed's final policy
# replayed on the crowds of evaluation seed PEDREG_REPLAY_SEED (3; the study scored on another),
# both evaluations pooled per seed by `deploy pool-results` (20 runs per start at 10 each), one
# report over the seeds, and with BASELINE (a folder of seed-*-results.csv, e.g.
# docs/training/preset-two-crowds/pooled) the comparison with it. Resumable: a replay already
# made is kept. Out: STUDY/seed-*/replay-seed-S and STUDY/two-crowds/, STUDY the study's folder
# (PEDREG_SEEDS_DIR, runs/seeds, /NAME); the replays play the study's recorded settings (runs,
# cases, starts, maps), only other crowds.
#   scripts/two-crowds.sh NAME [BASELINE]   (from the project's root)
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 1 ] && [ $# -le 2 ] || { sed -n 2,10p "$0"; exit 2; }
name=$1 baseline=${2:-} study=${PEDREG_SEEDS_DIR:-runs/seeds}/$1
replay=${PEDREG_REPLAY_SEED:-3}
[ -e "$study/README.txt" ] || { echo "two-crowds: no study $study (run scripts/seeds.sh $name first)"; exit 1; }
scored=$(sed -n 's/^evaluation seed: //p' "$study/README.txt")
[ "${scored:-0}" != "$replay" ] || { echo "two-crowds: $name was scored on seed $replay's crowds; set PEDREG_REPLAY_SEED to another seed"; exit 1; }
export PEDREG_EVAL_SEED=$replay
PEDREG_MAPS=$(sed -n 's/^maps: //p' "$study/README.txt")
export PEDREG_MAPS
select=$(sed -n 's/^evaluated: //p' "$study/README.txt")
select=${select:-last}
source scripts/seeds-lib.sh
for v in $EVAL_SETTINGS; do
  unset "$v"
  recorded=$(sed -n "s/^$v: //p" "$study/README.txt")
  [ -z "$recorded" ] || export "$v=$recorded"
done
out=$study/two-crowds
for from in "$study"/seed-*; do
  [ -e "$from/eval/results.csv" ] || { echo "two-crowds: $from has no final evaluation yet"; exit 1; }
  s=$(basename "$from") again=$from/replay-seed-$replay
  if [ -e "$again/eval/results.csv" ]; then
    echo "two-crowds: $s already replayed on seed $replay's crowds"
  else
    weights=$(final_weights "$from" "$select")
    echo "$(date -u +%T) $name $s on seed $replay's crowds: $weights"
    mkdir -p "$again"
    evaluate "$weights" "$again" --no-plots -q
  fi
  mkdir -p "$out/$s"
  link_training "$from" "$out/$s"
  "$bin"/deploy pool-results --out "$out/$s/eval" "$from/eval" "$again/eval" > /dev/null
done
"$bin"/deploy seeds-report --out "$out/report" "$out"/seed-*
if [ -n "$baseline" ]; then
  base=${baseline#docs/training/} base=${base%/}
  "$bin"/deploy seeds-compare --baseline "$baseline"/seed-*-results.csv --candidate "$out"/seed-* \
    --baseline-name "$base" --candidate-name "$name" --out "$out/report/against-${base//\//-}"
fi
