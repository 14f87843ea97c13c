#!/usr/bin/env bash
# What a seeds study's final policies decide along their own tracks: each seed's final weights
# replayed with `deploy eval --decisions` (no baselines) on the study's crowds, runs and starts,
# for CASES (default 2,3), into STUDY/seed-N/decisions-CASES/; then, per seed, case and phase, how
# firmly the moves were chosen: the share of decisions made at cells whose usual move holds under
# 60% of them (moves that flip from frame to frame), the decision-weighted usual share, the
# median gap, and the cells the robot decided at most often. Resumable: a seed already probed on
# the same CASES is kept. Out: the summary on stdout, also in STUDY/decision-probe-CASES.txt.
#   scripts/decision-probe.sh NAME [CASES]   (from the project's root)
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 1 ] && [ $# -le 2 ] || { sed -n 2,9p "$0"; exit 2; }
name=$1 cases=${2:-2,3} study=${PEDREG_SEEDS_DIR:-runs/seeds}/$1
bin=${PEDREG_BIN:-target/release}
[ -e "$study/README.txt" ] || { echo "decision-probe: no study $study"; exit 1; }
seed=$(sed -n 's/^evaluation seed: //p' "$study/README.txt")
runs=$(sed -n 's/^PEDREG_EVAL_RUNS: //p' "$study/README.txt")
select=$(sed -n 's/^evaluated: //p' "$study/README.txt")
source scripts/seeds-lib.sh
for from in "$study"/seed-*; do
  out=$from/decisions-$cases
  [ -e "$out/decision-cells.csv" ] && continue
  weights=$(final_weights "$from" "${select:-last}")
  echo "$(date -u +%T) decision-probe: $(basename "$from"): $weights" >&2
  "$bin"/deploy eval --policy "checkpoint:$weights" --no-baselines --cases "$cases" \
    --runs "${runs:-10}" --boundary-starts "${PEDREG_BOUNDARY_STARTS:-10}" --seed "${seed:-0}" \
    --decisions --out "$out.partial" -q
  mv "$out.partial" "$out"
done
summary=$study/decision-probe-$cases.txt
python3 - "$study"/seed-*/"decisions-$cases"/decision-cells.csv <<'PY' | tee "$summary"
import csv, sys, statistics
for path in sys.argv[1:]:
    seed = path.split("/")[-3]
    rows = list(csv.DictReader(open(path)))
    for key in sorted({(r["case"], r["ratio"]) for r in rows}):
        cells = [r for r in rows if (r["case"], r["ratio"]) == key]
        n = sum(int(r["decisions"]) for r in cells)
        flip = sum(int(r["decisions"]) for r in cells if float(r["usual_share"]) < 0.6)
        share = sum(int(r["decisions"]) * float(r["usual_share"]) for r in cells) / n
        gaps = [float(r["median_gap"]) for r in cells for _ in range(int(r["decisions"]))]
        print(f"{seed} case {key[0]} at {key[1]}: {n} decisions at {len(cells)} cells; "
              f"{100 * flip / n:.1f}% at cells whose usual move holds under 60%; "
              f"usual share {share:.2f}; median gap {statistics.median(gaps):.4f}")
        top = sorted(cells, key=lambda r: -int(r["decisions"]))[:6]
        print("    most decided at: " + "; ".join(
            f"({r['x']}, {r['y']}) {r['decisions']}x {r['usual']} {float(r['usual_share']):.2f}"
            f" gap {float(r['median_gap']):.3f}" for r in top))
PY
