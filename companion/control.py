"""The daemon's control step (pure): vehicle state + obstacles -> one safe setpoint.

Theory of operation
-------------------
:class:`ControlLoop` wraps the planner with the daemon's failsafes, in this order, every
time it is asked for a setpoint (on each fresh LOCAL_POSITION_NED, and by the wall-clock
watchdog between them):

1. **stale position** - no position, or one older than ``position_stale_s`` (our clock,
   receive time): brake to zero velocity and hold (``BRAKE_HOLD``), never guess;
2. **planning error** - any exception from the planner (a bug, or inputs it cannot use):
   brake and hold, counted and remembered for the log (``last_exception``); the loop keeps
   running. The planner's state is reset except its progress along the path, so when
   planning works again the vehicle goes on from where it is;
3. **obstacle feed lost while movers are expected** - the horizontal speed of the
   setpoint is capped at ``feed_lost_speed_cap_mps`` (and the acceleration feed-forward
   scaled with it), so the vehicle creeps instead of flying blind at full speed;
4. otherwise the planner's setpoint as it is (finite and within every limit by the
   planner's own invariants, re-checked here: a non-finite value is a planning error).

The planner is stepped with the vehicle's own time (``time_boot_ms``), so the loop follows
a SITL running faster than real time. The same position is planned at most once: a
watchdog call with no new position repeats the brake/hold decision but does not step the
planner again.
"""

from __future__ import annotations

import copy
import enum
import math
from dataclasses import dataclass, field

import numpy as np

from companion.planner.planner import Planner, PlannerSnapshot
from companion.planner.types import ObstacleSet, Setpoint, SetpointMode, VehicleState
from companion.settings import FailsafeConfig

__all__ = [
    "PLANNED_REASONS",
    "ControlLoop",
    "ControlSnapshot",
    "ControlStats",
    "Decision",
    "Reason",
]


class Reason(enum.Enum):
    PLANNED = "planned"
    NO_POSITION = "no_position"
    STALE_POSITION = "stale_position"
    PLANNER_ERROR = "planner_error"
    FEED_LOST_CAPPED = "feed_lost_capped"
    REPEAT = "repeat"  # watchdog: no new position since the last plan


#: the reasons of a decision that planned (the planner stepped; a capped plan included)
PLANNED_REASONS = frozenset({Reason.PLANNED, Reason.FEED_LOST_CAPPED})


@dataclass(slots=True)
class Decision:
    setpoint: Setpoint
    reason: Reason
    time_boot_ms: int  # the vehicle time the setpoint answers (lockstep stamp)


@dataclass(slots=True)
class ControlStats:
    planned: int = 0
    brakes: int = 0
    planner_errors: int = 0
    capped: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)
    last_error: str | None = None


@dataclass(frozen=True, slots=True)
class ControlSnapshot:
    """What :meth:`ControlLoop.snapshot` keeps: opaque to callers."""

    planner: PlannerSnapshot
    last: Decision | None
    last_planned_ms: int | None
    stats: ControlStats


class ControlLoop:
    def __init__(self, planner: Planner, failsafe: FailsafeConfig) -> None:
        self.planner = planner
        self.failsafe = failsafe
        self.stats = ControlStats()
        #: the last planning failure itself (with its traceback), for the daemon's log
        self.last_exception: Exception | None = None
        self._last_planned_ms: int | None = None
        self._last: Decision | None = None

    def decide(
        self,
        state: VehicleState | None,
        position_age_s: float,
        obstacles: ObstacleSet,
        *,
        feed_lost: bool,
    ) -> Decision:
        """The setpoint to send now (see the module notes for the rules)."""
        fs = self.failsafe
        if state is None:
            return self._brake(0.0, Reason.NO_POSITION, 0)
        stamp = round(state.t_s * 1000.0)
        if not position_age_s <= fs.position_stale_s:
            return self._brake(state.t_s, Reason.STALE_POSITION, stamp)
        if self._last is not None and self._last_planned_ms == stamp:
            self._count(Reason.REPEAT)
            return Decision(self._last.setpoint, Reason.REPEAT, stamp)
        try:
            sp = self.planner.step(state, obstacles)
            if not (
                np.isfinite(sp.velocity_ned_mps).all() and np.isfinite(sp.accel_ned_mps2).all()
            ):
                raise ValueError("planner returned a non-finite setpoint")  # noqa: TRY301
        except Exception as exc:  # noqa: BLE001 - any planning failure must brake, not crash
            self.stats.planner_errors += 1
            self.stats.last_error = f"{type(exc).__name__}: {exc}"
            self.last_exception = exc
            # forget what may have caused it, but not the progress along the path: a fresh
            # planner would pull the vehicle back to the path's start
            self.planner.reset(keep_path_time=True)
            return self._brake(state.t_s, Reason.PLANNER_ERROR, stamp)
        reason = Reason.PLANNED
        if feed_lost and sp.mode is not SetpointMode.BRAKE_HOLD:
            sp, capped = _cap_horizontal(sp, fs.feed_lost_speed_cap_mps)
            if capped:
                reason = Reason.FEED_LOST_CAPPED
                self.stats.capped += 1
        self.stats.planned += 1
        self._last_planned_ms = stamp
        d = Decision(sp, reason, stamp)
        self._last = d
        self._count(reason)
        return d

    def snapshot(self) -> ControlSnapshot:
        """The loop's and its planner's memory between decisions (a copy, all of it):
        :meth:`restore` decides again from it as if the decisions since had not been."""
        return ControlSnapshot(
            self.planner.snapshot(), self._last, self._last_planned_ms, copy.deepcopy(self.stats)
        )

    def restore(self, snapshot: ControlSnapshot) -> None:
        self.planner.restore(snapshot.planner)
        self._last = snapshot.last
        self._last_planned_ms = snapshot.last_planned_ms
        self.stats = copy.deepcopy(snapshot.stats)

    def _brake(self, t_s: float, reason: Reason, stamp: int) -> Decision:
        self.stats.brakes += 1
        self._count(reason)
        self._last = None
        self._last_planned_ms = None
        return Decision(self.planner.brake(t_s), reason, stamp)

    def _count(self, reason: Reason) -> None:
        self.stats.by_reason[reason.value] = self.stats.by_reason.get(reason.value, 0) + 1


def _cap_horizontal(sp: Setpoint, cap_mps: float) -> tuple[Setpoint, bool]:
    v = sp.velocity_ned_mps
    h = math.hypot(float(v[0]), float(v[1]))
    if h <= cap_mps:
        return sp, False
    k = cap_mps / h
    vel = v.copy()
    vel[:2] *= k
    acc = sp.accel_ned_mps2.copy()
    acc[:2] *= k
    return (
        Setpoint(sp.t_s, vel, acc, sp.yaw_rad, sp.yaw_rate_rps, sp.mode),
        True,
    )
