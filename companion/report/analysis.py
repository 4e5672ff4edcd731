"""The report's context (configuration overlay) and summary numbers (pure; numpy only).

Configuration (:func:`load_report_config`): with ``--config`` the companion TOML and the
scenario it names give the nominal path, the workspace, the scenario's obstacles, the
limits and the vehicle radius. Without it, when the log names the scenario flown (the
daemon's ``FPID mission: <name>`` record), that scenario, found by name only
(``configs/scenarios/<name>.toml``; a name that is not a plain file name is refused),
gives the nominal path, the workspace, the limits and the vehicle radius. Otherwise (no
mission in the log, or a name that does not resolve: the report says so) the default
configuration (``configs/companion.toml``) gives the limits and the vehicle radius, and
the nominal path and the workspace too when the log was recorded by the companion (a
foreign vehicle did not fly the default mission). If even that cannot be loaded, they are
omitted.

Obstacles (:func:`obstacle_tracks`), the first that applies:

1. ``--config`` names a scenario with obstacles: the scenario's, moved to each position's
   time with :class:`companion.mission.world.World` (as ``companion demo``'s metrics do:
   the simulated truth);
2. the log holds the daemon's obstacle record: the obstacle set its planner used, with
   the real ids and sizes (MQTT-fed, static and MAVLink-fed alike), between snapshots as
   :mod:`companion.report.data` says (membership of the last snapshot, centres
   interpolated or moved on with the recorded velocity, nothing after an obstacle left
   the set);
3. the obstacles reported in the log (OBSTACLE_DISTANCE_3D points, ADSB_VEHICLE with a
   guessed radius).

A scenario named only by the log's mission does not give obstacles: its movers are a
simulation's, and its static obstacles are in the record when the daemon used them.

Summary (:func:`summarize`), per window: the whole log, and, for the companion's own logs,
"companion in control" (position samples recorded after its first setpoint: the window
``companion demo``'s ``metrics.json`` uses, with the same definitions: speed is the 3-D
ground speed, lateral acceleration the horizontal part of the finite difference of the
velocity between consecutive position samples, tilt ``acos(cos roll cos pitch)`` of the
latest ATTITUDE, clearance the distance to the obstacle's surface minus the vehicle's
radius).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import config_dir
from companion.errors import ConfigError
from companion.mission.models import Mission, load_mission
from companion.mission.world import World
from companion.planner.limits import GRAVITY_MPS2, GeofenceConfig, LimitsConfig
from companion.planner.paths import build_path
from companion.records import DIAGNOSTIC_NAMES
from companion.report.data import FlightData, FloatArray, ObstacleTrack
from companion.settings import load_companion_config
from companion.tlogread import resolve_mission

__all__ = [
    "ReportConfig",
    "WindowStats",
    "lateral_accel",
    "load_report_config",
    "nominal_path_points",
    "obstacle_tracks",
    "resolve_mission",
    "summarize",
    "tilt_at_positions",
]

#: the gains the summary reports: (label, the companion's diagnostic name)
_GAINS = (("k_a", DIAGNOSTIC_NAMES[0]), ("k_b", DIAGNOSTIC_NAMES[1]), ("zeta", DIAGNOSTIC_NAMES[2]))


@dataclass(frozen=True, slots=True)
class ReportConfig:
    """What the configuration adds to the log (module notes)."""

    source: str  # what it came from, for the report's notes
    scenario: Mission | None
    limits: LimitsConfig | None
    vehicle_radius_m: float
    explicit: bool
    draw_path: bool  # nominal path and workspace

    @property
    def workspace(self) -> GeofenceConfig | None:
        return self.scenario.workspace if self.scenario is not None and self.draw_path else None


def load_report_config(
    path: str | Path | None, *, recorded_by_companion: bool, mission: str | None = None
) -> tuple[ReportConfig, list[str]]:
    """The overlay and notes on it (``mission``: the scenario name the log's mission record
    gives). An explicit file that is bad raises ConfigError."""
    notes: list[str] = []
    if path is not None:
        cfg = load_companion_config(path)
        sc = load_mission(cfg.mission.scenario)
        src = f"{path} (scenario {sc.name})"
        if mission is not None and mission != sc.name:
            notes.append(
                f"the log says mission {mission!r} was flown, but --config's scenario is "
                f"{sc.name!r}: its nominal path, obstacles and limits are drawn"
            )
        return ReportConfig(src, sc, sc.limits, sc.planner.vehicle_radius_m, True, True), notes
    if mission is not None:
        msc, where = resolve_mission(mission)
        if msc is not None:
            src = f"scenario {msc.name} ({where}), named by the log's mission record"
            return (
                ReportConfig(src, msc, msc.limits, msc.planner.vehicle_radius_m, False, True),
                notes,
            )
        notes.append(
            f"the log names mission {mission!r}, which does not resolve to a scenario "
            f"({where}): the default configuration's limits and nominal path are used "
            "instead (give --config for the right ones)"
        )
    default = config_dir() / "companion.toml"
    try:
        cfg = load_companion_config(default)
        sc = load_mission(cfg.mission.scenario)
    except ConfigError as exc:
        notes.append(f"default configuration not loaded ({exc}): no limits or nominal path drawn")
        return ReportConfig("none", None, None, 0.0, False, False), notes
    src = f"default configuration {default} (scenario {sc.name})"
    if not recorded_by_companion:
        notes.append(
            "not the companion's log: the default mission's nominal path is not drawn "
            "(give --config to draw one); limits are the default configuration's"
        )
    return (
        ReportConfig(src, sc, sc.limits, sc.planner.vehicle_radius_m, False, recorded_by_companion),
        notes,
    )


def nominal_path_points(cfg: ReportConfig, max_points: int = 2000) -> FloatArray | None:
    """The nominal path sampled over its path time, (n, 3) NED, or None."""
    if cfg.scenario is None or not cfg.draw_path:
        return None
    path = build_path(cfg.scenario.path)
    n = max(2, min(max_points, int(path.duration_s / 0.1) + 1))
    taus = np.linspace(0.0, path.duration_s, n)
    return np.array([path.sample(float(tau))[0] for tau in taus], dtype=np.float64)


def obstacle_tracks(data: FlightData, cfg: ReportConfig) -> tuple[list[ObstacleTrack], str]:
    """The obstacles to draw and measure, and where they came from (module notes)."""
    sc = cfg.scenario
    if cfg.explicit and sc is not None and sc.obstacles and data.has_position:
        world = World(sc.obstacles, sc.workspace)
        t = data.position.t
        pos = data.position.values
        n, k = t.shape[0], len(sc.obstacles)
        centers = np.zeros((k, n, 3))
        dist = np.zeros((k, n))
        for i, (ti, p) in enumerate(zip(t.tolist(), pos.tolist(), strict=True)):
            world.advance_to(max(ti, world.t_s))
            snap = world.snapshot()
            centers[:, i, :] = snap.center_ned_m
            dist[:, i] = snap.surface_distances(p[0], p[1], p[2])
        tracks = [
            ObstacleTrack(o.id, "scenario", t, centers[j], o.radius_m, o.half_height_m, dist[j])
            for j, o in enumerate(sc.obstacles)
        ]
        return tracks, f"the scenario's ({sc.name}), moved in the log's time"
    if data.record_tracks:
        return list(data.record_tracks), (
            f"recorded by the companion: the obstacle set its planner used "
            f"({data.record_snapshots} snapshots, {len(data.record_tracks)} ids)"
        )
    if data.obstacle_tracks:
        kinds = sorted({o.source for o in data.obstacle_tracks})
        return list(data.obstacle_tracks), "reported in the log (" + ", ".join(kinds) + ")"
    return [], "none"


def tilt_at_positions(data: FlightData) -> FloatArray:
    """Tilt (deg) of the latest ATTITUDE at or before each position sample (NaN before any)."""
    att = data.attitude
    t = data.position.t
    if not att.count:
        return np.full(t.shape, np.nan)
    tilt = np.degrees(
        np.arccos(np.clip(np.cos(att.values[:, 0]) * np.cos(att.values[:, 1]), -1, 1))
    )
    j = np.searchsorted(att.t, t, side="right") - 1
    out = tilt[np.clip(j, 0, None)]
    out[j < 0] = np.nan
    return np.asarray(out, dtype=np.float64)


def lateral_accel(data: FlightData) -> FloatArray:
    """|a_xy| (m/s^2) from the velocity's finite difference to the previous sample (0 first)."""
    t = data.position.t
    v = data.velocity.values
    out = np.zeros(t.shape)
    if t.shape[0] > 1:
        dt = np.diff(t)
        dv = np.diff(v[:, :2], axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.hypot(dv[:, 0], dv[:, 1]) / dt
        out[1:] = np.where(dt > 0, a, 0.0)
    return out


def commanded_tilt_deg(accel: FloatArray) -> FloatArray:
    """The thrust axis' lean an acceleration setpoint asks for, deg (limits.py, rule 3)."""
    vert = GRAVITY_MPS2 - accel[:, 2]
    return np.asarray(np.degrees(np.arctan2(np.hypot(accel[:, 0], accel[:, 1]), vert)))


@dataclass(slots=True)
class WindowStats:
    name: str
    samples: int
    t_first_s: float
    t_last_s: float
    distance_flown_m: float
    max_speed_mps: float
    max_horizontal_speed_mps: float
    max_climb_mps: float
    max_descent_mps: float
    max_lateral_accel_mps2: float
    max_tilt_deg: float
    min_clearance_by_obstacle_m: dict[str, float] = field(default_factory=dict)
    gains: dict[str, tuple[float, float]] = field(default_factory=dict)
    commanded: dict[str, float] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return self.t_last_s - self.t_first_s

    @property
    def min_clearance_m(self) -> float:
        v = self.min_clearance_by_obstacle_m.values()
        return min(v) if v else math.inf


def _nanmax(a: FloatArray) -> float:
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else math.nan


def _window(
    name: str,
    mask: Any,
    data: FlightData,
    tracks: list[ObstacleTrack],
    radius: float,
    tilt: FloatArray,
    a_lat: FloatArray,
) -> WindowStats:
    t = data.position.t[mask]
    p = data.position.values[mask]
    v = data.velocity.values[mask]
    t0, t1 = (float(t[0]), float(t[-1])) if t.size else (math.nan, math.nan)
    dist = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if t.size > 1 else 0.0
    ws = WindowStats(
        name=name,
        samples=int(t.size),
        t_first_s=t0,
        t_last_s=t1,
        distance_flown_m=dist,
        max_speed_mps=_nanmax(np.linalg.norm(v, axis=1)) if t.size else math.nan,
        max_horizontal_speed_mps=_nanmax(np.hypot(v[:, 0], v[:, 1])) if t.size else math.nan,
        max_climb_mps=_nanmax(-v[:, 2]) if t.size else math.nan,
        max_descent_mps=_nanmax(v[:, 2]) if t.size else math.nan,
        max_lateral_accel_mps2=_nanmax(a_lat[mask]) if t.size else math.nan,
        max_tilt_deg=_nanmax(tilt[mask]) if t.size else math.nan,
    )
    for tr in tracks:
        sel = (tr.t >= t0) & (tr.t <= t1) if t.size else np.zeros(tr.t.shape, bool)
        d = tr.distance_m[sel]
        d = d[np.isfinite(d)]
        if d.size:
            ws.min_clearance_by_obstacle_m[tr.id] = float(d.min()) - radius
    for label, key in _GAINS:
        g = data.gains.get(key)
        if g is None or not t.size:
            continue
        sel = (g.t >= t0) & (g.t <= t1)
        if np.any(sel):
            vals = g.values[sel, 0]
            ws.gains[label] = (float(vals.min()), float(vals.max()))
    sv, sa = data.setpoint_velocity, data.setpoint_accel
    if sv.count and t.size:
        sel = (sv.t >= t0) & (sv.t <= t1)
        if np.any(sel):
            vv = sv.values[sel]
            ws.commanded["max_horizontal_speed_mps"] = _nanmax(np.hypot(vv[:, 0], vv[:, 1]))
    if sa.count and t.size:
        sel = (sa.t >= t0) & (sa.t <= t1)
        if np.any(sel):
            aa = sa.values[sel]
            ws.commanded["max_lateral_accel_mps2"] = _nanmax(np.hypot(aa[:, 0], aa[:, 1]))
            ws.commanded["max_tilt_deg"] = _nanmax(commanded_tilt_deg(aa))
    return ws


def summarize(
    data: FlightData, cfg: ReportConfig, tracks: list[ObstacleTrack]
) -> list[WindowStats]:
    """One :class:`WindowStats` per window (module notes); empty without position data."""
    if not data.has_position:
        return []
    tilt = tilt_at_positions(data)
    a_lat = lateral_accel(data)
    r = cfg.vehicle_radius_m
    all_mask = np.ones(data.position.count, bool)
    out = [_window("whole log", all_mask, data, tracks, r, tilt, a_lat)]
    first = data.first_companion_setpoint_record
    if first is not None:
        mask = data.position_record > first
        if np.any(mask):
            out.append(_window("companion in control", mask, data, tracks, r, tilt, a_lat))
    return out
