"""Telemetry logs (``.tlog``): a writer with an injected clock and a fast, robust reader.

Format (QGroundControl, MAVProxy, Mission Planner, pymavlink's ``mavlogdump`` and
MAVExplorer): a plain sequence of records, each an 8-byte big-endian unsigned timestamp in
microseconds since the UNIX epoch followed by exactly one MAVLink frame (v1 or v2, signed or
not). There is no file header and no record length: a frame's length comes from its own
header (v1 ``len + 8``; v2 ``len + 12``, plus 13 if signed).

Link bits: MAVProxy overwrites the low 2 bits of each timestamp with a link number, 0..2 for
frames received on master link 0..2 and 3 for frames MAVProxy itself sent, and pymavlink
reads them back as ``msg._link``. The reader yields timestamps exactly as stored (so the low
bits are at most 3 us of "error" for logs written without that convention) and
:attr:`TlogRecord.link` extracts them. The writer sets them only when asked to (``link=``):
the recorder uses :data:`LINK_RECEIVED` (0) and :data:`LINK_SENT` (3).

Writer flush policy (:class:`TlogWriter`): records go into a buffered file; the buffer is
flushed to the OS whenever the *given* timestamps have advanced by ``flush_interval_us``
(1 s) since the last flush, when they step backwards, on :meth:`TlogWriter.maybe_flush`
(call it from a periodic task so a quiet link still gets flushed) and on close. A killed
process therefore loses at most the last second of records; the OS page cache survives a
process kill. ``fsync=True`` additionally forces the data to the storage at each of those
flushes, for power loss; it can block for tens of milliseconds on SD cards, so it is off by
default. From asyncio: :meth:`~TlogWriter.write` appends a few hundred bytes to a memory
buffer and is fine inline in the event loop; a 1 Hz flush of ~100 kB into the page cache
takes well under a millisecond; with ``fsync`` call :meth:`~TlogWriter.sync` through
``asyncio.to_thread`` instead.

Reader resynchronisation rules (:func:`iter_tlog`), applied at each position:

1. A record is *well formed* when byte 8 is a start byte (0xFE/0xFD), a v2 frame's
   incompat flags are 0 or 1 (other flags would change the frame length in ways nobody
   defines), and the whole frame fits in the file.
2. In sync, a well formed record is accepted when its timestamp is within
   :data:`RESYNC_WINDOW_US` (3 days, pymavlink's ``scan_timestamp`` window) of the last
   accepted one, or when the next record also starts well (byte 8 of what follows is a
   start byte, or the record ends the file), or when a record that rule 3 would resync to
   follows within 4 KiB with a timestamp within the window of this one. The last two
   admit a first record (also one followed by garbage) and the days-long gaps of logs
   MAVProxy appended to; none of it needs wall-clock timestamps, so logs stamped with
   simulated time from 0 read as well as real ones.
3. Anything else begins a bad region: the reader scans forward, byte by byte, for the next
   position where a well formed record has a timestamp within the window of the last
   accepted one (any timestamp if none was accepted yet) *and* the next record also starts
   well. The skipped bytes count as ``garbage_bytes``, the region as one ``bad_record``.
4. At the end of the file, bytes that start a record but stop short of its end are a
   truncated last record (``truncated`` = 1, ``truncated_bytes``), not an error.

The reader checks framing only, not CRCs or signatures: frames go on, byte for byte, to
:meth:`companion.link.codec.MavlinkCodec.receive_frame` when messages are wanted. It maps
the file (``mmap``) instead of reading it, so very long logs cost address space, not memory.
"""

from __future__ import annotations

import mmap
import os
import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import IO, Final, NamedTuple, Self

from companion.link.codec import MAGIC_V1, MAGIC_V2, LocalProtocolError, frame_length

__all__ = [
    "LINK_RECEIVED",
    "LINK_SENT",
    "RESYNC_WINDOW_US",
    "TlogRecord",
    "TlogStats",
    "TlogWriter",
    "iter_tlog",
]

#: Link bits for frames received (MAVProxy: master link 0) and sent (MAVProxy: 3).
LINK_RECEIVED: Final = 0
LINK_SENT: Final = 3
#: Largest timestamp step accepted without further evidence (pymavlink uses 3 days too).
RESYNC_WINDOW_US: Final = 3 * 24 * 3600 * 1_000_000

_TS: Final = struct.Struct(">Q")
_TS_MAX: Final = (1 << 64) - 1
_MIN_FRAME: Final = 8  # an empty MAVLink 1 frame
_MAGIC_RE: Final = re.compile(b"[\xfd\xfe]")
#: How far past a record the reader looks for a record that vouches for it (rule 2).
_CONFIRM_SPAN: Final = 4096


