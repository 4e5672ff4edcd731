"""Per-link telemetry schedule: which message goes out how often, in simulated time.

Each link has its own schedule (PX4 runs one MAVLink instance per link, and
SET_MESSAGE_INTERVAL changes the instance it arrived on). A message is due when
``t >= next_due``; after sending, ``next_due`` advances by whole intervals from its
phase, so the long-run rate is exact whatever the tick, and a tick that skipped several
periods sends once (no burst). Intervals follow MAV_CMD_SET_MESSAGE_INTERVAL: > 0 an
interval in microseconds, -1 disable, 0 back to the default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = ["Schedule"]


@dataclass(slots=True)
class _Stream:
    interval_s: float
    next_due_s: float


@dataclass(slots=True)
class Schedule:
    """Message id -> interval for one link; ``defaults`` is what interval 0 restores."""

    defaults: dict[int, float]
    _streams: dict[int, _Stream] = field(default_factory=dict)
    _next_s: float = -math.inf  # no stream is due before this (the earliest next_due_s)

    def __post_init__(self) -> None:
        for msg_id, interval in self.defaults.items():
            if interval > 0:
                self._streams[msg_id] = _Stream(interval, 0.0)
        self._next_s = -math.inf

    def set_interval_us(self, msg_id: int, interval_us: float, now_s: float) -> bool:
        """Apply SET_MESSAGE_INTERVAL; False when the value is not one the command allows."""
        if not math.isfinite(interval_us):
            return False
        self._next_s = -math.inf  # recomputed by the next due()
        if interval_us == -1:
            self._streams.pop(msg_id, None)
            return True
        if interval_us == 0:
            d = self.defaults.get(msg_id, 0.0)
            if d > 0:
                self._streams[msg_id] = _Stream(d, now_s)
            else:
                self._streams.pop(msg_id, None)
            return True
        if interval_us < 0:
            return False
        self._streams[msg_id] = _Stream(interval_us * 1e-6, now_s)
        return True

    def interval_s(self, msg_id: int) -> float | None:
        s = self._streams.get(msg_id)
        return None if s is None else s.interval_s

    def may_be_due(self, now_s: float) -> bool:
        """False when :meth:`due` would return nothing at ``now_s`` (a cheap look)."""
        return now_s + 1e-9 >= self._next_s

    def due(self, now_s: float) -> list[int]:
        """Message ids due at ``now_s`` (each advanced past ``now_s``)."""
        out: list[int] = []
        if now_s + 1e-9 < self._next_s:
            return out  # most ticks: nothing is due
        earliest = math.inf
        for msg_id, s in self._streams.items():
            if now_s + 1e-9 >= s.next_due_s:
                out.append(msg_id)
                # at least one period, even when now is a hair before next_due (tolerance)
                periods = max(1, math.floor((now_s - s.next_due_s) / s.interval_s + 1e-9) + 1)
                s.next_due_s += periods * s.interval_s
            if s.next_due_s < earliest:
                earliest = s.next_due_s
        self._next_s = earliest
        return out
