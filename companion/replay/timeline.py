"""Tlog records -> a timeline of the messages the replay needs (pure, sans-IO).

Theory of operation
-------------------
A :class:`TimelineBuilder` is fed the records of a tlog in file order (``add(timestamp_us,
frame)``, e.g. from :func:`companion.io.tlog.iter_tlog`); it never reads a file or a clock.
Every frame is decoded by one :class:`~companion.link.codec.MavlinkCodec` (MAVLink 1 and 2,
any system id, CRC checked against the ``ardupilotmega`` dialect), and :meth:`finish`
returns a :class:`Timeline`:

* **counts** (:class:`ReadStats`): records, valid messages, MAVLink 1 / 2 frames, and the
  *bad records*: the bad regions the tlog framing skipped (``iter_tlog``'s ``bad_records``)
  plus the well-framed records the codec rejected (CRC mismatch, unknown message id,
  malformed...), by reason. A truncated last record is counted apart (``truncated``): a
  log cut short by a killed recorder is not corrupt. These are the numbers pymavlink's
  ``BAD_DATA`` gives for the same files (``tests/data/tlogs/SOURCES.md``).
* **sessions** (:class:`Session`): MAVProxy appends to the same file across runs, so one
  tlog can hold several sessions hours apart. A new session begins when the record clock
  jumps by more than :data:`SESSION_GAP_S` either way, or when the vehicle's
  ``time_boot_ms`` steps back by more than :data:`REBOOT_STEP_MS` (it rebooted). The
  replay starts every session from scratch (planner, vehicle, obstacles): a plan never
  spans a gap as if the flight had been continuous.
* **the vehicle** of each session: the first flight controller whose HEARTBEAT appears,
  by the rule of :class:`~companion.link.vehicle.VehicleTracker` (not a GCS such as 255/0,
  not a SiK radio such as 51/68, not a camera or an onboard computer).
* **the recorded companion** of each session: the sources of the ``FPID_KA``
  NAMED_VALUE_FLOAT the companion daemon sends after every decision. A session that has
  one is one of the project's own flights; its decisions can be replayed one for one.
* **events**: only the messages the replay reads (:data:`KEPT_MESSAGE_IDS`), with their
  record index and timestamp (MAVProxy's link bits, the low 2 bits, cleared and kept
  apart), and the markers of the recorded MQTT feeds. Everything else is counted and
  dropped, so a long log costs little memory.
* **recorded MQTT feeds** (:mod:`companion.obstacles.feed_record`): the TUNNEL frames the
  daemon writes for every MQTT payload it applied. Each marker is an event at its record;
  the payload's data frames (written later) are collected by a
  :class:`~companion.obstacles.feed_record.FeedRecordReader` and kept compressed,
  ``Timeline.feeds`` by the marker's record index; frames that do not fit are counted in
  ``Timeline.feed_problems``. ``Timeline.rx_ordinal`` gives, per record, how many records
  received by the daemon (link bits 0, its convention for frames in) there were up to and
  including it since its run began (the ``FPID mission:`` STATUSTEXT it writes first): a
  marker's count of messages taken in places the feed among them.

Link bits are kept but never trusted for direction: logs written without MAVProxy's
convention (QGroundControl, Mission Planner) have arbitrary low bits.
"""

from __future__ import annotations

from array import array
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Final, NamedTuple

from companion.io.tlog import LINK_RECEIVED, TlogStats
from companion.link.codec import MAGIC_V1, MavlinkCodec, MavMessage, dialect
from companion.link.vehicle import VehicleTracker
from companion.obstacles.feed_record import (
    FEED_DATA,
    FEED_MARK,
    FeedProblem,
    FeedRecordReader,
    RecordedFeed,
)
from companion.obstacles.record import MISSION_PREFIX, RECORDER_COMPONENT_ID

__all__ = [
    "KEPT_MESSAGE_IDS",
    "REBOOT_STEP_MS",
    "SESSION_GAP_S",
    "Event",
    "ReadStats",
    "Session",
    "Timeline",
    "TimelineBuilder",
    "build_timeline",
]

#: A silence (or a step back) of the record clock longer than this starts a new session.
SESSION_GAP_S: Final = 60.0
#: The vehicle's time_boot_ms stepping back by more than this is a reboot: a new session.
REBOOT_STEP_MS: Final = 1000

