"""The report's figures (PNG) with matplotlib's Agg backend, imported only when drawing.

One function per figure; each takes the data and a file name, draws on a fresh
``matplotlib.figure.Figure`` (no pyplot, no global state) and saves it. When the data a
figure needs is missing, :func:`render_flight` records the figure as skipped with the
reason instead of drawing it. File names follow the paper's figure numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from companion.planner.limits import GeofenceConfig
from companion.records import DIAGNOSTIC_NAMES
from companion.report.analysis import (
    ReportConfig,
    commanded_tilt_deg,
    lateral_accel,
    nominal_path_points,
    tilt_at_positions,
)
from companion.report.data import FlightData, FloatArray, ObstacleTrack

if TYPE_CHECKING:
    from companion.fuzzy import FuzzyConfig

__all__ = [
    "MAX_DISTANCE_PANELS",
    "FigureEntry",
    "render_flight",
    "render_rule_surfaces",
]

#: At most this many obstacles get a distance panel (the closest ones).
MAX_DISTANCE_PANELS: Final = 8
_MAX_PLOT_POINTS: Final = 4000
_PATH_COLOR: Final = "tab:blue"
_NOMINAL_COLOR: Final = "tab:green"
_LIMIT_COLOR: Final = "tab:red"


@dataclass(frozen=True, slots=True)
class FigureEntry:
    """One figure of the report: drawn (``file``) or skipped (``skipped`` says why)."""

    key: str
    title: str
    file: str | None = None
    skipped: str | None = None
    caption: str = ""


def _new_figure(width_in: float, height_in: float, dpi: float) -> Any:
    import matplotlib as mpl  # noqa: PLC0415 - optional dependency, imported when drawing

    mpl.use("Agg", force=False)
    from matplotlib.figure import Figure  # noqa: PLC0415

    return Figure(figsize=(width_in, height_in), dpi=dpi, layout="constrained")


def _save(fig: Any, out_dir: Path, name: str) -> str:
    fig.savefig(out_dir / name)
    return name


def _thin(n: int) -> slice:
    return slice(None, None, max(1, math.ceil(n / _MAX_PLOT_POINTS)))


def _time_label(data: FlightData) -> str:
    if data.time_base == "vehicle":
        return "time (s, vehicle clock)"
    return "time (s, recorder clock)"


# -- Fig 2 ---------------------------------------------------------------------------------


def render_rule_surfaces(
    config: FuzzyConfig, out_dir: Path, dpi: float, source: str, nodes: int = 41
) -> FigureEntry:
    """Fig 2: the rule surfaces k_a, k_b and zeta over (e, de), from the compiled tables."""
    from companion.fuzzy import OUTPUT_NAMES, compile_fis  # noqa: PLC0415

    fis = compile_fis(config)
    (e_lo, e_hi), (d_lo, d_hi) = config.inputs.e.universe, config.inputs.de.universe
    e, de = np.meshgrid(np.linspace(e_lo, e_hi, nodes), np.linspace(d_lo, d_hi, nodes))
    z = fis.evaluate_many(e.ravel(), de.ravel())
    fig = _new_figure(15, 4.8, dpi)
    outputs = config.outputs.as_tuple()
    for i, (name, var) in enumerate(zip(OUTPUT_NAMES, outputs, strict=True)):
        ax = fig.add_subplot(1, 3, i + 1, projection="3d")
        ax.plot_surface(e, de, z[:, i].reshape(e.shape), cmap="viridis", linewidth=0)
        ax.set_xlabel("e (normalized error)")
        ax.set_ylabel("de (normalized rate)")
        unit = f" ({var.unit})" if var.unit else ""
        ax.set_zlabel(f"{name}{unit}")
        ax.set_title(f"({'abc'[i]}) {name}")
    fig.suptitle(f"Fig 2. Rule surfaces of the fuzzy inference system ({source})")
    return FigureEntry(
        "fig02",
        "Fig 2. Fuzzy rule surfaces",
        _save(fig, out_dir, "fig02_rule_surfaces.png"),
        caption=f"k_a, k_b and zeta over (e, de), from the compiled tables of {source}.",
    )


# -- Fig 4 ---------------------------------------------------------------------------------


def _closest_index(tr: ObstacleTrack) -> int:
    d = np.where(np.isfinite(tr.distance_m), tr.distance_m, np.inf)
    return int(np.argmin(d)) if d.size else 0


@dataclass(frozen=True, slots=True)
class _PathAxes:
    """Fig 4's three views: 3-D (north, east, altitude), top (east-north), side (north-alt)."""

    ax3: Any
    top: Any
    side: Any

    def line(self, ned: FloatArray, **style: Any) -> None:
        """The same NED polyline in the three views."""
        n, e, alt = ned[:, 0], ned[:, 1], -ned[:, 2]
        self.ax3.plot(n, e, alt, **style)
        self.top.plot(e, n, **style)
        self.side.plot(n, alt, **style)


