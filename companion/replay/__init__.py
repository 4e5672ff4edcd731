"""``companion replay``: the planner open loop over a recorded flight (.tlog), and playback.

Layers: :mod:`~companion.replay.timeline` and :mod:`~companion.replay.openloop` are the
pure core (records in, decisions and comparisons out, time from the records; the records
read by :mod:`companion.tlogread`, the one tlog reader, which the report uses too);
:mod:`~companion.replay.summary` shapes the result; :mod:`~companion.replay.files`
reads and writes files; :mod:`~companion.replay.player` plays telemetry to UDP;
:mod:`~companion.replay.cli` is the command.
"""

from companion.replay.files import NotATlogError, read_timeline, write_replay_tlog
from companion.replay.openloop import ReplayResult, ReplaySetup, run_open_loop
from companion.replay.summary import summarize
from companion.replay.timeline import Timeline, TimelineBuilder, build_timeline

__all__ = [
    "NotATlogError",
    "ReplayResult",
    "ReplaySetup",
    "Timeline",
    "TimelineBuilder",
    "build_timeline",
    "read_timeline",
    "run_open_loop",
    "summarize",
    "write_replay_tlog",
]
