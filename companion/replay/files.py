"""The replay's file edge: read a tlog into a timeline, write replay.tlog and replay.json.

``replay.tlog`` is the flight as the replayed companion would have lived it: every record
of the input (the vehicle's telemetry, the ground station's, with their timestamps and
link bits) except the recorded setpoints and ``FPID_*`` diagnostics, which are replaced by
the replay's own -- SET_POSITION_TARGET_LOCAL_NED and NAMED_VALUE_FLOAT FPID_KA, KB, ZETA,
E, DE, EM, as the daemon sends them, MAVLink 2 from the configured companion ids, on
MAVProxy's link 3 (sent) -- at the records where it decided. Records the codec refused are
dropped; the recorder's own records (component 155: the obstacle snapshots, the recorded
MQTT feeds) are copied like the rest. Any pymavlink tool reads it, and so do ``companion
report`` and the demo's metrics, as they read a flight of the daemon.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Final

from companion.io.tlog import LINK_SENT, TlogRecord, TlogStats, TlogWriter, iter_tlog
from companion.link.codec import MavlinkCodec
from companion.records import DIAGNOSTIC_NAMES
from companion.replay.openloop import ReplayDecision, ReplayResult
from companion.replay.timeline import Source, Timeline, TimelineBuilder
from companion.tlogread import NotATlogError, not_a_tlog

__all__ = ["NotATlogError", "read_timeline", "write_replay_json", "write_replay_tlog"]

_PROGRESS_EVERY: Final = 2048  # records between progress callbacks


def _records(
    path: Path, stats: TlogStats, progress: Callable[[int], None] | None
) -> Iterator[TlogRecord]:
    if progress is None:
        yield from iter_tlog(path, stats=stats)
        return
    done = 0
    for i, rec in enumerate(iter_tlog(path, stats=stats)):
        if not i % _PROGRESS_EVERY:
            progress(done)
        done += 8 + len(rec.frame)
        yield rec
    progress(done)


def read_timeline(
    path: Path,
    *,
    companion_ids: Source = (1, 191),
    progress: Callable[[int], None] | None = None,
) -> Timeline:
    """The timeline of the tlog at ``path``; :class:`~companion.tlogread.NotATlogError`
    (the reader's, also importable from here) if it has no message.

    ``progress`` is called now and then with the bytes read so far.
    """
    stats = TlogStats()
    b = TimelineBuilder(companion_ids=companion_ids)
    add = b.add
    for ts, frame in _records(path, stats, progress):
        add(ts, frame)
    tl = b.finish(stats)
    if tl.stats.messages == 0:
        raise not_a_tlog(path, tl.stats)
    return tl


def _emit(w: TlogWriter, codec: MavlinkCodec, d: ReplayDecision) -> None:
    ts = d.t_us
    w.write(ts, codec.send(d.setpoint), link=LINK_SENT)
    if d.gains is not None:
        for name, value in zip(DIAGNOSTIC_NAMES, d.gains, strict=True):
            frame = codec.encode(
                "NAMED_VALUE_FLOAT", time_boot_ms=d.time_boot_ms, name=name, value=value
            )
            w.write(ts, frame, link=LINK_SENT)


def write_replay_tlog(
    source: Path, dest: Path, timeline: Timeline, result: ReplayResult, *, companion_ids: Source
) -> int:
    """Write ``dest`` (see the module notes); returns the number of records written.

    Written beside ``dest`` first and renamed into place, so a reader never sees half a
    file and an old ``dest`` is replaced whole.
    """
    codec = MavlinkCodec(system_id=companion_ids[0], component_id=companion_ids[1])
    decisions = sorted(result.decisions, key=lambda d: d.anchor_index)
    skip = result.replaced_indices | timeline.rejected_indices
    partial = dest.with_name(dest.name + ".partial")
    partial.unlink(missing_ok=True)
    n = len(decisions)
    j = 0
    with TlogWriter(path=partial) as w:
        for i, rec in enumerate(iter_tlog(source)):
            while j < n and decisions[j].anchor_index <= i:
                _emit(w, codec, decisions[j])
                j += 1
            if i not in skip:
                w.write(rec.timestamp_us, rec.frame)
        while j < n:
            _emit(w, codec, decisions[j])
            j += 1
        written = w.records
    partial.replace(dest)
    return written


def write_replay_json(dest: Path, summary: dict[str, Any]) -> None:
    partial = dest.with_name(dest.name + ".partial")
    partial.write_text(json.dumps(summary, indent=2) + "\n")
    partial.replace(dest)
