"""The MQTT obstacle feeds the daemon applied, recorded exactly in the tlog (pure).

Why: the obstacle record (:mod:`companion.obstacles.record`) keeps float32 snapshots at
5 Hz, good for plots, not enough to re-plan bit for bit. An MQTT payload is not a MAVLink
message, so without this record a tlog would not hold everything the daemon knew. With it,
``companion replay`` applies the same bytes through the same
:class:`~companion.obstacles.feed.FeedApplier` (the subscriber's) and
:class:`~companion.obstacles.store.ObstacleStore` at the same point, and reproduces the
flight's setpoints exactly.

Format: standard ``TUNNEL`` (385) messages from the recorder's component (155,
MAV_COMP_ID_LOG), in the tlog only (never sent on a link), ``target_system`` and
``target_component`` 0. MAVLink reserves ``payload_type`` values above 32767 for local
use (common.xml, MAV_TUNNEL_PAYLOAD_TYPE: "Codes greater than 32767 are considered local
experiments"); this project uses two, little-endian fields:

* :data:`FEED_MARK` (32801), one frame, written **at the moment the feed is applied**
  (the daemon's MQTT task, before the payload is decoded; nothing else runs in between,
  so its place in the record stream is the place of the application)::

      u8  version (1)
      u8  flags: bit 0 DATA (the payload follows in FEED_DATA frames),
                 bit 1 TOO_LARGE (over the schema's size limit: refused unread, not kept)
      u32 feed number (0, 1, 2, ... per daemon run)
      f64 now_s: the daemon's clock (monotonic s) the feed was applied with, exact
      u64 messages taken in by the daemon's receive task before it (its ``messages_in``)
      u32 payload length, bytes

* :data:`FEED_DATA`, the payload itself, written later (after the next setpoint went out:
  off the hot path) as ``zlib``-compressed bytes split over as many frames as needed::

      u32 feed number, u16 chunk index, u16 chunk count, then up to 120 bytes of data

  ``payload_length`` is the real length of each frame's payload (MAVLink 2 strips trailing
  zero bytes on the wire; readers pad them back). The zlib stream's own check (Adler-32)
  and the recorded length make a corrupted payload detectable beyond the frames' CRCs.

Every payload received is recorded, the ones the subscriber refuses too, so that the
replayed subscriber counts them as the daemon did. The store's outcome is a function of
the payload (TTLs from its ``ttl_s``, else the configured default), the time it was applied
with and what came before it: the marker carries the daemon's clock and how many received
messages the daemon had taken in, so the replay puts the feed among the telemetry in the
daemon's own order. A 100-obstacle feed (~20 kB of JSON) compresses to ~6 kB, 53 frames.

:class:`FeedRecorder` builds the payloads (bytes; the caller frames and writes them);
:class:`FeedRecordReader` collects markers and data back from decoded messages and gives
each marker's payload, or says why it cannot (:class:`FeedProblem`), never raising for bad
input.
"""

from __future__ import annotations

import enum
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any, Final

from companion.link.codec import build_message
from companion.obstacles.schema import MAX_PAYLOAD_BYTES
from companion.records import FEED_DATA, FEED_MARK, MSG_TUNNEL

__all__ = [
    "DATA_BYTES_PER_FRAME",
    "FEED_DATA",
    "FEED_MARK",
    "TUNNEL_PROTOTYPE",
    "FeedProblem",
    "FeedRecordReader",
    "FeedRecorder",
    "RecordedFeed",
    "is_feed_record",
]

#: MAV_TUNNEL_PAYLOAD_TYPE values (local range, > 32767) of the two frame kinds
VERSION: Final = 1
FLAG_DATA: Final = 1
FLAG_TOO_LARGE: Final = 2

_TUNNEL_PAYLOAD: Final = 128
_MARK: Final = struct.Struct("<BBIdQI")
_CHUNK: Final = struct.Struct("<IHH")
DATA_BYTES_PER_FRAME: Final = _TUNNEL_PAYLOAD - _CHUNK.size  # 120
_HEAD: Final = struct.Struct("<HBBB")  # payload_type, target_system, target_component, length
_PAD: Final = bytes(_TUNNEL_PAYLOAD)
_MAX_CHUNKS: Final = 0xFFFF
#: zlib level 1: ~3x smaller for the feed's JSON at a fraction of level 6's time
_ZLIB_LEVEL: Final = 1

#: A TUNNEL message to frame the payloads with (``FrameEncoder.frame(TUNNEL_PROTOTYPE, p)``:
#: only its class matters, for the message id and CRC extra)
TUNNEL_PROTOTYPE: Final[Any] = build_message(
    "TUNNEL",
    target_system=0,
    target_component=0,
    payload_type=FEED_MARK,
    payload_length=0,
    payload=[0] * _TUNNEL_PAYLOAD,
)


def _tunnel_payload(payload_type: int, data: bytes) -> bytes:
    """The TUNNEL message's wire payload for ``data``, MAVLink 2 truncated."""
    body = _HEAD.pack(payload_type, 0, 0, len(data)) + data
    return body.rstrip(b"\x00") or body[:1]