#: Fig 4's obstacle colours, in the order of the tracks (repeating)
_OBSTACLE_COLORS: Final = ("tab:cyan", "tab:red", "tab:purple", "black", "tab:orange", "tab:brown")


def _workspace_patch(ws: GeofenceConfig) -> Any:
    """The workspace's circle for the top view (east-north)."""
    from matplotlib.patches import Circle  # noqa: PLC0415

    return Circle(
        (ws.center_ne_m[1], ws.center_ne_m[0]),
        ws.radius_m,
        fill=False,
        ls=":",
        color="grey",
        label="workspace",
    )


def _draw_obstacle(
    axes: _PathAxes,
    tr: ObstacleTrack,
    c: str,
    path: FloatArray,
    nominal: FloatArray | None,
) -> None:
    """One obstacle at its closest approach, and its track when it moves."""
    from matplotlib.patches import Circle  # noqa: PLC0415

    ax3, top, side = axes.ax3, axes.top, axes.side
    ct = tr.center_ned_m[_thin(tr.t.size)]
    known = np.isfinite(tr.center_ned_m[:, 0])
    seen = tr.center_ned_m[known]
    moving = bool(np.ptp(seen, axis=0).max() > 0.05) if seen.shape[0] else False
    j = _closest_index(tr)
    cj = tr.center_ned_m[j]
    if moving:
        inside = _inside(ct, path, nominal)
        ax3.plot(ct[inside, 0], ct[inside, 1], -ct[inside, 2], color=c, lw=0.8, alpha=0.7)
        top.plot(ct[:, 1], ct[:, 0], color=c, lw=0.8, alpha=0.7)
        side.plot(ct[:, 0], -ct[:, 2], color=c, lw=0.8, alpha=0.7)
    label = f"{tr.id}{' (moving)' if moving else ''}"
    ax3.scatter([cj[0]], [cj[1]], [-cj[2]], color=c, s=25, label=label)
    if tr.half_height_m > 0:
        ax3.plot(
            [cj[0], cj[0]],
            [cj[1], cj[1]],
            [-cj[2] - tr.half_height_m, -cj[2] + tr.half_height_m],
            color=c,
            lw=2.5,
        )
    r = max(tr.radius_m, 0.2)
    top.add_patch(Circle((cj[1], cj[0]), r, color=c, alpha=0.6))
    hh = tr.half_height_m
    side.add_patch(
        _capsule_patch(cj[0], -cj[2], r, hh, c)
        if hh > 0
        else Circle((cj[0], -cj[2]), r, color=c, alpha=0.6)
    )


def _path_view(
    path: FloatArray, nominal: FloatArray | None, ws: GeofenceConfig | None
) -> FloatArray:
    """The points the view must hold: what was flown and planned, and the workspace."""
    box = [path]
    if nominal is not None:
        box.append(nominal)
    if ws is not None:
        cn, ce = ws.center_ne_m
        box.append(
            np.array(
                [
                    [cn - ws.radius_m, ce - ws.radius_m, -ws.max_altitude_m],
                    [cn + ws.radius_m, ce + ws.radius_m, 0.0],
                ]
            )
        )
    return np.concatenate(box)


def _frame_path_axes(axes: _PathAxes, view: FloatArray) -> None:
    """Fig 4's limits (the view's box), labels, titles, aspect and grids."""
    ax3, top, side = axes.ax3, axes.top, axes.side
    lo, hi = _bounds(view)
    ax3.set_xlim(lo[0], hi[0])
    ax3.set_ylim(lo[1], hi[1])
    ax3.set_zlim(-hi[2], -lo[2])
    top.set_xlim(lo[1], hi[1])
    top.set_ylim(lo[0], hi[0])
    side.set_xlim(lo[0], hi[0])
    side.set_ylim(-hi[2], -lo[2])
    ax3.set_xlabel("north (m)")
    ax3.set_ylabel("east (m)")
    ax3.set_zlabel("altitude (m)")
    ax3.set_title("3-D")
    top.set_xlabel("east (m)")
    top.set_ylabel("north (m)")
    top.set_title("top (north-east)")
    top.set_aspect("equal", adjustable="box")
    side.set_aspect("equal", adjustable="box")
    side.set_xlabel("north (m)")
    side.set_ylabel("altitude (m)")
    side.set_title("side (north-altitude)")
    for ax in (top, side):
        ax.grid(visible=True, alpha=0.3)


