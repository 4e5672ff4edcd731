"""``companion bench``: measure, on this machine, what the targets are stated in.

Every figure is measured afresh in this run; nothing is asserted here (speed is reported,
not tested). ``quick=True`` shrinks the samples so the command can be exercised in tests.
"""

from __future__ import annotations

import math
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from companion.fuzzy import benchmark_fuzzy, load_fuzzy_config
from companion.planner.build import build_planner
from companion.planner.planner import Planner
from companion.planner.types import ObstacleSet, VehicleState
from sim_bridge.runner import run_scenario
from sim_bridge.scenario import Scenario, load_scenario

_PROJECT_ROOT = Path(__file__).resolve().parent.parent
_REPLAY_LOG = "ardupilot_copter_real_flight_2015.tlog"

__all__ = ["TARGETS", "bench_planner_step", "machine_info", "run_bench"]

#: key -> (comparison, target) as the issues state them
TARGETS: dict[str, tuple[str, float]] = {
    "fuzzy_speedup": (">=", 10_000.0),
    "fuzzy_max_err": ("<=", 0.005),
    "planner_step_us.4.p50": ("<=", 25.0),
    "planner_step_us.1024.p50": ("<=", 150.0),
    "sim_realtime_factor": (">=", 400.0),
    "physics_steps_per_s": (">=", 40_000.0),
    "sim_quadrotor_realtime_factor": (">=", 100.0),
    "sitl_lockstep_realtime_factor": (">=", 80.0),
    "e2e_latency_ms.p99": ("<=", 2.0),
    "daemon_cpu_percent": ("<=", 10.0),
    "demo_wall_s": ("<=", 15.0),
    "replay_vs_pymavlink": (">=", 1.0),
}


def machine_info() -> dict[str, Any]:
    import os  # noqa: PLC0415

    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "numpy": np.__version__,
    }


