"""Replay throughput against pymavlink's own parsing of the same tlog, in the same run.

``replay_msgs_per_s``: valid messages per second through the whole replay core (framing,
decoding with the CRC checked, the timeline, the planner open loop at every position with
the daemon's failsafes), configuration ``configs/companion.toml``; planner built (and its
fuzzy tables compiled) before the clock starts. ``replay_vs_pymavlink``: pymavlink's time
for ``mavutil.mavlink_connection(path, robust_parsing=True)`` + ``recv_match()`` to the
end of the same file (MAVLink 2 ``ardupilotmega``), divided by ours: above 1 the replay,
planning included, beats a bare pymavlink parse. Best of 3 each (1 with ``quick``).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from companion.replay.files import read_timeline
from companion.replay.openloop import ReplaySetup, run_open_loop

__all__ = ["bench_replay"]


def _pymavlink_parse(path: Path) -> tuple[float, int]:
    old = os.environ.get("MAVLINK20")
    os.environ["MAVLINK20"] = "1"
    try:
        from pymavlink import mavutil  # noqa: PLC0415 - a tool-side import, as DESIGN says

        t0 = time.perf_counter()
        conn: Any = mavutil.mavlink_connection(
            str(path), dialect="ardupilotmega", robust_parsing=True
        )
        n = 0
        try:
            while conn.recv_match() is not None:
                n += 1
        finally:
            conn.close()
        return time.perf_counter() - t0, n
    finally:
        if old is None:
            os.environ.pop("MAVLINK20", None)
        else:
            os.environ["MAVLINK20"] = old


def bench_replay(path: Path, *, quick: bool = False) -> dict[str, float]:
    from companion.planner.build import build_planner  # noqa: PLC0415
    from companion.settings import load_companion_config  # noqa: PLC0415
    from sim_bridge.scenario import load_scenario  # noqa: PLC0415

    cfg = load_companion_config(None, environ={})
    scenario = load_scenario(cfg.mission.scenario)
    setup = ReplaySetup.from_config(cfg, scenario, build_planner(scenario))
    repeats = 1 if quick else 3
    ours = theirs = float("inf")
    messages = planned = 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        tl = read_timeline(path, companion_ids=setup.companion_ids)
        result = run_open_loop(tl, setup)
        ours = min(ours, time.perf_counter() - t0)
        messages, planned = tl.stats.messages, result.planned_steps
        t, _n = _pymavlink_parse(path)
        theirs = min(theirs, t)
    return {
        "replay_msgs_per_s": round(messages / ours, 1),
        "replay_vs_pymavlink": round(theirs / ours, 3),
        "replay_s": round(ours, 4),
        "replay_pymavlink_s": round(theirs, 4),
        "replay_messages": float(messages),
        "replay_planned_steps": float(planned),
    }
