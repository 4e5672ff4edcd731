"""Play a tlog's vehicle telemetry to a UDP endpoint at the recorded pace (as mavplayback).

Theory of operation
-------------------
:func:`playback_frames` (pure) picks the frames to send and when: every valid frame from
the vehicle's system (all its components: autopilot, camera, gimbal...), as recorded, byte
for byte -- not the ground station's, not a radio's, and not those of a controller that
commanded the vehicle (a recorded companion, with its record-only frames, or a script
sending setpoints): the listener, typically a running ``companion run``, is the
controller now. Each frame gets its offset
from the first one in recorded time, with any silence longer than ``max_gap_s`` (a
session gap of a log MAVProxy appended to, a dead link) shortened to ``max_gap_s``.

:func:`play` sends them, one frame per datagram as mavplayback does, each at ``offset /
speed`` after the start by the clock it is given, sleeping with the ``sleep`` it is given
(the edge passes the event loop's; tests may pass their own). A frame that is late (the
machine was busy) goes at once; the pace then catches up rather than drifting.
:func:`play_udp` is the asyncio edge: a connected UDP socket to the endpoint.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass
from typing import Final, NamedTuple

from companion.records import RECORDER_COMPONENT_ID
from companion.replay.timeline import Timeline

__all__ = ["MAX_GAP_S", "PlayStats", "play", "play_udp", "playback_frames"]

#: Longer silences in the log are shortened to this (recorded seconds, before the speed).
MAX_GAP_S: Final = 2.0


@dataclass(slots=True)
class PlayStats:
    frames: int = 0
    late_frames: int = 0  # sent more than 50 ms after their time
    max_late_s: float = 0.0
    duration_s: float = 0.0


class _VehicleRange(NamedTuple):
    """The records of one session with a vehicle: what of them is the vehicle's."""

    first_index: int
    last_index: int
    system: int  # the vehicle's system id: its frames are those of this system...
    excluded: frozenset[int]  # ...except these sources (system << 8 | component)


def _vehicle_ranges(timeline: Timeline, companion_ids: tuple[int, int]) -> list[_VehicleRange]:
    """One range per session that has a vehicle, in the timeline's order."""
    ranges: list[_VehicleRange] = []
    for s in timeline.sessions:
        if s.vehicle is None:
            continue
        others = {a << 8 | b for a, b in s.controllers | s.setpoint_sources}
        # and the recorded companion's record-only frames (its recorder, tlog only)
        others |= {a << 8 | RECORDER_COMPONENT_ID for a, _ in s.controllers}
        others.add(companion_ids[0] << 8 | companion_ids[1])
        others.discard(s.vehicle[0] << 8 | s.vehicle[1])
        ranges.append(_VehicleRange(s.first_index, s.last_index, s.vehicle[0], frozenset(others)))
    return ranges


def playback_frames(
    records: Iterable[tuple[int, bytes]],
    timeline: Timeline,
    *,
    companion_ids: tuple[int, int] = (1, 191),
    max_gap_s: float = MAX_GAP_S,
) -> list[tuple[float, bytes]]:
    """``(offset_s, frame)`` of every frame to send (see the module notes).

    ``records`` are the same records the timeline was built from, in the same order.
    """
    if not max_gap_s >= 0:
        raise ValueError(f"max_gap_s = {max_gap_s!r}: must be >= 0")
    sources = timeline.record_sources
    rejected = timeline.rejected_indices
    ranges = _vehicle_ranges(timeline, companion_ids)
    out: list[tuple[float, bytes]] = []
    k = 0
    offset = 0.0
    last_us: int | None = None
    gap_us = max_gap_s * 1e6
    for i, (ts, frame) in enumerate(records):
        while k < len(ranges) and i > ranges[k].last_index:
            k += 1
        if k == len(ranges):
            break
        first, _last, system, excluded = ranges[k]
        if i < first or i in rejected:
            continue
        src = sources[i]
        if src >> 8 != system or src in excluded:
            continue
        t_us = ts & ~3
        if last_us is not None:
            dt = t_us - last_us
            if dt > 0:
                offset += min(dt, gap_us) / 1e6
        last_us = t_us
        out.append((offset, frame))
    return out


async def play(
    frames: list[tuple[float, bytes]],
    *,
    send: Callable[[bytes], None],
    speed: float = 1.0,
    clock: Callable[[], float],
    sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
) -> PlayStats:
    """Send ``frames`` at ``offset / speed`` after the start (see the module notes)."""
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed = {speed!r}: must be a finite number > 0")
    st = PlayStats()
    start = clock()
    for offset, frame in frames:
        due = start + offset / speed
        wait = due - clock()
        if wait > 0:
            await sleep(wait)
        else:
            late = -wait
            if late > 0.05:
                st.late_frames += 1
            if late > st.max_late_s:
                st.max_late_s = late
        send(frame)
        st.frames += 1
    st.duration_s = clock() - start
    return st


async def play_udp(
    frames: list[tuple[float, bytes]], host: str, port: int, *, speed: float = 1.0
) -> PlayStats:
    """:func:`play` to ``host:port`` over UDP (what the listener sends back is ignored)."""
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(
        asyncio.DatagramProtocol, remote_addr=(host, port)
    )
    try:
        return await play(frames, send=transport.sendto, speed=speed, clock=loop.time)
    finally:
        transport.close()