MSG_HEARTBEAT: Final = int(dialect.MAVLINK_MSG_ID_HEARTBEAT)
MSG_ATTITUDE: Final = int(dialect.MAVLINK_MSG_ID_ATTITUDE)
MSG_LOCAL_POSITION_NED: Final = int(dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
MSG_GLOBAL_POSITION_INT: Final = int(dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
MSG_HOME_POSITION: Final = int(dialect.MAVLINK_MSG_ID_HOME_POSITION)
MSG_SET_POSITION_TARGET_LOCAL_NED: Final = int(dialect.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED)
MSG_NAMED_VALUE_FLOAT: Final = int(dialect.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT)
MSG_OBSTACLE_DISTANCE: Final = int(dialect.MAVLINK_MSG_ID_OBSTACLE_DISTANCE)
MSG_OBSTACLE_DISTANCE_3D: Final = int(dialect.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D)
MSG_ADSB_VEHICLE: Final = int(dialect.MAVLINK_MSG_ID_ADSB_VEHICLE)
MSG_TUNNEL: Final = int(dialect.MAVLINK_MSG_ID_TUNNEL)
MSG_STATUSTEXT: Final = int(dialect.MAVLINK_MSG_ID_STATUSTEXT)

OBSTACLE_MESSAGE_IDS: Final = frozenset(
    {MSG_OBSTACLE_DISTANCE, MSG_OBSTACLE_DISTANCE_3D, MSG_ADSB_VEHICLE}
)
#: The messages a timeline keeps (NAMED_VALUE_FLOAT only the companion's ``FPID_*``).
KEPT_MESSAGE_IDS: Final = frozenset(
    {
        MSG_HEARTBEAT,
        MSG_ATTITUDE,
        MSG_LOCAL_POSITION_NED,
        MSG_GLOBAL_POSITION_INT,
        MSG_HOME_POSITION,
        MSG_SET_POSITION_TARGET_LOCAL_NED,
        MSG_NAMED_VALUE_FLOAT,
        *OBSTACLE_MESSAGE_IDS,
    }
)
#: The companion's diagnostics, in the order it sends them after each decision.
DIAGNOSTIC_NAMES: Final = ("FPID_KA", "FPID_KB", "FPID_ZETA", "FPID_E", "FPID_DE", "FPID_EM")
_DIAGNOSTIC_PREFIX: Final = "FPID_"
_POSITION_IDS: Final = frozenset({MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT})

Source = tuple[int, int]


class Event(NamedTuple):
    """One kept message: record index, timestamp (us, link bits cleared), link bits."""

    record: int  # index of the record in the file
    t_us: int
    link: int
    msg: MavMessage


_MAX_T_US = (1 << 63) - 4  # the largest stamp the timeline keeps (int64, link bits 0)


@dataclass(slots=True)
class ReadStats:
    """What the tlog held (see the module notes for what counts as a bad record)."""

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
class Session:
    """A stretch of the log without a long gap (see the module notes)."""

    number: int
    first_index: int
    start_us: int
    end_us: int = 0
    last_index: int = 0
    messages: int = 0
    events: list[Event] = field(default_factory=list)
    vehicle: Source | None = None
    autopilot: int | None = None
    vehicle_type: int | None = None
    local_positions: int = 0  # LOCAL_POSITION_NED from the vehicle
    global_positions: int = 0  # GLOBAL_POSITION_INT from the vehicle
    controllers: set[Source] = field(default_factory=set)  # recorded companions
    setpoint_sources: set[Source] = field(default_factory=set)

    @property
    def duration_s(self) -> float:
        return (self.end_us - self.start_us) / 1e6


@dataclass(slots=True)
class Timeline:
    stats: ReadStats
    sessions: list[Session]
    sources: dict[Source, int]  # messages per (system, component)
    rejected_indices: frozenset[int]  # records the codec refused (never copied on)
    frame_sizes: array[int]  # per record: the frame's length in bytes
    record_sources: array[int]  # per record: system << 8 | component (0: refused frame)
    rx_ordinal: array[int] = field(default_factory=lambda: array("I"))  # see module notes
    record_t_us: array[int] = field(default_factory=lambda: array("q"))  # per record, us
    feeds: dict[int, RecordedFeed] = field(default_factory=dict)  # by marker record index
    feed_problems: dict[FeedProblem, int] = field(default_factory=dict)


class TimelineBuilder:
    """Feed records in file order with :meth:`add`; :meth:`finish` gives the timeline.

    ``companion_ids``: the replayed companion's own (system, component), never taken for
    the vehicle (as in the daemon).
    """

    def __init__(self, *, companion_ids: Source = (1, 191)) -> None:
        self._companion = companion_ids
        self._codec = MavlinkCodec(system_id=255, component_id=250)
        self.stats = ReadStats()
        self._sessions: list[Session] = []
        self._session: Session | None = None
        self._tracker: VehicleTracker | None = None
        self._last_t_us: int | None = None
        self._last_boot_ms: int | None = None
        self._sources: dict[Source, int] = {}
        self._rejected: list[int] = []
        self._sizes: array[int] = array("H")
        self._record_sources: array[int] = array("H")
        self._rx_ordinal: array[int] = array("I")
        self._t_us: array[int] = array("q")
        self._rx_count = 0
        self._feeds = FeedRecordReader()
        self._index = 0

    @property
    def records(self) -> int:
        return self._index

    def add(self, timestamp_us: int, frame: bytes) -> None:
        """Take one record (its stored timestamp, link bits included, and its frame)."""
        index = self._index
        self._index = index + 1
        st = self.stats
        st.records += 1
        # a corrupted stamp can be any 64-bit value: beyond year 292,000 it is held there
        # (signed 64-bit microseconds), so the timeline's arrays and arithmetic stay valid
        t_us = min(timestamp_us & ~3, _MAX_T_US)
        if timestamp_us & 3 == LINK_RECEIVED:
            self._rx_count += 1
        self._rx_ordinal.append(self._rx_count)
        self._t_us.append(t_us)
        last = self._last_t_us
        session = self._session
        if session is None or (last is not None and abs(t_us - last) > SESSION_GAP_S * 1e6):
            session = self._new_session(index, t_us)
        self._last_t_us = t_us
        prev_end = (session.end_us, session.last_index)
        session.end_us = t_us
        session.last_index = index
        self._sizes.append(len(frame))
        msg = self._codec.receive_frame(frame)
        if msg is None:
            self._record_sources.append(0)
            st.rejected_frames += 1
            err = self._codec.last_error
            reason = err.reason.value if err is not None else "rejected"
            st.rejected_by_reason[reason] = st.rejected_by_reason.get(reason, 0) + 1
            self._rejected.append(index)
            return
        st.messages += 1
        if frame[0] == MAGIC_V1:
            st.mavlink1 += 1
        else:
            st.mavlink2 += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        self._record_sources.append(src[0] << 8 | src[1])
        sources = self._sources
        sources[src] = sources.get(src, 0) + 1
        mid = msg.get_msgId()
        if mid in _POSITION_IDS and src == session.vehicle:
            boot = int(msg.time_boot_ms)
            lb = self._last_boot_ms
            if lb is not None and boot < lb - REBOOT_STEP_MS:
                # a reboot: the new session finds its vehicle again at the next HEARTBEAT
                session.end_us, session.last_index = prev_end
                session = self._new_session(index, t_us)
                session.end_us = t_us
                session.last_index = index
            else:
                if mid == MSG_LOCAL_POSITION_NED:
                    session.local_positions += 1
                else:
                    session.global_positions += 1
                self._last_boot_ms = boot
        session.messages += 1
        if mid not in KEPT_MESSAGE_IDS:
            if mid == MSG_TUNNEL and int(msg.payload_type) in (FEED_MARK, FEED_DATA):
                if self._feeds.feed(msg, index, t_us) is not None:
                    session.events.append(Event(index, t_us, timestamp_us & 3, msg))
            elif (
                mid == MSG_STATUSTEXT
                and src[1] == RECORDER_COMPONENT_ID
                and str(msg.text).startswith(MISSION_PREFIX)
            ):
                self._rx_count = 0  # a daemon run begins: it counts from 0
            return
        if mid == MSG_NAMED_VALUE_FLOAT:
            name = msg.name
            if not isinstance(name, str) or not name.startswith(_DIAGNOSTIC_PREFIX):
                return
            if name == DIAGNOSTIC_NAMES[0]:
                session.controllers.add(src)
        elif mid == MSG_HEARTBEAT:
            self._heartbeat(session, msg)
        elif mid == MSG_SET_POSITION_TARGET_LOCAL_NED:
            session.setpoint_sources.add(src)
        session.events.append(Event(index, t_us, timestamp_us & 3, msg))

    def finish(self, tlog_stats: TlogStats | None = None) -> Timeline:
        """The timeline; ``tlog_stats`` adds what the framing skipped (iter_tlog's stats)."""
        st = self.stats
        st.lost = self._codec.stats.lost
        if tlog_stats is not None:
            st.framing_bad_regions = tlog_stats.bad_records
            st.garbage_bytes = tlog_stats.garbage_bytes
            st.truncated = tlog_stats.truncated
            st.truncated_bytes = tlog_stats.truncated_bytes
        return Timeline(
            st,
            list(self._sessions),
            dict(self._sources),
            frozenset(self._rejected),
            self._sizes,
            self._record_sources,
            self._rx_ordinal,
            self._t_us,
            dict(self._feeds.feeds),
            dict(self._feeds.problems),
        )

    # ------------------------------------------------------------------ internals
    def _new_session(self, index: int, t_us: int) -> Session:
        s = Session(number=len(self._sessions) + 1, first_index=index, start_us=t_us)
        self._sessions.append(s)
        self._session = s
        self._tracker = VehicleTracker(
            companion_system_id=self._companion[0], companion_component_id=self._companion[1]
        )
        self._last_boot_ms = None
        return s

    def _heartbeat(self, session: Session, msg: MavMessage) -> None:
        tracker = self._tracker
        if tracker is None or tracker.known:
            return
        tracker.handle(msg, 0.0)
        if tracker.system_id is not None and tracker.component_id is not None:
            session.vehicle = (tracker.system_id, tracker.component_id)
            session.autopilot = int(msg.autopilot)
            session.vehicle_type = int(msg.type)


def build_timeline(
    records: Iterable[tuple[int, bytes]],
    *,
    companion_ids: Source = (1, 191),
    tlog_stats: TlogStats | None = None,
) -> Timeline:
    """All of ``records`` through a :class:`TimelineBuilder` (``tlog_stats`` read at the end)."""
    b = TimelineBuilder(companion_ids=companion_ids)
    add = b.add
    for ts, frame in records:
        add(ts, frame)
    return b.finish(tlog_stats)
