"""The obstacles the planner used, written into the flight record as standard messages.

A tlog holds MAVLink frames only, so the record of "what the companion knew" is made of
messages every MAVLink tool can read (mavlogdump, MAVExplorer and QGroundControl plot
them as named values):

* ``NAMED_VALUE_INT`` ``FPID_OBN`` = N opens a snapshot of N obstacles, stamped with the
  ``time_boot_ms`` of the plan that used it;
* then, per obstacle ``i`` (0 .. N-1, in the planner's order), three ``DEBUG_VECT``
  stamped ``time_usec = time_boot_ms * 1000``: ``OBP<k>`` the centre (x, y, z, NED m),
  ``OBV<k>`` the velocity (NED m/s) and ``OBS<k>`` the size (radius m, half height m, 0),
  where ``k`` is the obstacle's *index*: a small integer given to each obstacle id once,
  the first time it is recorded, and announced then with a ``STATUSTEXT``
  ``"FPID obstacle <k>: <id>"`` (severity DEBUG). A DEBUG_VECT name holds 10 characters,
  so an id string cannot go in it.

Values are float32 (the messages' type): ~10 um at 100 m, plenty for plots and for
re-planning that does not have to be bit-identical (the MQTT payloads themselves are recorded
exactly, for bit-identical replay, by :mod:`companion.obstacles.feed_record`). The encoder
is pure (it returns the messages); :class:`ObstacleRecordReader` turns a message stream
back into snapshots.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from companion.link.codec import MavMessage, build_message, dialect
from companion.link.framing import FrameEncoder
from companion.planner.types import ObstacleSet
from companion.records import (
    MISSION_PREFIX,
    OBSTACLE_COUNT_NAME,
    OBSTACLE_STATUS_PREFIX,
    RECORDER_COMPONENT_ID,
)

_DEBUG_VECT: Final[Any] = dialect.MAVLink_debug_vect_message
#: its payload, packed directly (time_usec, x, y, z, name: MAVLink's wire order)
_DEBUG_VECT_PACK: Final = struct.Struct("<Qfff10s").pack
_DEBUG_VECT_PROTOTYPE: Final[Any] = _DEBUG_VECT(b"", 0, 0.0, 0.0, 0.0)

__all__ = [
    "COUNT_NAME",
    "MISSION_PREFIX",
    "RECORDER_COMPONENT_ID",
    "STATUS_PREFIX",
    "ObstacleRecordReader",
    "ObstacleRecorder",
    "RecordedSnapshot",
]

# the record's names are the tlog vocabulary's (companion.records)
COUNT_NAME: Final = OBSTACLE_COUNT_NAME
STATUS_PREFIX: Final = OBSTACLE_STATUS_PREFIX
_MAV_SEVERITY_DEBUG: Final = 7
_STATUS_MAX: Final = 50
_MAX_INDEX: Final = 9_999_999  # "OBP" + 7 digits fills the 10-character name


class ObstacleRecorder:
    """Decides when to record the obstacle set and encodes it (pure; no I/O).

    A snapshot is recorded when the set differs from the last one recorded (a store hands
    out the same object while nothing changed) and either ``1 / rate_hz`` seconds of the
    vehicle's time (the plans' ``time_boot_ms``: a SITL faster than real time gets the same
    record per flight second; time going back, a reboot, counts as elapsed) have passed
    since the last record or it holds an id never recorded before (so that a
    short-lived obstacle is not missed; ids that come and go, such as a range sensor's
    sectors, are recorded at the rate once known); ``rate_hz`` 0 turns recording off.
    """

    def __init__(self, rate_hz: float) -> None:
        if not rate_hz >= 0:
            msg = f"obstacle record rate must be >= 0 Hz, got {rate_hz!r}"
            raise ValueError(msg)
        self.period_s = 1.0 / rate_hz if rate_hz > 0 else float("inf")
        self._index: dict[str, int] = {}
        self._last: ObstacleSet | None = None
        self._last_ids: tuple[str, ...] | None = None
        self._last_t = float("-inf")
        self.snapshots = 0

    def maybe_record(self, obstacles: ObstacleSet, time_boot_ms: int) -> list[MavMessage]:
        """The messages recording ``obstacles`` now, or none (see the class notes)."""
        return self.encode(obstacles, time_boot_ms) if self._due(obstacles, time_boot_ms) else []

    def maybe_record_frames(
        self, obstacles: ObstacleSet, time_boot_ms: int, encoder: FrameEncoder
    ) -> list[bytes]:
        """:meth:`maybe_record`, as the frames ``encoder`` makes of those messages (the
        daemon's path: the DEBUG_VECT payloads are packed directly, no message objects)."""
        if not self._due(obstacles, time_boot_ms):
            return []
        return self.frames(obstacles, time_boot_ms, encoder)

    def _due(self, obstacles: ObstacleSet, time_boot_ms: int) -> bool:
        if self.period_s == float("inf") or obstacles is self._last:
            return False
        now_s = time_boot_ms / 1000.0
        if 0.0 <= now_s - self._last_t < self.period_s and (
            obstacles.ids == self._last_ids or all(i in self._index for i in obstacles.ids)
        ):
            return False
        self._last = obstacles
        self._last_ids = obstacles.ids
        self._last_t = now_s
        self.snapshots += 1
        return True

    def encode(self, obstacles: ObstacleSet, time_boot_ms: int) -> list[MavMessage]:
        usec = int(time_boot_ms) * 1000
        out: list[MavMessage] = [_count(obstacles, time_boot_ms)]
        for part in self._parts(obstacles):
            if isinstance(part, str):
                out.append(_status(part))
            else:
                name, x, y, z = part
                # the class itself (what build_message makes, without its checks: these
                # values are the store's, finite by construction)
                out.append(_DEBUG_VECT(name, usec, x, y, z))
        return out

    def frames(
        self, obstacles: ObstacleSet, time_boot_ms: int, encoder: FrameEncoder
    ) -> list[bytes]:
        """``[encoder.encode(m) for m in self.encode(...)]``, byte for byte, in about half
        the time: a snapshot of 115 obstacles is 346 DEBUG_VECT."""
        usec = int(time_boot_ms) * 1000
        enc, frame, pack = encoder.encode, encoder.frame, _DEBUG_VECT_PACK
        out = [enc(_count(obstacles, time_boot_ms))]
        for part in self._parts(obstacles):
            if isinstance(part, str):
                out.append(enc(_status(part)))
            else:
                name, x, y, z = part
                raw = pack(usec, x, y, z, name)  # MAVLink 2 drops the trailing zeros
                out.append(frame(_DEBUG_VECT_PROTOTYPE, raw.rstrip(b"\x00") or raw[:1]))
        return out

    def _parts(self, obstacles: ObstacleSet) -> Iterator[str | tuple[bytes, float, float, float]]:
        """In order, per obstacle: the STATUSTEXT text announcing its index when it is new,
        then its three vectors (name, x, y, z): centre, velocity, (radius, half height, 0)."""
        c = obstacles.center_ned_m.tolist()
        v = obstacles.velocity_ned_mps.tolist()
        r = obstacles.radius_m.tolist()
        h = obstacles.half_height_m.tolist()
        index = self._index
        for i, oid in enumerate(obstacles.ids):
            k = index.get(oid)
            if k is None:
                k = min(len(index), _MAX_INDEX)
                index[oid] = k
                yield f"{STATUS_PREFIX}{k}: {oid}"[:_STATUS_MAX]
            x, y, z = c[i]
            yield b"OBP%d" % k, x, y, z
            x, y, z = v[i]
            yield b"OBV%d" % k, x, y, z
            yield b"OBS%d" % k, r[i], h[i], 0.0


def _count(obstacles: ObstacleSet, time_boot_ms: int) -> MavMessage:
    return build_message(
        "NAMED_VALUE_INT", time_boot_ms=int(time_boot_ms), name=COUNT_NAME, value=obstacles.count
    )


def _status(text: str) -> MavMessage:
    return build_message("STATUSTEXT", severity=_MAV_SEVERITY_DEBUG, text=text)


@dataclass(slots=True)
class RecordedSnapshot:
    """One recorded obstacle set: the plan's ``time_boot_ms`` and the obstacles."""

    time_boot_ms: int
    obstacles: ObstacleSet


@dataclass(slots=True)
class _Pending:
    time_boot_ms: int
    expected: int
    rows: dict[int, dict[str, tuple[float, float, float]]] = field(default_factory=dict)
    order: list[int] = field(default_factory=list)


class ObstacleRecordReader:
    """Feeds on decoded messages (any order of other traffic in between); collects snapshots.

    Incomplete snapshots (a truncated log, a lost frame) are counted in ``incomplete`` and
    dropped, never guessed at.
    """

    def __init__(self) -> None:
        self.names: dict[int, str] = {}
        self.snapshots: list[RecordedSnapshot] = []
        self.incomplete = 0
        self._pending: _Pending | None = None
        # the message types of the record, by the handler that reads them
        self._handlers: dict[str, Callable[[Any], RecordedSnapshot | None]] = {
            "NAMED_VALUE_INT": self._on_count,
            "STATUSTEXT": self._on_status,
            "DEBUG_VECT": self._on_vector,
        }

    def feed(self, msg: Any) -> RecordedSnapshot | None:
        """Take one message; return a snapshot when this message completed one."""
        handler = self._handlers.get(msg.get_type())
        return None if handler is None else handler(msg)

    def _on_count(self, msg: Any) -> RecordedSnapshot | None:
        """NAMED_VALUE_INT: ``FPID_OBN`` opens a snapshot (dropping an unfinished one)."""
        if _text(msg.name) != COUNT_NAME:
            return None
        self._drop_pending()
        self._pending = _Pending(int(msg.time_boot_ms), int(msg.value))
        return self._complete()

    def _on_status(self, msg: Any) -> None:
        """STATUSTEXT: an obstacle index's announcement gives its id."""
        text = _text(msg.text)
        if text.startswith(STATUS_PREFIX):
            num, sep, oid = text[len(STATUS_PREFIX) :].partition(": ")
            if sep and num.isdigit():
                self.names[int(num)] = oid

    def _on_vector(self, msg: Any) -> RecordedSnapshot | None:
        """DEBUG_VECT: one row (OBP, OBV or OBS) of the open snapshot's obstacle."""
        p = self._pending
        if p is None:
            return None
        name = _text(msg.name)
        prefix, idx = name[:3], name[3:]
        if prefix not in ("OBP", "OBV", "OBS") or not idx.isdigit():
            return None
        if int(msg.time_usec) != p.time_boot_ms * 1000:
            self._drop_pending()
            return None
        k = int(idx)
        if k not in p.rows:
            p.rows[k] = {}
            p.order.append(k)
        p.rows[k][prefix] = (float(msg.x), float(msg.y), float(msg.z))
        return self._complete()

    def feed_all(self, msgs: Iterable[Any]) -> list[RecordedSnapshot]:
        for m in msgs:
            self.feed(m)
        self.finish()
        return self.snapshots

    def finish(self) -> None:
        self._drop_pending()

    def _drop_pending(self) -> None:
        if self._pending is not None:
            self.incomplete += 1
            self._pending = None

    def _complete(self) -> RecordedSnapshot | None:
        p = self._pending
        if p is None or len(p.order) < p.expected:
            return None
        if any(len(p.rows[k]) < 3 for k in p.order):  # P, V and S
            return None
        n = p.expected
        ks = p.order[:n]
        ids = tuple(self.names.get(k, f"#{k}") for k in ks)
        c = np.array([p.rows[k]["OBP"] for k in ks], dtype=np.float64).reshape(n, 3)
        v = np.array([p.rows[k]["OBV"] for k in ks], dtype=np.float64).reshape(n, 3)
        s = np.array([p.rows[k]["OBS"] for k in ks], dtype=np.float64).reshape(n, 3)
        snap = RecordedSnapshot(
            p.time_boot_ms, ObstacleSet(ids, c, v, s[:, 0].copy(), s[:, 1].copy())
        )
        self.snapshots.append(snap)
        self._pending = None
        return snap


def _text(value: object) -> str:
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    return str(value).rstrip("\x00")
