"""The report's ``index.html``: notes, the summary table, the figures, the message counts.

Plain HTML with relative image links (the folder can be moved or zipped as a whole), every
value escaped. No matplotlib here.
"""

from __future__ import annotations

import datetime as dt
import html
import math
from dataclasses import dataclass, field
from pathlib import Path

from companion.planner.limits import LimitsConfig
from companion.report.analysis import ReportConfig, WindowStats
from companion.report.data import FlightData
from companion.report.figures import FigureEntry

__all__ = ["OBSTACLE_NOTES", "ReportPage", "write_index"]

_STYLE = """
body { font-family: sans-serif; margin: 2em; max-width: 1400px; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: left; }
th { background: #eee; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
img { max-width: 100%; border: 1px solid #ddd; }
.skipped { color: #a33; }
.note { color: #555; }
"""


@dataclass(slots=True)
class ReportPage:
    """Everything the page shows."""

    title: str
    figures: list[FigureEntry]
    notes: list[str] = field(default_factory=list)
    data: FlightData | None = None
    config: ReportConfig | None = None
    windows: list[WindowStats] = field(default_factory=list)
    obstacle_source: str = ""
    obstacle_kind: str = ""  # "record" | "scenario" | "log" | "" (none)


def _e(x: object) -> str:
    return html.escape(str(x), quote=True)


def _num(x: float, digits: int = 2, unit: str = "") -> str:
    if x is None or not math.isfinite(x):
        return "–"
    return f"{x:.{digits}f}{unit}"


def _vs(value: float, limit: float | None, digits: int = 2) -> str:
    if limit is None:
        return _num(value, digits)
    # MAVLink floats are float32: a value at its limit reads up to ~1e-7 relatively above it
    flag = " (over)" if math.isfinite(value) and value > limit * (1 + 1e-5) + 1e-6 else ""
    return f"{_num(value, digits)} / {_num(limit, digits)}{flag}"


