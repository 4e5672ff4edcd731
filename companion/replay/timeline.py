"""Tlog records -> a timeline of the messages the replay needs (pure, sans-IO).

Theory of operation
-------------------
A :class:`TimelineBuilder` is fed the records of a tlog in file order (``add(timestamp_us,
frame)``, e.g. from :func:`companion.io.tlog.iter_tlog`); it never reads a file or a clock.
It reads them through the one tlog reader, :class:`companion.tlogread.TlogDecoder`, which
decodes every frame (one :class:`~companion.link.codec.MavlinkCodec`: MAVLink 1 and 2, any
system id, CRC checked against the ``ardupilotmega`` dialect), splits the log into
sessions and names each session's vehicle by the rules :mod:`companion.tlogread` keeps
(the report reads logs by the same rules). :meth:`finish` returns a :class:`Timeline`:

* **counts** (:class:`~companion.tlogread.ReadStats`): records, valid messages, MAVLink 1
  / 2 frames, and the *bad records*: the bad regions the tlog framing skipped
  (``iter_tlog``'s ``bad_records``) plus the well-framed records the codec rejected (CRC
  mismatch, unknown message id, malformed...), by reason. A truncated last record is
  counted apart (``truncated``): a log cut short by a killed recorder is not corrupt.
  These are the numbers pymavlink's ``BAD_DATA`` gives for the same files
  (``tests/data/tlogs/SOURCES.md``).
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
* **the missions** the daemon's runs in the log flew (``Timeline.missions``, the names of
  their ``FPID mission:`` records, in file order).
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
from companion.link.codec import MavMessage
from companion.obstacles.feed_record import FeedProblem, FeedRecordReader, RecordedFeed
from companion.records import (
    DIAGNOSTIC_NAMES,
    DIAGNOSTIC_PREFIX,
    FEED_DATA,
    FEED_MARK,
    MSG_ATTITUDE,
    MSG_GLOBAL_POSITION_INT,
    MSG_HEARTBEAT,
    MSG_HOME_POSITION,
    MSG_LOCAL_POSITION_NED,
    MSG_NAMED_VALUE_FLOAT,
    MSG_SET_POSITION_TARGET_LOCAL_NED,
    MSG_STATUSTEXT,
    MSG_TUNNEL,
    OBSTACLE_MESSAGE_IDS,
)
from companion.tlogread import (
    REBOOT_STEP_MS,
    SESSION_GAP_S,
    ReadStats,
    SessionSpan,
    Source,
    TlogDecoder,
    mission_name,
)

__all__ = [
    "KEPT_MESSAGE_IDS",
    # the reader's rules (companion.tlogread)
    "REBOOT_STEP_MS",
    "SESSION_GAP_S",
    "Event",
    "ReadStats",
    "Session",
    "Source",
    "Timeline",
    "TimelineBuilder",
    "build_timeline",
]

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
_FEED_TYPES: Final = (FEED_MARK, FEED_DATA)


class Event(NamedTuple):
    """One kept message: record index, timestamp (us, link bits cleared), link bits."""

    record: int  # index of the record in the file
    t_us: int
    link: int
    msg: MavMessage


@dataclass(slots=True)
class Session(SessionSpan):
    """A stretch of the log without a long gap or a reboot (see the module notes): its
    span and vehicle (:class:`~companion.tlogread.SessionSpan`) and what the replay reads
    of it."""

    messages: int = 0
    events: list[Event] = field(default_factory=list)
    local_positions: int = 0  # LOCAL_POSITION_NED from the vehicle
    global_positions: int = 0  # GLOBAL_POSITION_INT from the vehicle
    controllers: set[Source] = field(default_factory=set)  # recorded companions
    setpoint_sources: set[Source] = field(default_factory=set)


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
    missions: list[str] = field(default_factory=list)  # "FPID mission:" names, file order


class TimelineBuilder:
    """Feed records in file order with :meth:`add`; :meth:`finish` gives the timeline.

    ``companion_ids``: the replayed companion's own (system, component), never taken for
    the vehicle (as in the daemon).
    """

    def __init__(self, *, companion_ids: Source = (1, 191)) -> None:
        self._decoder = TlogDecoder(Session, companion_ids=companion_ids)
        self.stats = self._decoder.stats
        self._sources: dict[Source, int] = {}
        self._rejected: list[int] = []
        self._sizes: array[int] = array("H")
        self._record_sources: array[int] = array("H")
        self._rx_ordinal: array[int] = array("I")
        self._t_us: array[int] = array("q")
        self._rx_count = 0
        self._feeds = FeedRecordReader()
        self._missions: list[str] = []

    @property
    def records(self) -> int:
        return self._decoder.index + 1

    def add(self, timestamp_us: int, frame: bytes) -> None:
        """Take one record (its stored timestamp, link bits included, and its frame)."""
        dec = self._decoder
        msg = dec.add(timestamp_us, frame)
        index = dec.index
        if timestamp_us & 3 == LINK_RECEIVED:
            self._rx_count += 1
        self._rx_ordinal.append(self._rx_count)
        self._t_us.append(dec.t_us)
        self._sizes.append(len(frame))
        if msg is None:
            self._record_sources.append(0)
            self._rejected.append(index)
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        self._record_sources.append(src[0] << 8 | src[1])
        sources = self._sources
        sources[src] = sources.get(src, 0) + 1
        session = dec.session
        session.messages += 1
        mid = msg.get_msgId()
        if mid in KEPT_MESSAGE_IDS:
            self._keep(session, Event(index, dec.t_us, timestamp_us & 3, msg), mid, src)
        elif mid == MSG_TUNNEL:
            if (
                int(msg.payload_type) in _FEED_TYPES
                and self._feeds.feed(msg, index, dec.t_us) is not None
            ):
                session.events.append(Event(index, dec.t_us, timestamp_us & 3, msg))
        elif mid == MSG_STATUSTEXT:
            name = mission_name(msg)
            if name is not None:
                self._rx_count = 0  # a daemon run begins: it counts from 0
                self._missions.append(name)

    def finish(self, tlog_stats: TlogStats | None = None) -> Timeline:
        """The timeline; ``tlog_stats`` adds what the framing skipped (iter_tlog's stats)."""
        dec = self._decoder
        return Timeline(
            dec.finish(tlog_stats),
            list(dec.sessions),
            dict(self._sources),
            frozenset(self._rejected),
            self._sizes,
            self._record_sources,
            self._rx_ordinal,
            self._t_us,
            dict(self._feeds.feeds),
            dict(self._feeds.problems),
            list(self._missions),
        )

    # ------------------------------------------------------------------ internals
    def _keep(self, session: Session, ev: Event, mid: int, src: Source) -> None:
        """A message of :data:`KEPT_MESSAGE_IDS`: counted and kept as an event."""
        msg = ev.msg
        if mid == MSG_NAMED_VALUE_FLOAT:
            name = msg.name
            if not isinstance(name, str) or not name.startswith(DIAGNOSTIC_PREFIX):
                return
            if name == DIAGNOSTIC_NAMES[0]:
                session.controllers.add(src)
        elif mid == MSG_SET_POSITION_TARGET_LOCAL_NED:
            session.setpoint_sources.add(src)
        elif src == session.vehicle:
            if mid == MSG_LOCAL_POSITION_NED:
                session.local_positions += 1
            elif mid == MSG_GLOBAL_POSITION_INT:
                session.global_positions += 1
        session.events.append(ev)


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
