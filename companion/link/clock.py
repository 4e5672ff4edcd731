"""The engagement's clock: the companion's own, but never slower than the vehicle's (pure).

Why: the engagement machine's timers (PX4's pre-stream before OFFBOARD, command retries and
ACK timeouts, the heartbeat rate, the autopilot-lost timeout) and the ages of the vehicle's
state are about the *vehicle's* time: PX4 judges the setpoint stream and its pre-arm checks
by its own clock. On a real autopilot that is wall time; against a SITL running faster than
real time (sim-bridge ``--speed N``, or lockstep, often 20-50x) a wall-clock second is many
simulated ones, and the vehicle would hover for tens of simulated seconds before the
companion engaged, while the scenario's movers go on (a mover timed to cross the path
where the vehicle should be would hit it, hovering at the start).

:class:`VehicleClock` advances, between two positions, by the larger of the wall time and
the vehicle time (``time_boot_ms``) that passed; between positions, and when the vehicle
is silent, with the wall clock. So it is the wall clock against a real autopilot (up to
telemetry jitter: a late position adds its lateness once), the vehicle's clock against a
fast SITL, never goes back (a vehicle reboot, ``time_boot_ms`` falling, counts as wall
time), and a telemetry outage still ages the vehicle's state in real seconds: positions
more than :data:`SILENCE_S` of wall time apart count their wall time only (the vehicle
time that passed while nothing was heard is not added on top when it speaks again, which
would age everything heard before the outage by it at once).
"""

from __future__ import annotations

import math

__all__ = ["SILENCE_S", "VehicleClock"]

#: positions further apart than this (wall time, s) are a silence, not a fast vehicle
SILENCE_S = 0.25


class VehicleClock:
    def __init__(self) -> None:
        self._mono_s: float | None = None  # the wall (monotonic) time of the last position
        self._vehicle_s = 0.0  # its time_boot_ms, s
        self._now_s = 0.0  # this clock at the last position

    def observe(self, time_boot_ms: int, mono_s: float) -> None:
        """A position stamped ``time_boot_ms`` was received at ``mono_s`` (companion clock)."""
        vehicle_s = time_boot_ms / 1000.0
        if not (math.isfinite(mono_s) and math.isfinite(vehicle_s)):
            return
        last = self._mono_s
        if last is None:
            self._now_s = mono_s
        else:
            wall = max(0.0, mono_s - last)
            ran = vehicle_s - self._vehicle_s
            # a reboot, or a silence (an outage, measured in wall time as it happened): wall
            self._now_s += max(wall, ran) if ran >= 0.0 and wall <= SILENCE_S else wall
        self._mono_s = mono_s
        self._vehicle_s = vehicle_s

    def now(self, mono_s: float) -> float:
        """This clock at ``mono_s``: the companion's clock until a position was seen."""
        last = self._mono_s
        if last is None:
            return mono_s
        return self._now_s + max(0.0, mono_s - last)