def _fig_path(
    data: FlightData,
    cfg: ReportConfig,
    tracks: list[ObstacleTrack],
    out_dir: Path,
    dpi: float,
) -> str:
    p = data.position.values[_thin(data.position.count)]
    nominal = nominal_path_points(cfg)
    fig = _new_figure(16, 5.4, dpi)
    axes = _PathAxes(
        fig.add_subplot(1, 3, 1, projection="3d"),
        fig.add_subplot(1, 3, 2),
        fig.add_subplot(1, 3, 3),
    )
    axes.line(p, color=_PATH_COLOR, lw=1.2, label="quadrotor path")
    if nominal is not None:
        axes.line(nominal, color=_NOMINAL_COLOR, ls="--", lw=1.2, label="nominal path")
    ws = cfg.workspace
    if ws is not None:
        axes.top.add_patch(_workspace_patch(ws))
    for i, tr in enumerate(tracks):
        c = _OBSTACLE_COLORS[i % len(_OBSTACLE_COLORS)]
        _draw_obstacle(axes, tr, c, data.position.values, nominal)
    # the view: what was flown and planned (movers may leave it: their tracks are clipped)
    _frame_path_axes(axes, _path_view(data.position.values, nominal, ws))
    handles, labels = axes.ax3.get_legend_handles_labels()
    fig.legend(handles[:10], labels[:10], loc="outside lower center", ncols=min(len(labels), 6))
    fig.suptitle("Fig 4. The flown path, the nominal path and the obstacles (closest approach)")
    return _save(fig, out_dir, "fig04_path.png")


def _inside(track: FloatArray, path: FloatArray, nominal: FloatArray | None) -> Any:
    """Mask of the track's points inside the box of the path (3-D axes do not clip)."""
    lo, hi = _bounds(path if nominal is None else np.concatenate([path, nominal]), 0.3)
    return np.all((track >= lo) & (track <= hi), axis=1)


def _bounds(points: FloatArray, margin: float = 0.08) -> tuple[FloatArray, FloatArray]:
    """A box around the finite points, padded, at least 2 m on every axis."""
    pts = points[np.all(np.isfinite(points), axis=1)]
    if not pts.size:
        return np.full(3, -1.0), np.full(3, 1.0)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = np.maximum((hi - lo) * margin, 1.0)
    return lo - pad, hi + pad


def _capsule_patch(x: float, y: float, r: float, hh: float, color: str) -> Any:
    from matplotlib.patches import FancyBboxPatch  # noqa: PLC0415

    return FancyBboxPatch(
        (x - r, y - hh - r), 2 * r, 2 * (hh + r), boxstyle="round,pad=0", color=color, alpha=0.6
    )


# -- Figs 5-8 ------------------------------------------------------------------------------


def _fig_wind(data: FlightData, out_dir: Path, dpi: float) -> str:
    w = data.wind
    fig = _new_figure(10, 6.5, dpi)
    axes = fig.subplots(3, 1, sharex=True)
    for ax, i, label in zip(axes, range(3), ("north (X)", "east (Y)", "down (Z)"), strict=True):
        ax.plot(w.t, w.values[:, i], lw=1.0)
        ax.set_ylabel(f"wind {label}\n(m/s)")
        ax.grid(visible=True, alpha=0.3)
    axes[-1].set_xlabel(_time_label(data))
    fig.suptitle(f"Fig 5. Wind per axis over time ({data.wind_message})")
    return _save(fig, out_dir, "fig05_wind.png")


def _fig_gain(
    data: FlightData, key: str, label: str, number: int, out_dir: Path, dpi: float
) -> str:
    g = data.gains[key]
    s = _thin(g.count)
    fig = _new_figure(10, 3.6, dpi)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(g.t[s], g.values[s, 0], lw=1.0)
    ax.set_xlabel(_time_label(data))
    ax.set_ylabel(label)
    ax.grid(visible=True, alpha=0.3)
    fig.suptitle(f"Fig {number}. The variation of {label} over time")
    return _save(fig, out_dir, f"fig{number:02d}_{label}.png")