def _obstacle_field(n: int, seed: int) -> ObstacleSet:
    """``n`` obstacles around the vehicle (at the origin), some inside their fields."""
    rng = np.random.default_rng(seed)
    centers = rng.uniform(-20.0, 20.0, size=(n, 3))
    centers[:, 2] = rng.uniform(-25.0, -5.0, size=n)
    # keep the vehicle itself out of every obstacle so the field is in its normal regime
    radii = rng.uniform(0.3, 1.5, size=n)
    vel = np.zeros((n, 3))
    vel[: n // 4] = rng.normal(0.0, 2.0, size=(n // 4, 3))
    hh = np.where(rng.random(n) < 0.5, rng.uniform(0.0, 10.0, size=n), 0.0)
    return ObstacleSet(tuple(f"o{i}" for i in range(n)), centers, vel, radii, hh)


def bench_planner_step(
    planner: Planner, n_obstacles: int, n_steps: int, seed: int = 0
) -> dict[str, float]:
    """p50 and p99 of one full planner step (fuzzy + forces + limits), in microseconds."""
    obstacles = _obstacle_field(n_obstacles, seed)
    planner.reset()
    rng = np.random.default_rng(seed + 1)
    p0 = np.array(planner.path.sample(0.0)[0])
    # a vehicle wandering near the path start, so the error and the field both vary
    positions = p0 + rng.normal(0.0, 2.0, size=(n_steps, 3))
    velocities = rng.normal(0.0, 1.5, size=(n_steps, 3))
    # the obstacle field is centred on the path start
    obstacles.center_ned_m[:] += p0 - np.array((0.0, 0.0, -15.0))
    dt = 1.0 / planner.config.rate_hz
    times = np.empty(n_steps)
    clock = time.perf_counter
    for k in range(n_steps):
        st = VehicleState(k * dt, positions[k], velocities[k])
        t0 = clock()
        planner.step(st, obstacles)
        times[k] = clock() - t0
    us = times * 1e6
    return {
        "p50": round(float(np.percentile(us, 50)), 2),
        "p99": round(float(np.percentile(us, 99)), 2),
    }


def _realtime_factor(run: Callable[[], dict[str, Any]], repeats: int) -> float:
    """Simulated seconds per wall second, best of ``repeats`` runs (least disturbed)."""
    best = 0.0
    for _ in range(repeats):
        m = run()
        best = max(best, float(m["duration_s"]) / float(m["wall_s"]))
    return round(best, 1)


def run_bench(*, quick: bool = False, scenario: Scenario | None = None) -> dict[str, Any]:
    sc = scenario or load_scenario("paper")
    out: dict[str, Any] = {}
    fz = benchmark_fuzzy(
        load_fuzzy_config(sc.planner.fuzzy_path()),
        n_points=1000,
        n_timed_skfuzzy=5 if quick else 30,
    )
    for k in ("fuzzy_skfuzzy_us", "fuzzy_compiled_us", "fuzzy_speedup", "fuzzy_max_err"):
        out[k] = round(float(fz[k]), 6 if k == "fuzzy_max_err" else 3)
    planner = build_planner(sc, "fpid")
    steps = 300 if quick else 5000
    out["planner_step_us"] = {str(n): bench_planner_step(planner, n, steps) for n in (4, 64, 1024)}
    short = sc.model_copy(update={"duration_s": 40.0}) if quick else sc
    reps = 1 if quick else 3
    out["sim_realtime_factor"] = _realtime_factor(lambda: run_scenario(short).metrics, reps)
    try:
        from sim_bridge.vehicle.bench import measure_physics_steps_per_s  # noqa: PLC0415
    except ImportError:
        out["physics_steps_per_s"] = None
        out["sim_quadrotor_realtime_factor"] = None
    else:
        out["physics_steps_per_s"] = round(measure_physics_steps_per_s(0.3 if quick else 2.0), 0)
        out["sim_quadrotor_realtime_factor"] = _realtime_factor(
            lambda: run_scenario(short, plant="quadrotor").metrics, reps
        )
    out["sitl_lockstep_realtime_factor"] = bench_sitl_lockstep(20.0 if quick else 800.0)
    out.update(bench_daemon(quick=quick))
    from fpid_harness.replay_bench import bench_replay  # noqa: PLC0415

    logs = _PROJECT_ROOT / "tests" / "data" / "tlogs"
    # the real 2015 flight (75,477 messages); quick: the short mixed v1/v2 SITL log
    log = logs / ("ardupilot_copter_sitl_mixed_v1_v2.tlog" if quick else _REPLAY_LOG)
    if log.is_file():
        out.update(bench_replay(log, quick=quick))
    else:  # an installed wheel: the real logs are in the source checkout only
        out["replay_msgs_per_s"] = None
        out["replay_vs_pymavlink"] = None
        out["replay_problems"] = [f"no {log.name}: the replay figures need a source checkout"]
    out["machine"] = machine_info()
    return out


def bench_daemon(*, quick: bool = False) -> dict[str, Any]:
    """The daemon's figures: real-time latency and CPU (fpid_harness.bench_daemon), and the
    wall time of the paper demo in lockstep (quick: its first 40 s only)."""
    import tempfile  # noqa: PLC0415

    from fpid_harness.bench_daemon import bench_daemon_realtime  # noqa: PLC0415
    from fpid_harness.demo import run_demo  # noqa: PLC0415

    out: dict[str, Any] = {}
    rt = bench_daemon_realtime(window_s=3.0) if quick else bench_daemon_realtime()
    if "error" in rt:
        out["e2e_latency_ms"] = None
        out["daemon_cpu_percent"] = None
        out["e2e_problems"] = [rt["error"]]
    else:
        out.update(rt)
    with tempfile.TemporaryDirectory(prefix="fpid-bench-demo-") as tmp:
        m = run_demo(
            scenario="paper",
            out_dir=Path(tmp),
            duration_s=40.0 if quick else None,
            mqtt_url="mqtt://127.0.0.1:1883",
        )
    out["demo_wall_s"] = m["wall_s"]
    out["demo_obstacle_source"] = m["obstacle_source"]
    out["demo_completed"] = bool(m["completed"] and m["collisions"] == 0) if not quick else None
    return out


def bench_sitl_lockstep(sim_seconds: float, scenario: str = "paper") -> float:
    """The paper scenario flown in lockstep over loopback UDP by a minimal pymavlink peer.

    sim-bridge runs as its own process (as it would beside a companion); this process is
    the peer: it answers every LOCAL_POSITION_NED (asked for at 50 Hz) with a velocity
    setpoint stamped with its time_boot_ms. Simulated seconds per wall second, measured
    from sim-bridge's start to the last answer (process start-up included).
    """
    import subprocess  # noqa: PLC0415
    import sys  # noqa: PLC0415

    from sim_bridge.lockstep_client import LockstepClient  # noqa: PLC0415

    client = LockstepClient(rate_hz=50.0, timeout_s=30.0)
    try:
        t0 = time.perf_counter()
        proc = subprocess.Popen(  # noqa: S603 - our own interpreter and module
            [
                sys.executable,
                "-m",
                "sim_bridge.cli",
                "--scenario",
                scenario,
                "--lockstep",
                "--duration",
                str(sim_seconds),
                "--endpoint",
                f"udpout:127.0.0.1:{client.port}",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            cwd=_PROJECT_ROOT,  # where the packages are, even for an editable install
        )
        res = client.run(round(sim_seconds * 1000))
        wall = time.perf_counter() - t0
        proc.wait(timeout=30)
    finally:
        client.close()
    if res.last_time_boot_ms <= 0:
        return 0.0
    return round(res.last_time_boot_ms / 1000.0 / wall, 1)


def _lookup(results: dict[str, Any], dotted: str) -> Any:
    cur: Any = results
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return None
        cur = cur[part]
    return cur


def format_bench(results: dict[str, Any]) -> str:
    lines = [f"{'measure':36} {'value':>14}  target"]
    flat: list[tuple[str, Any]] = []

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, dict):
            for n, x in v.items():
                walk(f"{prefix}.{n}", x)
        else:
            flat.append((prefix, v))

    for k, v in results.items():
        if k != "machine":
            walk(k, v)
    for name, value in flat:
        tgt = TARGETS.get(name)
        if value is None or isinstance(value, bool | str | list):
            shown = "n/a" if value is None else str(value)
            lines.append(f"{name:36} {shown:>14}")
            continue
        shown = f"{value:,.6g}"
        if tgt is None or value is None:
            mark = ""
        else:
            op, x = tgt
            ok = value >= x if op == ">=" else value <= x
            mark = f"{op} {x:,g}  {'met' if ok else 'MISSED'}"
        lines.append(f"{name:36} {shown:>14}  {mark}")
    m = results.get("machine", {})
    lines.append(
        f"machine: {m.get('processor')} x{m.get('cpus')}, Python {m.get('python')}, "
        f"numpy {m.get('numpy')}"
    )
    return "\n".join(lines)


def targets_met(results: dict[str, Any]) -> dict[str, bool]:
    met: dict[str, bool] = {}
    for name, (op, x) in TARGETS.items():
        v = _lookup(results, name)
        if v is None or (isinstance(v, float) and math.isnan(v)):
            continue
        met[name] = v >= x if op == ">=" else v <= x
    return met
