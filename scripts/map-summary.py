#!/usr/bin/env python3
"""Summary of an HRI map (map.csv of `sim hri-map`), optionally of its every-STRIDE-th-cell subset
only (the complete coarser map inside a map cut off part-way): the no-robot baseline, the best
cells with their gain, the worst, and how many cells gain.
    python3 scripts/map-summary.py docs/hri/2-1/map.csv [--stride 4]"""
import argparse
import csv
import statistics

ap = argparse.ArgumentParser()
ap.add_argument("map")
ap.add_argument("--stride", type=int, default=1)
a = ap.parse_args()
base, cells = None, []
with open(a.map) as f:
    for r in csv.DictReader(f):
        values = [float(v) for v in r["values"].split(";")]
        if r["x"] == "none":
            base = values
            continue
        gx, gy = round(float(r["x"]) / 0.2), round(float(r["y"]) / 0.2)
        if gx % a.stride == 0 and gy % a.stride == 0:
            cells.append(((float(r["x"]), float(r["y"])), statistics.mean(values), values))
if base is None:
    raise SystemExit(f"{a.map}: no baseline row (x = none)")
bm, bsd = statistics.mean(base), statistics.stdev(base) if len(base) > 1 else 0.0
cells.sort(key=lambda c: -c[1])
gain = lambda m: 100 * (m / bm - 1)
print(f"{a.map}: {len(cells)} cells (stride {a.stride}), {len(base)} runs; "
      f"no robot {bm:.1f} (sd {bsd:.1f}, {100 * bsd / bm:.2f}%)")
for (x, y), m, v in cells[:5]:
    sd = statistics.stdev(v) if len(v) > 1 else 0.0
    print(f"  ({x:.1f}, {y:.1f}): {m:.1f} (sd {sd:.1f}), {gain(m):+.2f}%, {(m - bm) / bsd if bsd else float('nan'):.1f} baseline sd")
(x, y), m, _ = cells[-1]
print(f"  worst ({x:.1f}, {y:.1f}): {gain(m):+.2f}%")
print(f"  cells gaining: {sum(c[1] > bm for c in cells)}; by at least 3%: "
      f"{sum(gain(c[1]) >= 3 for c in cells)}; by at least 5%: {sum(gain(c[1]) >= 5 for c in cells)}")