class FeedRecorder:
    """Numbers the feeds of one daemon run and encodes their records (pure)."""

    def __init__(self) -> None:
        self.feeds = 0
        self.data_frames = 0

    def mark(self, size: int, now_s: float, taken_in: int) -> tuple[int, bytes, bool]:
        """The marker of a payload of ``size`` bytes applied at ``now_s``.

        Returns (feed number, the TUNNEL payload to frame, whether its data is to be
        recorded with :meth:`data`: not for payloads over the schema's size limit).
        """
        n = self.feeds
        self.feeds = n + 1
        keep = size <= MAX_PAYLOAD_BYTES
        flags = FLAG_DATA if keep else FLAG_TOO_LARGE
        mark = _MARK.pack(VERSION, flags, n & 0xFFFFFFFF, now_s, taken_in, min(size, 0xFFFFFFFF))
        return n, _tunnel_payload(FEED_MARK, mark), keep

    def data(self, number: int, raw: bytes) -> list[bytes]:
        """The TUNNEL payloads carrying feed ``number``'s bytes ``raw`` (compressed)."""
        packed = zlib.compress(raw, _ZLIB_LEVEL)
        step = DATA_BYTES_PER_FRAME
        count = -(-len(packed) // step)
        if count > _MAX_CHUNKS:  # cannot happen under MAX_PAYLOAD_BYTES; never wrap
            msg = f"feed {number}: {len(packed)} compressed bytes need {count} frames"
            raise ValueError(msg)
        num = number & 0xFFFFFFFF
        out = [
            _tunnel_payload(
                FEED_DATA, _CHUNK.pack(num, i, count) + packed[i * step : (i + 1) * step]
            )
            for i in range(count)
        ]
        self.data_frames += count
        return out


class FeedProblem(enum.StrEnum):
    """Why a recorded feed cannot be replayed (one counter per value)."""

    BAD_MARKER = "bad_marker"  # a FEED_MARK frame of another version or size
    MISSING_DATA = "missing_data"  # data frames missing (a truncated log, a lost frame)
    CORRUPT_DATA = "corrupt_data"  # the data does not decompress to the recorded length
    NOT_RECORDED = "not_recorded"  # over the size limit: the daemon refused it unread
    STRAY_DATA = "stray_data"  # data frames of no open feed (counted per frame)


@dataclass(slots=True)
class RecordedFeed:
    """One recorded feed: where the marker is and what it says (see the module notes)."""

    record: int  # the marker's record index in the tlog
    t_us: int  # its timestamp
    number: int
    now_s: float
    taken_in: int
    size: int
    flags: int
    chunks: dict[int, bytes] = field(default_factory=dict)
    count: int | None = None  # chunk count, from the first data frame

    def payload(self) -> bytes | FeedProblem:
        """The payload bytes as the daemon received them, or why they are not there."""
        if self.flags & FLAG_TOO_LARGE:
            return FeedProblem.NOT_RECORDED
        if self.count is None or len(self.chunks) != self.count:
            return FeedProblem.MISSING_DATA
        packed = b"".join(self.chunks[i] for i in range(self.count))
        try:
            raw = zlib.decompress(packed)
        except zlib.error:
            return FeedProblem.CORRUPT_DATA
        if len(raw) != self.size:
            return FeedProblem.CORRUPT_DATA
        return raw


def _tunnel_data(msg: Any) -> bytes:
    n = int(msg.payload_length)
    return bytes(msg.payload[: min(max(n, 0), _TUNNEL_PAYLOAD)])


class FeedRecordReader:
    """Feeds on decoded TUNNEL messages in record order; collects :class:`RecordedFeed`.

    A data frame belongs to the latest marker with its feed number (a daemon restarted in
    the same file numbers from 0 again, after its own markers). Bad frames are counted in
    ``problems`` and skipped.
    """

    def __init__(self) -> None:
        self.feeds: dict[int, RecordedFeed] = {}  # by marker record index
        self.problems: dict[FeedProblem, int] = {}
        self._open: dict[int, RecordedFeed] = {}

    def feed(self, msg: Any, record: int, t_us: int) -> RecordedFeed | None:
        """Take one TUNNEL message; return the feed when it is a marker."""
        ptype = int(msg.payload_type)
        if ptype == FEED_MARK:
            data = _tunnel_data(msg).ljust(_MARK.size, b"\x00")
            if int(msg.payload_length) != _MARK.size:
                self._count(FeedProblem.BAD_MARKER)
                return None
            version, flags, number, now_s, taken_in, size = _MARK.unpack(data)
            if version != VERSION:
                self._count(FeedProblem.BAD_MARKER)
                return None
            mark = RecordedFeed(record, t_us, number, now_s, taken_in, size, flags)
            self.feeds[record] = mark
            self._open[number] = mark
            return mark
        if ptype == FEED_DATA:
            data = _tunnel_data(msg)
            if len(data) < _CHUNK.size:
                self._count(FeedProblem.STRAY_DATA)
                return None
            number, index, count = _CHUNK.unpack_from(data)
            rf = self._open.get(number)
            if rf is None or index >= count or (rf.count is not None and rf.count != count):
                self._count(FeedProblem.STRAY_DATA)
                return None
            rf.count = count
            rf.chunks[index] = data[_CHUNK.size :]
            if len(rf.chunks) == count:
                del self._open[number]
        return None

    def _count(self, kind: FeedProblem) -> None:
        self.problems[kind] = self.problems.get(kind, 0) + 1


def is_feed_record(msg: Any) -> bool:
    """Is ``msg`` one of this module's TUNNEL frames?"""
    return msg.get_msgId() == MSG_TUNNEL and int(msg.payload_type) in (FEED_MARK, FEED_DATA)
