"""Write configs/scenarios/forest.toml: a seeded random forest under a lawnmower survey.

Trees are vertical capsules from the ground to above the survey altitude, placed by a
seeded RNG with a minimum spacing (so that a vehicle fits between any two) and kept away
from the survey's start and end points. Run: ``python tools/gen_forest.py``.
"""

from __future__ import annotations

import math
import random
from pathlib import Path

SEED = 2024
N_TREES = 60
SPACING_M = 5.0
RADIUS_RANGE_M = (0.3, 0.9)
REGION_M = 60.0  # square side, centred on the workspace axis
START = (-30.0, -30.0)
END = (-30.0, 30.0)  # lawnmower with an even number of passes ends on the start's side

HEADER = """\
# A survey (lawnmower pattern, environmental monitoring) over a forest of {n} trees
# placed by tools/gen_forest.py (seed {seed}); regenerate with that script.
name = "forest"
description = "lawnmower survey through {n} static trees"
seed = {seed}
duration_s = 400.0
goal_tolerance_m = 2.0

[workspace]
center_ne_m = [0.0, 0.0]
radius_m = 48.0
min_altitude_m = 2.0
max_altitude_m = 30.0
margin_m = 1.5

[path]
kind = "lawnmower"
origin_ne_m = [-30.0, -30.0]
length_m = 60.0
width_m = 60.0
spacing_m = 12.0
altitude_m = 8.0
heading_deg = 0.0
speed_mps = 2.5

[wind]
mean_ned_mps = [2.0, 1.0, 0.0]
variation_std_ned_mps = [0.8, 0.8, 0.2]
correlation_time_s = 6.0

[planner]
kind = "fpid"
"""


def main() -> None:
    rng = random.Random(SEED)
    trees: list[tuple[float, float, float]] = []
    half = REGION_M / 2
    while len(trees) < N_TREES:
        x = rng.uniform(-half, half)
        y = rng.uniform(-half, half)
        r = rng.uniform(*RADIUS_RANGE_M)
        if math.hypot(x - START[0], y - START[1]) < 6 or math.hypot(x - END[0], y - END[1]) < 6:
            continue
        if any(math.hypot(x - a, y - b) < SPACING_M + r + rb for a, b, rb in trees):
            continue
        trees.append((x, y, r))
    out = [HEADER.format(n=N_TREES, seed=SEED)]
    for i, (x, y, r) in enumerate(trees):
        out.append(
            f'\n[[obstacles]]\nid = "tree_{i:02d}"\ncenter_ned_m = [{x:.2f}, {y:.2f}, -8.0]\n'
            f"radius_m = {r:.2f}\nhalf_height_m = 8.0\n"
        )
    path = Path(__file__).resolve().parent.parent / "configs" / "scenarios" / "forest.toml"
    path.write_text("".join(out))
    print(f"wrote {path} with {len(trees)} trees")


if __name__ == "__main__":
    main()