class TlogRecord(NamedTuple):
    """One record: the timestamp as stored (us since the UNIX epoch) and the raw frame."""

    timestamp_us: int
    frame: bytes

    @property
    def link(self) -> int:
        """MAVProxy's link number in the low 2 bits of the timestamp (see module notes)."""
        return self.timestamp_us & 3


@dataclass(slots=True)
class TlogStats:
    """What :func:`iter_tlog` found: records yielded and the bytes that were not records."""

    records: int = 0
    bad_records: int = 0
    garbage_bytes: int = 0
    truncated: int = 0
    truncated_bytes: int = 0

    def snapshot(self) -> TlogStats:
        return replace(self)


def _frame_len_at(buf: bytes | mmap.mmap, q: int, n: int) -> int | None:
    """Frame length of the record at ``q`` if its start looks right, else None."""
    if n - q < 8 + 3:
        return None
    magic = buf[q + 8]
    if magic == MAGIC_V1:
        return buf[q + 9] + 8
    if magic == MAGIC_V2:
        flags = buf[q + 10]
        if flags > 1:
            return None
        return buf[q + 9] + (25 if flags else 12)
    return None


def _next_starts_well(buf: bytes | mmap.mmap, end: int, n: int) -> bool:
    if end == n:
        return True
    if n - end < 9:
        return False
    magic = buf[end + 8]
    return magic in (MAGIC_V1, MAGIC_V2)


def _resync(
    buf: bytes | mmap.mmap, start: int, n: int, last_ts: int | None, limit: int | None = None
) -> int | None:
    """First position in [start, limit) where rule 3 of the module notes holds, or None."""
    unpack = _TS.unpack_from
    pos = start + 8
    stop = n if limit is None else min(n, limit + 8)
    while True:
        found = _MAGIC_RE.search(buf, pos, stop)
        if found is None:
            return None
        q = found.start() - 8
        pos = found.start() + 1
        flen = _frame_len_at(buf, q, n)
        if flen is None:
            continue
        end = q + 8 + flen
        if end > n:
            continue
        if last_ts is not None and abs(unpack(buf, q)[0] - last_ts) > RESYNC_WINDOW_US:
            continue
        if _next_starts_well(buf, end, n):
            return q


