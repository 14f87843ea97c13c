#!/usr/bin/env bash
# One regime of the calibration study (docs/sim-parameters.md): coarse HRI maps (every 4th cell,
# 2 runs, 150 s; the acceptance check's settings) at 1:3, 2:1, 5:1 and 1:11, one line appended
# to docs/calibration-study/study.tsv.
#   scripts/calibration-study.sh NAME CALIBRATION [--set K=V ...]
# Re-running a regime resumes its maps (sim hri-map is resumable) and appends its line again.
set -euo pipefail
cd "$(dirname "$0")/.."
name=$1 cal=$2; shift 2
sim=target/release/sim
[ -x $sim ] || cargo build --release -p pedreg-sim-cli
out=docs/calibration-study/$name
mkdir -p "$out"
row="$name\t$cal\t${*:-—}"
for r in 1:3 2:1 5:1 1:11; do
  d=$out/${r/:/-}
  $sim hri-map --calibration "$cal" "$@" --ratio $r --runs 2 --seconds 150 --stride 4 --out "$d" > "$d.log" 2>&1 \
    || { echo "hri-map $r failed: $(tail -2 "$d.log")" >&2; exit 1; }
  base=$(grep -oE 'baseline accumulated outflow [0-9.]+' "$d.log" | grep -oE '[0-9.]+$')
  best=$(grep -A1 'best positions' "$d.log" | tail -1 | sed -E 's/^ *//')
  worst=$(grep -oE 'worst position .*' "$d.log" | sed 's/worst position //')
  row="$row\t$base\t$best\t$worst"
done
f=docs/calibration-study/study.tsv
[ -f $f ] || printf 'regime\tcalibration\tset\tbase 1:3\tbest 1:3\tworst 1:3\tbase 2:1\tbest 2:1\tworst 2:1\tbase 5:1\tbest 5:1\tworst 5:1\tbase 1:11\tbest 1:11\tworst 1:11\n' > $f
printf "%b\n" "$row" >> $f
printf "%b\n" "$row"