# -- Figs 9-12 -----------------------------------------------------------------------------


def _fig_distances(
    data: FlightData, tracks: list[ObstacleTrack], threshold_m: float, out_dir: Path, dpi: float
) -> str:
    n = len(tracks)
    cols = 1 if n == 1 else 2
    rows = math.ceil(n / cols)
    fig = _new_figure(6 * cols, 2.6 * rows + 0.6, dpi)
    axes = np.atleast_1d(fig.subplots(rows, cols, sharex=True, squeeze=False).ravel())
    for ax, tr in zip(axes, tracks, strict=False):
        s = _thin(tr.t.size)
        ax.plot(tr.t[s], tr.distance_m[s], color=_PATH_COLOR, lw=1.0)
        ax.axhline(threshold_m, color=_LIMIT_COLOR, lw=1.2)
        ax.set_title(f"{tr.id} ({tr.source})", fontsize="medium")
        ax.set_ylabel("distance (m)")
        ax.grid(visible=True, alpha=0.3)
    for ax in axes[n:]:
        ax.set_visible(False)
    for ax in axes[max(0, n - cols) : n]:
        ax.set_xlabel(_time_label(data))
        ax.xaxis.set_tick_params(labelbottom=True)
    fig.suptitle(
        f"Figs 9-12. Distance from the vehicle to each obstacle's surface; red: safety "
        f"threshold {threshold_m:.2f} m (the vehicle's radius)"
    )
    return _save(fig, out_dir, "fig09_12_obstacle_distance.png")


# -- limits --------------------------------------------------------------------------------


