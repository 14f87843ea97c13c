"""Which position a discounted return favours, in a static picture of the 2:1 HRI map.

Each decision's reward is the map's gain (%) of the cell the robot moves to, as if the crowd
reacted at once to where the robot stands (it does not: the flow takes seconds to respond, so
this only shows what the discount alone does). Value iteration on the 0.2 m grid for each γ,
then the greedy path from the paper's two starts, 400 decisions.

    python3 docs/training/al-warm-g99-n5-run/horizon.py [docs/hri/geodesic-v3/2-1/map.csv]
"""
import csv
import sys

path = sys.argv[1] if len(sys.argv) > 1 else "docs/hri/geodesic-v3/2-1/map.csv"
rows = list(csv.DictReader(open(path)))
baseline = float(rows[0]["mean"])  # the map's first row is the no-robot baseline
gain = {
    (round(float(r["x"]) * 5), round(float(r["y"]) * 5)): 100 * (float(r["mean"]) / baseline - 1)
    for r in rows[1:]
}
x_max = max(c[0] for c in gain)
y_max = max(c[1] for c in gain)
MOVES = [(0, 1), (0, -1), (-1, 0), (1, 0)]


def step(cell, move):
    return (min(max(cell[0] + move[0], 0), x_max), min(max(cell[1] + move[1], 0), y_max))


for gamma in (0.95, 0.99):
    value = {c: 0.0 for c in gain}
    for _ in range(3000):
        value = {c: max(gain[step(c, m)] + gamma * value[step(c, m)] for m in MOVES) for c in gain}
    for start in ((17, 37), (2, 10)):  # [3.4, 7.4] and [0.4, 2]
        cell, path = start, [start]
        for _ in range(400):
            cell = max((step(cell, m) for m in MOVES), key=lambda n: gain[n] + gamma * value[n])
            path.append(cell)
        end = path[-1]
        arrival = path.index(end)
        mean = sum(gain[c] for c in path[1:]) / 400
        print(
            f"γ {gamma}: from ({start[0] / 5}, {start[1] / 5}) to ({end[0] / 5}, {end[1] / 5}) "
            f"in {arrival} moves; mean gain over the 400 decisions {mean:+.1f}%"
        )
