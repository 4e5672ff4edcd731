"""Fly every shipped scenario with both planners and print the README's comparison table.

Run: ``.venv/bin/python tools/compare_planners.py [--plant pointmass|quadrotor]``.
"""

from __future__ import annotations

import argparse

from sim_bridge.runner import run_scenario
from sim_bridge.scenario import load_scenario

SCENARIOS = ("paper", "trap", "crossing", "forest")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--plant", default="pointmass", choices=("pointmass", "quadrotor"))
    args = ap.parse_args()
    print(
        "| scenario | planner | completed | collision ticks | min clearance (m) "
        "| tracking RMS (m) | RMS jerk (m/s³) |"
    )
    print("|---|---|---|---|---|---|---|")
    for name in SCENARIOS:
        sc = load_scenario(name)
        for planner in ("fpid", "classic"):
            m = run_scenario(sc, planner=planner, plant=args.plant).metrics
            done = "yes" if m["completed"] else "no"
            if m["escape_episodes"]:
                done += f" ({m['escape_episodes']} escape)"
            print(
                f"| {name} | {planner} | {done} | {m['collisions']} | "
                f"{m['min_clearance_m']:.2f} | {m['tracking_rms_m']:.2f} | "
                f"{m['rms_jerk_mps3']:.1f} |"
            )


if __name__ == "__main__":
    main()
