"""The replay's summary (replay.json, ``--json``) and its text form (pure)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Final

from companion.link.codec import dialect
from companion.replay.openloop import ReplayResult
from companion.replay.timeline import Timeline

__all__ = ["format_summary", "summarize"]

_AUTOPILOTS: Final = {
    int(dialect.MAV_AUTOPILOT_ARDUPILOTMEGA): "ArduPilot",
    int(dialect.MAV_AUTOPILOT_PX4): "PX4",
}


def _r(x: float | None, nd: int = 6) -> float | None:
    return None if x is None else round(x, nd)


def _rl(v: list[float] | None, nd: int = 6) -> list[float] | None:
    return None if v is None else [round(x, nd) for x in v]


def _session_rows(timeline: Timeline, result: ReplayResult) -> list[dict[str, Any]]:
    """One JSON-ready object per session: what the log held, what the replay did."""
    return [
        {
            "number": s.number,
            "start_us": s.start_us,
            "duration_s": round(s.duration_s, 3),
            "messages": s.messages,
            "vehicle": f"{s.vehicle[0]}/{s.vehicle[1]}" if s.vehicle else None,
            "autopilot": _AUTOPILOTS.get(s.autopilot or -1, s.autopilot),
            "vehicle_type": s.vehicle_type,
            "position_source": rs.position_source,
            "timing": rs.timing,
            "local_positions": s.local_positions,
            "global_positions": s.global_positions,
            "decisions": rs.decisions,
            "planned_steps": rs.planned_steps,
            "recorded_setpoints": rs.recorded_setpoints,
        }
        for s, rs in zip(timeline.sessions, result.sessions, strict=True)
    ]


def _log_warnings(timeline: Timeline) -> list[str]:
    """The warnings about the log itself: no vehicle or positions, sessions, truncation."""
    out: list[str] = []
    if not any(s.vehicle for s in timeline.sessions):
        out.append("no autopilot HEARTBEAT: no vehicle to replay")
    elif not any(s.local_positions or s.global_positions for s in timeline.sessions):
        out.append("no LOCAL_POSITION_NED or GLOBAL_POSITION_INT from the vehicle")
    if len(timeline.sessions) > 1:
        out.append(
            f"{len(timeline.sessions)} sessions (gaps or reboots): "
            "the planner was reset at each one"
        )
    return out


def _replay_warnings(timeline: Timeline, result: ReplayResult) -> list[str]:
    """The warnings about the replay: nothing to compare, truncation, errors, feeds."""
    out: list[str] = []
    if result.recorded_setpoints and not result.diff.compared:
        out.append("the log's setpoints command no velocity (position targets): nothing to compare")
    st = timeline.stats
    if st.truncated:
        out.append(f"the last record is truncated ({st.truncated_bytes} bytes skipped)")
    if result.planner_errors:
        out.append(f"{len(result.planner_errors)} planner errors: braked and held")
    if result.feed_problems:
        out.append(
            f"{sum(result.feed_problems.values())} recorded MQTT feeds could not be replayed "
            f"({', '.join(f'{k} {v}' for k, v in sorted(result.feed_problems.items()))}): "
            "decisions after them may differ"
        )
    return out


def _feed_records_bad(timeline: Timeline, result: ReplayResult) -> dict[str, int]:
    """Unusable recorded MQTT feed records by kind: the replay's and the timeline's."""
    feed_bad = dict(result.feed_problems)
    for kind, n in timeline.feed_problems.items():
        feed_bad[kind.value] = feed_bad.get(kind.value, 0) + n
    return feed_bad


def summarize(
    timeline: Timeline,
    result: ReplayResult,
    *,
    file: str,
    config: str,
    mission: str | None = None,
    mission_source: str | None = None,
    warnings: Sequence[str] = (),
    outputs: dict[str, str] | None = None,
) -> dict[str, Any]:
    """One JSON-ready object: what was read, what was replayed, how it compares.

    ``mission``: the name of the mission replayed, ``mission_source`` where it came from;
    ``warnings``: the caller's (about the mission), listed before the summary's own."""
    st = timeline.stats
    diff = result.diff.summary()
    sessions = _session_rows(timeline, result)
    warnings = [*warnings, *_log_warnings(timeline), *_replay_warnings(timeline, result)]
    feed_bad = _feed_records_bad(timeline, result)
    bad_by_kind = dict(st.rejected_by_reason)
    if st.framing_bad_regions:
        bad_by_kind["bad_framing"] = st.framing_bad_regions
    return {
        "file": file,
        "config": config,
        "mission": mission,
        "mission_source": mission_source,
        "log_missions": list(timeline.missions),
        "messages": st.messages,
        "records": st.records,
        "bad_records": st.bad_records,
        "bad_records_by_kind": bad_by_kind,
        "garbage_bytes": st.garbage_bytes,
        "truncated_records": st.truncated,
        "truncated_bytes": st.truncated_bytes,
        "mavlink1_frames": st.mavlink1,
        "mavlink2_frames": st.mavlink2,
        "lost_frames": st.lost,
        "sources": {f"{a}/{b}": n for (a, b), n in sorted(timeline.sources.items())},
        "sessions": sessions,
        "planned_steps": result.planned_steps,
        "decisions": len(result.decisions),
        "decisions_by_reason": dict(sorted(result.by_reason.items())),
        "recorded_setpoints": result.recorded_setpoints,
        "max_abs_diff_mps": _r(result.diff.max_abs_diff_mps, 9),
        "compared_setpoints": diff["compared_setpoints"],
        "exact_setpoints": diff["exact_setpoints"],
        "velocity_max_abs_diff_mps": _rl(diff["velocity_max_abs_diff_mps"], 9),
        "velocity_rms_diff_mps": _rl(diff["velocity_rms_diff_mps"], 9),
        "accel_max_abs_diff_mps2": _rl(diff["accel_max_abs_diff_mps2"], 9),
        "accel_rms_diff_mps2": _rl(diff["accel_rms_diff_mps2"], 9),
        "compared_gains": diff["compared_gains"],
        "exact_gains": diff["exact_gains"],
        "gain_max_abs_diff": diff["gain_max_abs_diff"],
        "obstacle_messages": result.obstacle_messages,
        "obstacles_parsed": result.obstacles_parsed,
        "obstacle_ids": len(result.obstacle_ids),
        "late_intake_decisions": result.late_intake_decisions,
        "mqtt_feeds": result.mqtt_feeds,
        "mqtt_feeds_valid": result.mqtt_valid,
        "mqtt_feeds_bad_by_kind": dict(sorted(result.mqtt_bad.items())),
        "mqtt_obstacles": result.mqtt_obstacles,
        "mqtt_feed_records_bad": sum(feed_bad.values()),
        "mqtt_feed_records_bad_by_kind": dict(sorted(feed_bad.items())),
        "planner_errors": result.planner_errors[:10],
        "warnings": warnings,
        "outputs": outputs or {},
    }


def format_summary(s: dict[str, Any]) -> str:
    """A few lines for a terminal."""
    bad = s["bad_records_by_kind"]
    bad_txt = ", ".join(f"{k} {v}" for k, v in sorted(bad.items()))
    mission = s.get("mission")
    lines = [
        f"replay {s['file']} with {s['config']}"
        + (f", mission {mission} ({s.get('mission_source')})" if mission else ""),
        f"  read      {s['messages']:,} messages ({s['mavlink1_frames']:,} MAVLink 1, "
        f"{s['mavlink2_frames']:,} MAVLink 2); {s['bad_records']:,} bad records skipped"
        + (f" ({bad_txt})" if bad_txt else "")
        + (
            f"; {s['truncated_records']} truncated record at the end"
            if s["truncated_records"]
            else ""
        ),
    ]
    lines.extend(
        f"  session {ss['number']}  {ss['duration_s']} s, {ss['messages']:,} messages, "
        f"vehicle {ss['vehicle'] or '-'} {ss['autopilot'] or ''}, positions from "
        f"{ss['position_source'] or 'nowhere'}, decisions at {ss['timing']}: "
        f"{ss['decisions']:,} ({ss['planned_steps']:,} planned)"
        for ss in s["sessions"]
    )
    reasons = ", ".join(f"{k} {v}" for k, v in s["decisions_by_reason"].items())
    lines.append(
        f"  planned   {s['planned_steps']:,} steps of {s['decisions']:,} decisions ({reasons})"
    )
    lines.append(
        f"  obstacles {s['obstacle_messages']:,} messages, {s['obstacle_ids']} distinct obstacles"
        + (
            f"; {s['mqtt_feeds']:,} recorded MQTT feeds applied ({s['mqtt_feeds_valid']:,} "
            f"valid), {s['mqtt_feed_records_bad']} unusable"
            if s["mqtt_feeds"] or s["mqtt_feed_records_bad"]
            else ""
        )
    )
    if s["max_abs_diff_mps"] is None:
        lines.append(
            f"  compared  {s['recorded_setpoints']:,} recorded setpoints, none with a velocity "
            "to compare"
            if s["recorded_setpoints"]
            else "  compared  no recorded setpoints in the log"
        )
    else:
        vm = s["velocity_max_abs_diff_mps"]
        vr = s["velocity_rms_diff_mps"]
        lines.append(
            f"  compared  {s['compared_setpoints']:,} of {s['recorded_setpoints']:,} recorded "
            f"setpoints: {s['exact_setpoints']:,} identical; velocity difference max "
            f"{vm[0]:.4g}/{vm[1]:.4g}/{vm[2]:.4g} m/s (N/E/D), RMS "
            f"{vr[0]:.4g}/{vr[1]:.4g}/{vr[2]:.4g} m/s"
        )
    lines.extend(f"  warning   {w}" for w in s["warnings"])
    for k, v in s["outputs"].items():
        lines.append(f"  wrote     {k}: {v}")
    return "\n".join(lines)