def _utc(unix_s: float | None) -> str:
    if unix_s is None or not math.isfinite(unix_s) or not 0 < unix_s < 1e11:
        return "–"
    return dt.datetime.fromtimestamp(unix_s, tz=dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


_Rows = list[tuple[str, list[str]]]


def _flight_rows(wins: list[WindowStats], lim: LimitsConfig | None) -> _Rows:
    """The summary's rows of what was flown, against the limits where there are some."""
    h_lim = lim.max_speed_horizontal_mps if lim else None
    up = lim.max_speed_up_mps if lim else None
    down = lim.max_speed_down_mps if lim else None
    a_lim = lim.max_accel_lateral_mps2 if lim else None
    t_lim = lim.max_tilt_deg if lim else None
    return [
        ("position samples", [str(w.samples) for w in wins]),
        ("time span (s)", [f"{_num(w.t_first_s, 2)} – {_num(w.t_last_s, 2)}" for w in wins]),
        ("duration (s)", [_num(w.duration_s, 2) for w in wins]),
        ("distance flown (m)", [_num(w.distance_flown_m, 2) for w in wins]),
        ("max speed, 3-D (m/s)", [_num(w.max_speed_mps, 3) for w in wins]),
        (
            "max horizontal speed / limit (m/s)",
            [_vs(w.max_horizontal_speed_mps, h_lim) for w in wins],
        ),
        ("max climb rate / limit (m/s)", [_vs(w.max_climb_mps, up) for w in wins]),
        ("max descent rate / limit (m/s)", [_vs(w.max_descent_mps, down) for w in wins]),
        (
            "max lateral acceleration, flown / limit (m/s²)",
            [_vs(w.max_lateral_accel_mps2, a_lim) for w in wins],
        ),
        ("max tilt, flown / limit (deg)", [_vs(w.max_tilt_deg, t_lim, 1) for w in wins]),
    ]


def _commanded_rows(wins: list[WindowStats], lim: LimitsConfig | None) -> _Rows:
    """The summary's rows of what was commanded (none when no window has setpoints)."""
    if not any(w.commanded for w in wins):
        return []
    h_lim = lim.max_speed_horizontal_mps if lim else None
    a_lim = lim.max_accel_lateral_mps2 if lim else None
    t_lim = lim.max_tilt_deg if lim else None
    return [
        (
            "max commanded horizontal speed / limit (m/s)",
            [_vs(w.commanded.get("max_horizontal_speed_mps", math.nan), h_lim) for w in wins],
        ),
        (
            "max commanded lateral acceleration / limit (m/s²)",
            [_vs(w.commanded.get("max_lateral_accel_mps2", math.nan), a_lim) for w in wins],
        ),
        (
            "max commanded tilt / limit (deg)",
            [_vs(w.commanded.get("max_tilt_deg", math.nan), t_lim, 1) for w in wins],
        ),
    ]


def _clearance_rows(wins: list[WindowStats]) -> _Rows:
    """The summary's clearance rows: all obstacles, then each, the closest first."""
    ids: list[str] = []
    for w in wins:
        ids.extend(i for i in w.min_clearance_by_obstacle_m if i not in ids)

    def closest(oid: str) -> float:  # the last window's (the companion's) closest first
        for w in reversed(wins):
            if oid in w.min_clearance_by_obstacle_m:
                return w.min_clearance_by_obstacle_m[oid]
        return math.inf

    ids.sort(key=closest)
    if not ids:
        return []
    rows: _Rows = [("min clearance, all obstacles (m)", [_num(w.min_clearance_m, 3) for w in wins])]
    rows.extend(
        (
            f"min clearance to {oid} (m)",
            [_num(w.min_clearance_by_obstacle_m.get(oid, math.nan), 3) for w in wins],
        )
        for oid in ids
    )
    return rows


def _gain_rows(wins: list[WindowStats]) -> _Rows:
    """The summary's rows of the planner's gains, for those recorded in some window."""
    return [
        (
            f"{label} range",
            [
                f"{_num(w.gains[label][0], 3)} – {_num(w.gains[label][1], 3)}"
                if label in w.gains
                else "–"
                for w in wins
            ],
        )
        for label in ("k_a", "k_b", "zeta")
        if any(label in w.gains for w in wins)
    ]


def _summary_rows(page: ReportPage) -> _Rows:
    data, cfg, wins = page.data, page.config, page.windows
    assert data is not None
    lim = cfg.limits if cfg is not None else None
    return [
        *_flight_rows(wins, lim),
        *_commanded_rows(wins, lim),
        *_clearance_rows(wins),
        *_gain_rows(wins),
    ]


def _log_rows(page: ReportPage) -> list[tuple[str, str]]:
    d = page.data
    assert d is not None
    st = d.tlog_stats
    return [
        (
            "file",
            f"{d.path.name} ({d.path.stat().st_size:,} bytes)" if d.path.exists() else d.path.name,
        ),
        ("recorded", f"{_utc(d.first_unix_s)} → {_utc(d.last_unix_s)}"),
        (
            "log duration, recorder clock (s)",
            _num((d.last_unix_s or 0.0) - (d.first_unix_s or 0.0), 1),
        ),
        ("records", f"{d.records:,}"),
        ("valid messages", f"{d.messages:,} of {len(d.message_counts)} types"),
        (
            "frames dropped by the decoder",
            ", ".join(f"{k} {v:,}" for k, v in d.dropped.items()) or "none",
        ),
        (
            "bad regions / truncated records in the file",
            f"{st.bad_records} ({st.garbage_bytes:,} bytes) / {st.truncated}",
        ),
        (
            "vehicle (system/component)",
            f"{d.vehicle[0]}/{d.vehicle[1]}" if d.vehicle else "none found",
        ),
        ("time base", f"{d.time_base}, {d.segments} segment(s)"),
        (
            "position samples (from GLOBAL_POSITION_INT)",
            f"{d.position.count:,} ({int(d.position_from_global.sum()):,}"
            + (f", placed by {d.global_origin}" if d.global_origin else "")
            + ")",
        ),
        ("attitude / wind samples", f"{d.attitude.count:,} / {d.wind.count:,}"),
        (
            "setpoints (SET_POSITION_TARGET_LOCAL_NED), sent by the recorder",
            f"{d.setpoints:,}, {d.companion_setpoints:,}",
        ),
        (
            "planner values (FPID_*)",
            ", ".join(f"{k} {v.count:,}" for k, v in d.gains.items()) or "none",
        ),
        (
            "obstacle reports",
            ", ".join(f"{k} {v:,}" for k, v in d.obstacle_reports.items()) or "none",
        ),
        (
            "obstacle record (FPID_OBN snapshots), incomplete dropped",
            f"{d.record_snapshots:,}, {d.record_incomplete:,}",
        ),
        ("obstacles drawn", page.obstacle_source or "none"),
        (
            "mission (the log's FPID mission record)",
            ", ".join(dict.fromkeys(d.missions)) or "none",
        ),
        ("configuration", page.config.source if page.config else "none"),
    ]


#: index.html's note on the obstacles, by where they came from (ReportPage.obstacle_kind)
OBSTACLE_NOTES = {
    "record": (
        "Obstacles: the set the companion's planner used, from its obstacle record in the "
        "tlog (real ids and sizes, whatever fed them: MQTT, MAVLink, the configuration). "
        "The record is written only when the set changes, at most at its rate (5 Hz by "
        "default): between snapshots an obstacle exists while the last snapshot holds it "
        "(one missing from a snapshot has expired: no distance until it comes back), its "
        "centre is interpolated between its two recorded centres, or moved on with its "
        "recorded velocity when the next snapshot no longer holds it; the last snapshot "
        "holds until the companion's last message in the log. Recorded centres are as the "
        "feed last reported them, so they can lag the truth by a feed period or more; with "
        "--config the scenario's simulated truth is drawn instead."
    ),
    "scenario": (
        "Obstacles: the --config scenario's, moved in the log's time (a simulation's truth)."
    ),
    "log": (
        "Obstacles: as reported in the log (OBSTACLE_DISTANCE_3D: a point on the surface, "
        "radius 0; ADSB_VEHICLE: a centre with a guessed radius); the log has no obstacle "
        "record of the companion."
    ),
}


def _head_html(page: ReportPage) -> list[str]:
    """The page's head, its title and its notes."""
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{_e(page.title)}</title><style>{_STYLE}</style></head><body>",
        f"<h1>{_e(page.title)}</h1>",
    ]
    if page.notes:
        parts.append("<ul class='note'>")
        parts.extend(f"<li>{_e(n)}</li>" for n in page.notes)
        parts.append("</ul>")
    return parts