def iter_tlog(
    path: str | os.PathLike[str], *, stats: TlogStats | None = None
) -> Iterator[TlogRecord]:
    """Yield every record of a tlog as ``(timestamp_us, frame)``; never raises on bad data.

    Pass a :class:`TlogStats` to learn what was skipped (it is updated as the iteration
    goes). I/O errors (a missing file) are raised as usual.
    """
    st = stats if stats is not None else TlogStats()
    with Path(path).open("rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            return
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            yield from _iter_buffer(mm, st)


def _iter_buffer(buf: bytes | mmap.mmap, st: TlogStats) -> Iterator[TlogRecord]:
    n = len(buf)
    p = 0
    last_ts: int | None = None
    unpack = _TS.unpack_from
    window = RESYNC_WINDOW_US
    make = TlogRecord
    while n - p >= 8 + _MIN_FRAME:
        magic = buf[p + 8]
        flen = -1
        if magic == MAGIC_V1:
            flen = buf[p + 9] + 8
        elif magic == MAGIC_V2:
            flags = buf[p + 10]
            if flags <= 1:
                flen = buf[p + 9] + (25 if flags else 12)
        if flen > 0:
            end = p + 8 + flen
            if end <= n:
                ts: int = unpack(buf, p)[0]
                if (
                    (last_ts is not None and -window <= ts - last_ts <= window)
                    or _next_starts_well(buf, end, n)
                    or _resync(buf, end, n, ts, end + _CONFIRM_SPAN) is not None
                ):
                    st.records += 1
                    yield make(ts, buf[p + 8 : end])
                    last_ts = ts
                    p = end
                    continue
        q = _resync(buf, p + 1, n, last_ts)
        if q is None:
            break
        st.bad_records += 1
        st.garbage_bytes += q - p
        p = q
    if p < n:
        _account_tail(buf, p, n, st)


def _account_tail(buf: bytes | mmap.mmap, p: int, n: int, st: TlogStats) -> None:
    """Bytes left at the end: a truncated last record, or garbage."""
    rest = n - p
    magic = buf[p + 8] if rest > 8 else None
    if rest < 8 + _MIN_FRAME and (magic is None or magic in (MAGIC_V1, MAGIC_V2)):
        st.truncated += 1
        st.truncated_bytes += rest
        return
    if magic in (MAGIC_V1, MAGIC_V2):
        flen = _frame_len_at(buf, p, n)
        if flen is not None and p + 8 + flen > n:
            st.truncated += 1
            st.truncated_bytes += rest
            return
    st.bad_records += 1
    st.garbage_bytes += rest


class TlogWriter:
    """Append records to a tlog; the caller supplies every timestamp (see module notes).

    ``path`` is created (an existing file is an error unless ``append=True``). Use it as a
    context manager, or call :meth:`open` and :meth:`close`. Entering it again after it was
    closed reopens the same file for appending; entering it while open is an error.
    """

    def __init__(
        self,
        *,
        path: str | os.PathLike[str],
        append: bool = False,
        flush_interval_us: int = 1_000_000,
        fsync: bool = False,
        buffer_size: int = 64 * 1024,
    ) -> None:
        if isinstance(flush_interval_us, bool) or not isinstance(flush_interval_us, int):
            raise LocalProtocolError(f"flush_interval_us = {flush_interval_us!r}: must be an int")
        if flush_interval_us <= 0:
            raise LocalProtocolError(f"flush_interval_us = {flush_interval_us}: must be > 0")
        if isinstance(buffer_size, bool) or not isinstance(buffer_size, int) or buffer_size < 512:
            raise LocalProtocolError(f"buffer_size = {buffer_size!r}: must be an int >= 512")
        self.path = Path(path)
        self._append = append
        self._flush_interval_us = flush_interval_us
        self._fsync = fsync
        self._buffer_size = buffer_size
        self._file: IO[bytes] | None = None
        self._opened_before = False
        self._mark_us: int | None = None
        self.records = 0
        self.bytes_written = 0
        self.flushes = 0

    @property
    def closed(self) -> bool:
        return self._file is None

    def open(self) -> Self:
        if self._file is not None:
            raise LocalProtocolError(f"{self.path}: tlog writer is already open")
        mode = "ab" if (self._append or self._opened_before) else "xb"
        self._file = self.path.open(mode, buffering=self._buffer_size)
        self._opened_before = True
        self._mark_us = None
        return self

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def write(
        self, timestamp_us: int, frame: bytes | bytearray | memoryview, *, link: int | None = None
    ) -> None:
        """Append one record. ``link`` (0..3) replaces the low 2 bits of the timestamp."""
        fh = self._file
        if fh is None:
            raise LocalProtocolError(f"{self.path}: write on a closed tlog writer")
        if isinstance(timestamp_us, bool) or not isinstance(timestamp_us, int):
            raise LocalProtocolError(f"timestamp_us = {timestamp_us!r}: must be an int")
        if not 0 <= timestamp_us <= _TS_MAX:
            raise LocalProtocolError(f"timestamp_us = {timestamp_us}: must fit 64 bits unsigned")
        n = len(frame)
        if n < _MIN_FRAME or frame_length(frame) != n:
            raise LocalProtocolError(
                f"frame of {n} bytes is not exactly one MAVLink frame "
                f"(starts {bytes(frame[:3]).hex() or 'empty'})"
            )
        if link is not None and link not in (0, 1, 2, 3):
            raise LocalProtocolError(f"link = {link!r}: must be 0..3")
        self.write_valid(timestamp_us, frame, link)

    def write_valid(
        self, timestamp_us: int, frame: bytes | bytearray | memoryview, link: int | None = None
    ) -> None:
        """:meth:`write` without its checks, for a caller whose frames and timestamps are
        valid by construction (the daemon's recorder: frames its own codec made or decoded,
        microseconds of its clock); ~15 records per control tick make the checks count."""
        fh = self._file
        if fh is None:
            raise LocalProtocolError(f"{self.path}: write on a closed tlog writer")
        if link is not None:
            timestamp_us = (timestamp_us & ~3) | link
        fh.write(_TS.pack(timestamp_us) + frame)
        self.records += 1
        self.bytes_written += 8 + len(frame)
        mark = self._mark_us
        if mark is None:
            self._mark_us = timestamp_us
        elif timestamp_us - mark >= self._flush_interval_us or timestamp_us < mark:
            self._flush_now(timestamp_us)

    def maybe_flush(self, now_us: int) -> bool:
        """Flush if ``flush_interval_us`` has passed since the last flush; True if it did."""
        if self._file is None:
            return False
        mark = self._mark_us
        if mark is None or now_us - mark >= self._flush_interval_us or now_us < mark:
            self._flush_now(now_us)
            return True
        return False

    def flush(self) -> None:
        """Push buffered records to the OS now (and to storage if ``fsync``)."""
        if self._file is not None:
            self._flush_now(self._mark_us)

    def sync(self) -> None:
        """Flush and ``os.fsync``, whatever ``fsync`` says (for ``asyncio.to_thread``)."""
        fh = self._file
        if fh is not None:
            fh.flush()
            os.fsync(fh.fileno())

    def close(self) -> None:
        fh = self._file
        if fh is None:
            return
        try:
            self._flush_now(self._mark_us)
        finally:
            self._file = None
            fh.close()

    def _flush_now(self, now_us: int | None) -> None:
        fh = self._file
        assert fh is not None
        fh.flush()
        if self._fsync:
            os.fsync(fh.fileno())
        self.flushes += 1
        self._mark_us = now_us