def _fig_limits(data: FlightData, cfg: ReportConfig, out_dir: Path, dpi: float) -> str:
    lim = cfg.limits
    t = data.position.t
    v = data.velocity.values
    s = _thin(t.size)
    fig = _new_figure(10, 8, dpi)
    ax_v, ax_a, ax_t = fig.subplots(3, 1, sharex=True)
    ax_v.plot(t[s], np.hypot(v[s, 0], v[s, 1]), lw=1.0, label="flown (horizontal)")
    ax_a.plot(t[s], lateral_accel(data)[s], lw=0.8, label="flown (finite difference)")
    ax_t.plot(t[s], tilt_at_positions(data)[s], lw=1.0, label="flown (ATTITUDE)")
    sv, sa = data.setpoint_velocity, data.setpoint_accel
    if sv.count:
        q = _thin(sv.count)
        ax_v.plot(sv.t[q], np.hypot(sv.values[q, 0], sv.values[q, 1]), lw=0.8, label="commanded")
    if sa.count:
        q = _thin(sa.count)
        a = sa.values[q]
        ax_a.plot(sa.t[q], np.hypot(a[:, 0], a[:, 1]), lw=0.8, label="commanded")
        ax_t.plot(sa.t[q], commanded_tilt_deg(a), lw=0.8, label="commanded")
    if lim is not None:
        ax_v.axhline(lim.max_speed_horizontal_mps, color=_LIMIT_COLOR, ls="--", label="limit")
        ax_a.axhline(lim.max_accel_lateral_mps2, color=_LIMIT_COLOR, ls="--", label="limit")
        ax_t.axhline(lim.max_tilt_deg, color=_LIMIT_COLOR, ls="--", label="limit")
    ax_v.set_ylabel("horizontal speed\n(m/s)")
    ax_a.set_ylabel("lateral acceleration\n(m/s²)")
    ax_t.set_ylabel("tilt (deg)")
    ax_t.set_xlabel(_time_label(data))
    for ax in (ax_v, ax_a, ax_t):
        ax.grid(visible=True, alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    fig.suptitle("Speed, lateral acceleration (eq 4) and tilt against their limits")
    return _save(fig, out_dir, "limits.png")


# -- all -----------------------------------------------------------------------------------


def _closest(tracks: list[ObstacleTrack]) -> list[ObstacleTrack]:
    def key(tr: ObstacleTrack) -> float:
        d = tr.distance_m[np.isfinite(tr.distance_m)]
        return float(d.min()) if d.size else math.inf

    return sorted(tracks, key=key)[:MAX_DISTANCE_PANELS]


#: Figs 6-8: (figure number, the companion's diagnostic, its label)
_GAIN_FIGURES: Final = (
    (6, DIAGNOSTIC_NAMES[0], "k_a"),
    (7, DIAGNOSTIC_NAMES[1], "k_b"),
    (8, DIAGNOSTIC_NAMES[2], "zeta"),
)


def _gain_figures(data: FlightData, out_dir: Path, dpi: float) -> list[FigureEntry]:
    """Figs 6-8, the gains over time, each drawn or skipped with the reason."""
    out: list[FigureEntry] = []
    for number, key, label in _GAIN_FIGURES:
        title = f"Fig {number}. {label} over time"
        if key in data.gains:
            out.append(
                FigureEntry(
                    f"fig{number:02d}", title, _fig_gain(data, key, label, number, out_dir, dpi)
                )
            )
        else:
            out.append(
                FigureEntry(
                    f"fig{number:02d}",
                    title,
                    skipped=f"no {key} values (NAMED_VALUE_FLOAT): not recorded by the companion",
                )
            )
    return out


_NO_POSITION: Final = "no position data (LOCAL_POSITION_NED or GLOBAL_POSITION_INT) in the log"


def _path_figure(
    data: FlightData, cfg: ReportConfig, tracks: list[ObstacleTrack], out_dir: Path, dpi: float
) -> FigureEntry:
    """Fig 4, drawn or skipped with the reason."""
    title = "Fig 4. 3-D path, nominal path and obstacles (3-D, top, side)"
    if not data.has_position:
        return FigureEntry("fig04", title, skipped=_NO_POSITION)
    notes = []
    if nominal_path_points(cfg) is None:
        notes.append("no nominal path (no configuration for this log)")
    if not tracks:
        notes.append("no obstacles")
    return FigureEntry(
        "fig04",
        title,
        _fig_path(data, cfg, tracks, out_dir, dpi),
        caption="; ".join(notes),
    )


def _wind_figure(data: FlightData, out_dir: Path, dpi: float) -> FigureEntry:
    """Fig 5, drawn or skipped with the reason."""
    title = "Fig 5. Wind per axis over time"
    if not data.wind.count:
        return FigureEntry("fig05", title, skipped="no wind messages (WIND_COV, WIND)")
    return FigureEntry("fig05", title, _fig_wind(data, out_dir, dpi))


def _distance_figure(
    data: FlightData,
    cfg: ReportConfig,
    tracks: list[ObstacleTrack],
    obstacle_source: str,
    out_dir: Path,
    dpi: float,
) -> FigureEntry:
    """Figs 9-12, drawn (the closest obstacles) or skipped with the reason."""
    title = "Figs 9-12. Distance to each obstacle over time"
    if not data.has_position:
        return FigureEntry("fig09_12", title, skipped=_NO_POSITION)
    if not tracks:
        return FigureEntry(
            "fig09_12",
            title,
            skipped="no obstacles: no obstacle record of the companion, none reported "
            "in the log (OBSTACLE_DISTANCE_3D, ADSB_VEHICLE) and no --config scenario "
            "with obstacles",
        )
    shown = _closest(tracks)
    caption = f"obstacles {obstacle_source}"
    if len(shown) < len(tracks):
        caption += f"; the {len(shown)} closest of {len(tracks)}"
    return FigureEntry(
        "fig09_12",
        title,
        _fig_distances(data, shown, cfg.vehicle_radius_m, out_dir, dpi),
        caption=caption,
    )


def _limits_figure(data: FlightData, cfg: ReportConfig, out_dir: Path, dpi: float) -> FigureEntry:
    """The limits figure, drawn or skipped with the reason."""
    title = "Speed, lateral acceleration and tilt against their limits"
    if not data.has_position:
        return FigureEntry("limits", title, skipped=_NO_POSITION)
    caption = "" if cfg.limits is not None else "no limits (no configuration loaded)"
    return FigureEntry("limits", title, _fig_limits(data, cfg, out_dir, dpi), caption=caption)


def render_flight(
    data: FlightData,
    cfg: ReportConfig,
    tracks: list[ObstacleTrack],
    obstacle_source: str,
    out_dir: Path,
    dpi: float,
) -> list[FigureEntry]:
    """Every flight figure, drawn or skipped with the reason, in the paper's order."""
    out = [_path_figure(data, cfg, tracks, out_dir, dpi), _wind_figure(data, out_dir, dpi)]
    out.extend(_gain_figures(data, out_dir, dpi))
    out.append(_distance_figure(data, cfg, tracks, obstacle_source, out_dir, dpi))
    out.append(_limits_figure(data, cfg, out_dir, dpi))
    return out