def _summary_html(page: ReportPage) -> list[str]:
    """The summary table with its notes (the page has windows)."""
    parts = ["<table><tr><th></th>"]
    parts.extend(f"<th>{_e(w.name)}</th>" for w in page.windows)
    parts.append("</tr>")
    for label, values in _summary_rows(page):
        cells = "".join(f"<td class='num'>{_e(v)}</td>" for v in values)
        parts.append(f"<tr><th>{_e(label)}</th>{cells}</tr>")
    parts.append("</table>")
    r = page.config.vehicle_radius_m if page.config else 0.0
    parts.append(
        f"<p class='note'>Clearance: distance from the vehicle's centre to the "
        f"obstacle's surface minus the vehicle's radius ({r:.2f} m). Lateral "
        "acceleration as flown: finite difference of the reported velocity between "
        "consecutive position samples (noisy). 'companion in control': position samples "
        "recorded after the companion's first setpoint.</p>"
    )
    note = OBSTACLE_NOTES.get(page.obstacle_kind)
    if note:
        parts.append(f"<p class='note' id='obstacle-source'>{_e(note)}</p>")
    return parts


def _log_html(page: ReportPage) -> list[str]:
    """The log's facts and the flight summary (none without a log)."""
    if page.data is None:
        return []
    parts = ["<h2>Log</h2><table>"]
    parts.extend(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in _log_rows(page))
    parts.append("</table>")
    parts.append("<h2>Summary</h2>")
    if page.windows:
        parts.extend(_summary_html(page))
    else:
        parts.append(
            "<p class='skipped'>No position data (LOCAL_POSITION_NED or "
            "GLOBAL_POSITION_INT) in this log: no flight summary.</p>"
        )
    return parts


def _figures_html(figures: list[FigureEntry]) -> list[str]:
    """The figures skipped (with the reasons), then those drawn."""
    parts: list[str] = []
    drawn = [f for f in figures if f.file]
    skipped = [f for f in figures if not f.file]
    if skipped:
        parts.append("<h2>Figures skipped</h2><ul class='skipped'>")
        parts.extend(
            f"<li id='skipped-{_e(f.key)}'>{_e(f.title)}: {_e(f.skipped)}</li>" for f in skipped
        )
        parts.append("</ul>")
    if drawn:
        parts.append("<h2>Figures</h2>")
    for f in drawn:
        assert f.file is not None
        parts.append(f"<h3 id='{_e(f.key)}'>{_e(f.title)}</h3>")
        if f.caption:
            parts.append(f"<p class='note'>{_e(f.caption)}</p>")
        parts.append(
            f"<p><a href='{_e(f.file)}'><img src='{_e(f.file)}' alt='{_e(f.title)}'></a></p>"
        )
    return parts


def _message_counts_html(data: FlightData | None) -> list[str]:
    """The log's messages by type (none without a log or messages)."""
    if data is None or not data.message_counts:
        return []
    parts = ["<h2>Messages by type</h2><table><tr><th>type</th><th>count</th></tr>"]
    parts.extend(
        f"<tr><td>{_e(k)}</td><td class='num'>{v:,}</td></tr>"
        for k, v in data.message_counts.items()
    )
    parts.append("</table>")
    return parts


def write_index(page: ReportPage, out_dir: Path) -> Path:
    """Write ``out_dir/index.html`` and return its path."""
    parts = [
        *_head_html(page),
        *_log_html(page),
        *_figures_html(page.figures),
        *_message_counts_html(page.data),
        "</body></html>",
    ]
    path = out_dir / "index.html"
    path.write_text("\n".join(parts) + "\n", encoding="utf-8")
    return path
