#!/usr/bin/env python3
"""The calibration study's table (docs/sim-parameters.md) from docs/calibration-study/study.tsv:
per regime, the no-robot accumulated outflow at 1:3 and 2:1 (150 s, coarse maps), how far apart
they are, and the best gain (with its cell) at 1:3, 2:1, 5:1 and 1:11.
    python3 scripts/calibration-table.py [docs/calibration-study/study.tsv]"""
import csv
import re
import sys

path = sys.argv[1] if len(sys.argv) > 1 else "docs/calibration-study/study.tsv"
rows = {}
with open(path) as f:
    for r in csv.DictReader(f, delimiter="\t"):
        rows[r["regime"]] = r  # a regime run again keeps its last line


def best(cell):
    m = re.match(r"\(([-\d.]+), ([-\d.]+)\): [\d.]+ \([\d.]+\), ([-+][\d.]+)%", cell)
    return f"{m.group(3)}% ({m.group(1)}, {m.group(2)})" if m else cell


print("| regime | from | --set | no robot 1:3 | no robot 2:1 | apart | best 1:3 | best 2:1 | best 5:1 | best 1:11 |")
print("| --- | --- | --- | ---: | ---: | ---: | --- | --- | --- | --- |")
for name, r in rows.items():
    b13, b21 = float(r["base 1:3"]), float(r["base 2:1"])
    apart = 100 * abs(b13 - b21) / max(b13, b21)
    sets = r["set"].replace("--set ", "")
    print(
        f"| {name} | {r['calibration']} | {sets} | {b13:.0f} | {b21:.0f} | {apart:.1f}% | "
        + " | ".join(best(r[f"best {k}"]) for k in ["1:3", "2:1", "5:1", "1:11"])
        + " |"
    )
