"""Fly a scenario in-process, in simulated time (no sockets, no wall clock in the loop).

Per control tick (``planner.rate_hz``): the world moves to ``t``, the planner sees the
plant's state and the obstacles, its setpoint goes to the plant as
SET_POSITION_TARGET_LOCAL_NED would (velocity + acceleration), the plant advances one
period under the scenario's wind, and the metrics record the tick. The run ends when the
vehicle reaches the end of the nominal path within ``goal_tolerance_m`` (``completed``) or
at the scenario's time limit.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from companion.mission.metrics import FlightMetrics
from companion.mission.world import World
from companion.planner.build import PlannerKind, build_planner
from companion.planner.types import VehicleState
from sim_bridge.plant import NAN3, Plant, TargetLocalNed
from sim_bridge.scenario import Scenario
from sim_bridge.vehicle.pointmass import PointMassPlant
from sim_bridge.wind import build_wind

__all__ = ["PlannerKind", "PlantKind", "SimResult", "Trace", "build_planner", "run_scenario"]

PlantKind = Literal["pointmass", "quadrotor"]


@dataclass(slots=True)
class Trace:
    """Per-tick record of a run (only filled when asked for)."""

    t_s: list[float] = field(default_factory=list)
    position: list[tuple[float, float, float]] = field(default_factory=list)
    velocity_sp: list[tuple[float, float, float]] = field(default_factory=list)
    accel_sp: list[tuple[float, float, float]] = field(default_factory=list)
    reference: list[tuple[float, float, float]] = field(default_factory=list)
    gains: list[tuple[float, float, float]] = field(default_factory=list)
    errors: list[tuple[float, float]] = field(default_factory=list)
    wind: list[tuple[float, float, float]] = field(default_factory=list)
    clearance: list[float] = field(default_factory=list)
    escape: list[bool] = field(default_factory=list)


@dataclass(slots=True)
class SimResult:
    metrics: dict[str, Any]
    trace: Trace | None = None


def _build_plant(scenario: Scenario, plant: PlantKind) -> Plant:
    p0 = scenario.start_position()
    if plant == "pointmass":
        return PointMassPlant(scenario.point_mass, p0)
    if plant == "quadrotor":
        from sim_bridge.vehicle.quadrotor import QuadrotorPlant  # noqa: PLC0415

        qp: Plant = QuadrotorPlant.from_config(
            None, initial_position_ned_m=np.array(p0), seed=scenario.seed
        )
        return qp
    raise ValueError(f"unknown plant {plant!r}")


def run_scenario(
    scenario: Scenario,
    *,
    planner: PlannerKind | None = None,
    plant: PlantKind = "pointmass",
    trace: bool = False,
    fis_cache_dir: Path | None = None,
    stop_on_completion: bool = True,
) -> SimResult:
    pl = build_planner(scenario, planner, fis_cache_dir=fis_cache_dir)
    vehicle = _build_plant(scenario, plant)
    wind = build_wind(scenario.wind, scenario.seed)
    world = World(scenario.obstacles, scenario.workspace)
    metrics = FlightMetrics(
        tuple(o.id for o in scenario.obstacles),
        scenario.limits,
        scenario.workspace,
        scenario.planner.vehicle_radius_m,
    )
    tr = Trace() if trace else None
    dt = 1.0 / scenario.planner.rate_hz
    n_ticks = math.ceil(scenario.duration_s * scenario.planner.rate_hz - 1e-9)
    end = pl.path.end_point
    tol = scenario.goal_tolerance_m
    completed = False
    t = 0.0
    wall0 = time.perf_counter()
    st = vehicle.state
    for k in range(n_ticks + 1):
        t = k * dt
        world.advance_to(t)
        obs = world.snapshot()
        vs = VehicleState(t, st.position_ned_m, st.velocity_ned_mps)
        sp = pl.step(vs, obs)
        d = pl.diagnostics
        min_c = metrics.record(
            t,
            st.position_ned_m,
            st.velocity_ned_mps,
            st.accel_ned_mps2,
            st.tilt_rad,
            obs,
            sp,
            d.e_m,
        )
        if d.escape_active:
            metrics.escape_ticks += 1
        if tr is not None:
            p = st.position_ned_m
            tr.t_s.append(t)
            tr.position.append((float(p[0]), float(p[1]), float(p[2])))
            v = sp.velocity_ned_mps
            a = sp.accel_ned_mps2
            tr.velocity_sp.append((float(v[0]), float(v[1]), float(v[2])))
            tr.accel_sp.append((float(a[0]), float(a[1]), float(a[2])))
            tr.reference.append(d.reference_ned_m)
            tr.gains.append((d.k_a, d.k_b, d.zeta))
            tr.errors.append((d.e_norm, d.de_norm))
            w = st.wind_ned_mps
            tr.wind.append((float(w[0]), float(w[1]), float(w[2])))
            tr.clearance.append(min_c)
            tr.escape.append(d.escape_active)
        if pl.path_done and math.dist(st.position_ned_m.tolist(), end) <= tol:
            completed = True
            if stop_on_completion:
                break
        if k == n_ticks:
            break
        st = vehicle.step(
            TargetLocalNed(NAN3, sp.velocity_ned_mps, sp.accel_ned_mps2),
            dt,
            wind,
        )
    wall = time.perf_counter() - wall0
    out: dict[str, Any] = {
        "scenario": scenario.name,
        "planner": pl.kind,
        "plant": plant,
        "duration_s": round(t, 4),
        "wall_s": round(wall, 4),
        "realtime_factor": round(t / wall, 2) if wall > 0 else None,
        "completed": completed,
    }
    out.update(metrics.summary())
    out["escape_episodes"] = pl.diagnostics.escape_episodes
    return SimResult(out, tr)
