"""How much slower a planner step runs after the process has been idle (this machine's
cold-start penalty): p50 / p99 of one FPID-APFM step on the paper scenario with N
obstacles, run back to back and after each idle gap.

The daemon sleeps between positions (20 ms at 50 Hz), so what it meets on every tick is
the cold figure, not the benchmark's hot loop (``companion bench`` ``planner_step_us``).
On the project's 2-core VM a step with 115 obstacles took 47 us back to back, 258 us after
2 ms idle and 676 us after 20 ms, and spinning through the gap did not keep it warm: most
of ``e2e_latency_ms`` there is this penalty. Run it on a companion computer to see its own.

Run: ``.venv/bin/python tools/cold_step.py [OBSTACLES] [STEPS]`` (default 115, 300).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from companion.planner.build import build_planner
from companion.planner.types import VehicleState
from fpid_harness.bench import _obstacle_field
from sim_bridge.scenario import load_scenario

GAPS_S = (0.0, 0.002, 0.02)


def cold_steps(
    n_obstacles: int = 115, steps: int = 300, gaps_s: tuple[float, ...] = GAPS_S
) -> dict[float, dict[str, float]]:
    """{gap: {"p50": us, "p99": us}} for a step after each idle gap (s; 0: back to back)."""
    sc = load_scenario("paper")
    planner = build_planner(sc, "fpid")
    obstacles = _obstacle_field(n_obstacles, 0)
    p0 = np.array(planner.path.sample(0.0)[0])
    obstacles.center_ned_m[:] += p0 - np.array((0.0, 0.0, -15.0))  # around the path start
    rng = np.random.default_rng(1)
    dt = 1.0 / planner.config.rate_hz
    clock = time.perf_counter
    out: dict[float, dict[str, float]] = {}
    for gap in gaps_s:
        planner.reset()
        us: list[float] = []
        for k in range(steps):
            state = VehicleState(k * dt, p0 + rng.normal(0.0, 2.0, 3), rng.normal(0.0, 1.5, 3))
            if gap > 0.0:
                time.sleep(gap)
            t0 = clock()
            planner.step(state, obstacles)
            us.append((clock() - t0) * 1e6)
        kept = np.asarray(us[steps // 6 :])  # the first ones warm the interpreter up
        out[gap] = {
            "p50": round(float(np.percentile(kept, 50)), 1),
            "p99": round(float(np.percentile(kept, 99)), 1),
        }
    return out


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 115
    steps = int(sys.argv[2]) if len(sys.argv) > 2 else 300
    for gap, r in cold_steps(n, steps).items():
        label = "back to back" if gap == 0.0 else f"after {gap * 1e3:g} ms idle"
        print(f"planner step, {n} obstacles, {label}: p50 {r['p50']:.0f} us, p99 {r['p99']:.0f} us")


if __name__ == "__main__":
    main()
