"""The one tlog reader: a tlog's records in; messages, sessions, the vehicle, the mission out.

Theory of operation
-------------------
The replay (:mod:`companion.replay.timeline`) and the report (:mod:`companion.report.data`)
both read a tlog through this module, so they cannot disagree on what it holds: the same
messages, the same sessions, the same vehicle. The framing is
:func:`companion.io.tlog.iter_tlog`'s and the vocabulary (the recorder's component, the
mission record, the message ids) is :mod:`companion.records`'. A :class:`TlogDecoder` is
fed the records in file order (``add(timestamp_us, frame)``); it reads no file and no clock.

Decoding
    One :class:`~companion.link.codec.MavlinkCodec` decodes every frame (MAVLink 1 and 2,
    any system id, the CRC checked against the ``ardupilotmega`` dialect). A frame the
    codec refuses (CRC mismatch, unknown message id, malformed...) is counted by reason in
    :class:`ReadStats` and yields no message; :meth:`TlogDecoder.finish` adds what the
    framing skipped (``iter_tlog``'s :class:`~companion.io.tlog.TlogStats`). A record's
    time is its stored timestamp with MAVProxy's link bits (the low 2) cleared, held below
    2**63 (a corrupted stamp can be any 64-bit value).

Sessions (:class:`SessionSpan`)
    MAVProxy appends to the same file across runs, and a vehicle can reboot within a log.
    A new session begins at the first record; at a record whose time is more than
    :data:`SESSION_GAP_S` away from the previous record's, either way; and at a position
    (LOCAL_POSITION_NED, GLOBAL_POSITION_INT) from the session's vehicle whose
    ``time_boot_ms`` is more than :data:`REBOOT_STEP_MS` before the last one's (it
    rebooted). Every record is in exactly one session; the record that shows the split
    opens the new one.

The vehicle
    Of each session: the first flight controller whose HEARTBEAT appears in it, by the
    rule of :class:`~companion.link.vehicle.VehicleTracker` (the daemon's): a vehicle
    ``type`` (not a GCS such as 255/0, not a SiK radio such as 51/68, not a camera or an
    onboard computer) and an ``autopilot`` other than MAV_AUTOPILOT_INVALID, never the
    companion's own ids. The session has no vehicle before that HEARTBEAT (the daemon reads
    nothing from its vehicle before it), and after a reboot the new session finds its
    vehicle again at the next one. Looking back over a whole session, a session in which
    no flight controller's HEARTBEAT appears at all (a log cut out of a longer one, a
    script that sent none) has a *presumed* vehicle (:attr:`SessionSpan.presumed_vehicle`):
    the source of most of its positions. The report draws that one; the replay, like the
    daemon, flies no vehicle it never heard from.

The mission
    The daemon's first record is a STATUSTEXT ``FPID mission: <name>`` from the
    recorder's component (:func:`mission_name` reads it); :func:`resolve_mission` finds
    the scenario it names, by name only (``configs/scenarios/<name>.toml``): the name comes
    from a file, so no path is ever taken from it.

Not a tlog
    A file that yields no valid message is not a tlog: :func:`not_a_tlog` says what it
    looks like (empty, an ArduPilot DataFlash log, a text file, records none of which
    holds a valid message...) in the one :class:`NotATlogError` the replay and the report
    both raise. It and :func:`resolve_mission` are this module's only functions that read
    a file.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, Generic, TypeVar

from companion.config import config_dir
from companion.errors import CompanionError, ConfigError
from companion.io.tlog import TlogStats
from companion.link.codec import MAGIC_V1, MavlinkCodec, MavMessage
from companion.link.vehicle import VehicleTracker
from companion.mission.models import Mission, load_mission
from companion.records import (
    MISSION_PREFIX,
    MSG_GLOBAL_POSITION_INT,
    MSG_HEARTBEAT,
    MSG_LOCAL_POSITION_NED,
    MSG_STATUSTEXT,
    RECORDER_COMPONENT_ID,
)

__all__ = [
    "POSITION_MESSAGE_IDS",
    "REBOOT_STEP_MS",
    "SESSION_GAP_S",
    "NotATlogError",
    "ReadStats",
    "SessionSpan",
    "Source",
    "TlogDecoder",
    "mavlink_text",
    "mission_name",
    "not_a_tlog",
    "resolve_mission",
]

#: A silence (or a step back) of the record clock longer than this starts a new session, s.
SESSION_GAP_S: Final = 60.0
#: The vehicle's time_boot_ms stepping back by more than this is a reboot: a new session.
REBOOT_STEP_MS: Final = 1000
#: The vehicle's positions: they carry the clock the reboot rule watches.
POSITION_MESSAGE_IDS: Final = frozenset({MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT})

Source = tuple[int, int]  # (system id, component id)

_GAP_US: Final = SESSION_GAP_S * 1e6
_MAX_T_US: Final = (1 << 63) - 4  # the largest record time kept (int64, link bits 0)
_DATAFLASH_MAGIC: Final = b"\xa3\x95"
#: a mission name from a log is looked up only as a plain file name under configs/scenarios
_MISSION_NAME: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class NotATlogError(CompanionError):
    """The file holds no MAVLink telemetry log (``reason`` says what it looks like)."""

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: not a tlog: {reason}")


@dataclass(slots=True)
class ReadStats:
    """What the tlog held: records, valid messages, and the *bad records*: the bad regions
    the framing skipped plus the well-framed records the codec refused, by reason. A
    truncated last record is counted apart: a log cut short by a killed recorder is not
    corrupt."""

    records: int = 0
    messages: int = 0
    mavlink1: int = 0
    mavlink2: int = 0
    rejected_frames: int = 0  # well framed, refused by the codec
    rejected_by_reason: dict[str, int] = field(default_factory=dict)
    framing_bad_regions: int = 0  # iter_tlog's bad regions
    garbage_bytes: int = 0
    truncated: int = 0
    truncated_bytes: int = 0
    lost: int = 0  # gaps in the senders' sequence numbers

    @property
    def bad_records(self) -> int:
        return self.framing_bad_regions + self.rejected_frames


@dataclass(slots=True)
class SessionSpan:
    """One session of a log (module notes): its records, its vehicle."""

    number: int  # 1, 2, ... in file order
    first_index: int  # its first record's index in the file
    start_us: int  # its first record's time (link bits cleared)
    end_us: int = 0  # its last record's time
    last_index: int = 0  # its last record's index
    vehicle: Source | None = None  # by VehicleTracker's rule, from its HEARTBEAT on
    autopilot: int | None = None  # MAV_AUTOPILOT of that HEARTBEAT
    vehicle_type: int | None = None  # MAV_TYPE of that HEARTBEAT
    positions_by_source: dict[Source, int] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return (self.end_us - self.start_us) / 1e6

    @property
    def presumed_vehicle(self) -> Source | None:
        """The vehicle, or, in a session with no flight controller's HEARTBEAT, the source
        of most of its positions (the first of equals); None if it has none either."""
        if self.vehicle is not None:
            return self.vehicle
        by_source = self.positions_by_source
        if not by_source:
            return None
        return max(by_source, key=by_source.__getitem__)


S = TypeVar("S", bound=SessionSpan)


class TlogDecoder(Generic[S]):
    """Feed records in file order with :meth:`add` (module notes).

    ``session_type`` makes each session (a :class:`SessionSpan`, or a subclass that
    carries more); ``companion_ids``: the companion's own (system, component), never taken
    for the vehicle (as in the daemon). After each :meth:`add`, :attr:`index`,
    :attr:`t_us` and :attr:`session` are the record's.
    """

    def __init__(self, session_type: type[S], *, companion_ids: Source = (1, 191)) -> None:
        self._session_type = session_type
        self._companion = companion_ids
        self.codec = MavlinkCodec(system_id=255, component_id=250)
        self.stats = ReadStats()
        self.sessions: list[S] = []
        self._session: S | None = None
        self.index = -1  # the last record's index
        self.t_us = 0  # the last record's time (us, link bits cleared)
        self._tracker: VehicleTracker | None = None
        self._last_boot_ms: int | None = None

    @property
    def session(self) -> S:
        """The session of the last record (after the first :meth:`add`)."""
        s = self._session
        if s is None:
            raise LookupError("no record yet: no session")
        return s

    def add(self, timestamp_us: int, frame: bytes) -> MavMessage | None:
        """Take one record (its stored timestamp, link bits included, and its frame): the
        message it holds, or None when the codec refused the frame."""
        index = self.index + 1
        self.index = index
        prev_t_us = self.t_us
        t_us = min(timestamp_us & ~3, _MAX_T_US)
        self.t_us = t_us
        st = self.stats
        st.records += 1
        session = self._session
        if session is None or abs(t_us - prev_t_us) > _GAP_US:
            session = self._begin(index, t_us)
        session.end_us = t_us
        session.last_index = index
        msg = self.codec.receive_frame(frame)
        if msg is None:
            st.rejected_frames += 1
            err = self.codec.last_error
            reason = err.reason.value if err is not None else "rejected"
            st.rejected_by_reason[reason] = st.rejected_by_reason.get(reason, 0) + 1
            return None
        st.messages += 1
        if frame[0] == MAGIC_V1:
            st.mavlink1 += 1
        else:
            st.mavlink2 += 1
        mid = msg.get_msgId()
        if mid in POSITION_MESSAGE_IDS:
            self._position(session, msg, index, t_us, prev_t_us)
        elif mid == MSG_HEARTBEAT:
            self._heartbeat(session, msg)
        return msg

    def finish(self, tlog_stats: TlogStats | None = None) -> ReadStats:
        """The counts, with what the framing skipped (``iter_tlog``'s stats) added."""
        st = self.stats
        st.lost = self.codec.stats.lost
        if tlog_stats is not None:
            st.framing_bad_regions = tlog_stats.bad_records
            st.garbage_bytes = tlog_stats.garbage_bytes
            st.truncated = tlog_stats.truncated
            st.truncated_bytes = tlog_stats.truncated_bytes
        return st

    # ------------------------------------------------------------------ internals
    def _begin(self, index: int, t_us: int) -> S:
        s = self._session_type(number=len(self.sessions) + 1, first_index=index, start_us=t_us)
        self.sessions.append(s)
        self._session = s
        self._tracker = VehicleTracker(
            companion_system_id=self._companion[0], companion_component_id=self._companion[1]
        )
        self._last_boot_ms = None
        return s

    def _position(self, session: S, msg: MavMessage, index: int, t_us: int, prev_t_us: int) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == session.vehicle:
            boot = int(msg.time_boot_ms)
            last = self._last_boot_ms
            if last is not None and boot < last - REBOOT_STEP_MS:
                # a reboot: this record opens the next session, which finds its vehicle
                # again at the next HEARTBEAT
                session.end_us, session.last_index = prev_t_us, index - 1
                session = self._begin(index, t_us)
                session.end_us, session.last_index = t_us, index
            else:
                self._last_boot_ms = boot
        elif session.vehicle is None and src != self._companion:
            counts = session.positions_by_source
            counts[src] = counts.get(src, 0) + 1

    def _heartbeat(self, session: S, msg: MavMessage) -> None:
        tracker = self._tracker
        if tracker is None or tracker.known:
            return
        tracker.handle(msg, 0.0)
        if tracker.system_id is not None and tracker.component_id is not None:
            session.vehicle = (tracker.system_id, tracker.component_id)
            session.autopilot = int(msg.autopilot)
            session.vehicle_type = int(msg.type)


def mavlink_text(value: object) -> str:
    """A STATUSTEXT's (or a NAMED_VALUE's) text as a ``str``, up to its first NUL."""
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    return str(value).split("\x00", 1)[0]


def mission_name(msg: MavMessage) -> str | None:
    """The mission a message names: ``<name>`` of a STATUSTEXT ``FPID mission: <name>``
    from the recorder's component (:data:`~companion.records.RECORDER_COMPONENT_ID`);
    None for any other message."""
    if msg.get_msgId() != MSG_STATUSTEXT or msg.get_srcComponent() != RECORDER_COMPONENT_ID:
        return None
    text = mavlink_text(msg.text)
    if not text.startswith(MISSION_PREFIX):
        return None
    return text[len(MISSION_PREFIX) :].strip()


def resolve_mission(name: str) -> tuple[Mission | None, str]:
    """The scenario a log's mission record names, and where it came from; or None and why
    not. Only ``configs/scenarios/<name>.toml`` is looked at (the name comes from a file)."""
    if not _MISSION_NAME.fullmatch(name) or name.endswith(".toml"):
        return None, "not a plain scenario name"
    folder = (config_dir() / "scenarios").resolve()
    # not resolve_mission_path(name): a file of that name in the working folder would win
    path = (folder / f"{name}.toml").resolve()
    if path.parent != folder:
        return None, "not a plain scenario name"
    if not path.is_file():
        return None, f"no {path}"
    try:
        sc = load_mission(path)
    except ConfigError as exc:
        return None, f"{path} does not load ({exc})"
    if sc.name != name:
        return None, f"{path} is scenario {sc.name!r}, not {name!r}"
    return sc, str(path)


def not_a_tlog(path: str | os.PathLike[str], stats: ReadStats) -> NotATlogError:
    """The error for a file that gave no valid message, saying what it looks like
    (``stats``: what reading it counted, framing included)."""
    p = Path(path)
    if p.is_dir():
        return NotATlogError(str(p), "it is a folder")
    size = p.stat().st_size
    if size == 0:
        return NotATlogError(str(p), "the file is empty")
    with p.open("rb") as fh:
        head = fh.read(4096)
    if head.startswith(_DATAFLASH_MAGIC):
        return NotATlogError(
            str(p), "it looks like an ArduPilot DataFlash log (.bin), not a telemetry log"
        )
    if stats.records:
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(stats.rejected_by_reason.items()))
        return NotATlogError(
            str(p),
            f"none of its {stats.records} record(s) holds a valid MAVLink message ({reasons})",
        )
    try:
        head.decode("utf-8")
    except UnicodeDecodeError:
        pass
    else:
        return NotATlogError(str(p), "it is a text file")
    return NotATlogError(
        str(p),
        f"no record of an 8-byte timestamp and a MAVLink frame in its {size:,} bytes "
        f"({stats.garbage_bytes:,} bytes of garbage)",
    )
