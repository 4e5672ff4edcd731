"""Flight metrics, accumulated tick by tick (pure).

Definitions (the keys of ``companion sim --json``):

* ``collisions``: control ticks with a clearance < 0 to any obstacle (vehicle surface to
  obstacle surface, from the *true* positions);
* ``min_clearance_m`` and ``min_clearance_by_obstacle_m``: the smallest such clearance;
* ``path_length_m``: distance flown; ``tracking_rms_m``: RMS of the distance to the
  planner's reference point q_d;
* ``rms_jerk_mps3``: RMS of the vehicle's jerk (finite difference of its acceleration
  between ticks);
* ``max_lateral_accel_mps2``, ``max_tilt_deg``, ``max_speed_mps``: of the vehicle as flown
  (tilt of its thrust axis, ground speed);
* ``limit_violations``: setpoints that broke a planner limit (speed, lateral acceleration,
  tilt, thrust) plus control ticks with the vehicle outside the geofence; both are held
  at zero by design, and counted separately as ``setpoint_limit_violations`` and
  ``geofence_violations``.
"""

from __future__ import annotations

import math
from typing import Any

from companion.planner.limits import GeofenceConfig, Limits, LimitsConfig, setpoint_violations
from companion.planner.types import FloatArray, ObstacleSet, Setpoint

__all__ = ["FlightMetrics"]


class FlightMetrics:
    def __init__(
        self,
        obstacle_ids: tuple[str, ...],
        limits: LimitsConfig,
        fence: GeofenceConfig,
        vehicle_radius_m: float,
    ) -> None:
        self._ids = obstacle_ids
        self._lim = Limits.of(limits)
        self._fence = fence
        self._r = vehicle_radius_m
        self._min_by = [math.inf] * len(obstacle_ids)
        self.ticks = 0
        self.collisions = 0
        self.path_length_m = 0.0
        self._track_sq = 0.0
        self._jerk_sq = 0.0
        self._jerk_n = 0
        self.max_lateral_accel_mps2 = 0.0
        self.max_tilt_deg = 0.0
        self.max_speed_mps = 0.0
        self.setpoint_violations = 0
        self.violation_kinds: dict[str, int] = {}
        self.geofence_violations = 0
        self._last_p: tuple[float, float, float] | None = None
        self._last_a: tuple[float, float, float] | None = None
        self._last_t = 0.0
        self.brake_ticks = 0
        self.escape_ticks = 0

    def record(
        self,
        t_s: float,
        position: FloatArray,
        velocity: FloatArray,
        accel: FloatArray,
        tilt_rad: float,
        obstacles: ObstacleSet,
        setpoint: Setpoint,
        tracking_error_m: float,
    ) -> float:
        """Add one control tick; returns the tick's minimum clearance (inf: no obstacles)."""
        self.ticks += 1
        min_c = math.inf
        px, py, pz = position.tolist()
        if obstacles.count:
            r = self._r
            mb = self._min_by
            for i, d in enumerate(obstacles.surface_distances(px, py, pz)):
                c = d - r
                if c < mb[i]:
                    mb[i] = c
                if c < min_c:
                    min_c = c
            if min_c < 0.0:
                self.collisions += 1
        lp = self._last_p
        if lp is not None:
            self.path_length_m += math.sqrt(
                (px - lp[0]) ** 2 + (py - lp[1]) ** 2 + (pz - lp[2]) ** 2
            )
        self._last_p = (px, py, pz)
        ax, ay, az = accel.tolist()
        la = self._last_a
        if la is not None:
            dt = t_s - self._last_t
            if dt > 0:
                self._jerk_sq += ((ax - la[0]) ** 2 + (ay - la[1]) ** 2 + (az - la[2]) ** 2) / (
                    dt * dt
                )
                self._jerk_n += 1
        self._last_a = (ax, ay, az)
        self._last_t = t_s
        self._track_sq += tracking_error_m * tracking_error_m
        a_lat = math.sqrt(ax * ax + ay * ay)
        if a_lat > self.max_lateral_accel_mps2:
            self.max_lateral_accel_mps2 = a_lat
        tilt = math.degrees(tilt_rad)
        if tilt > self.max_tilt_deg:
            self.max_tilt_deg = tilt
        vx, vy, vz = velocity.tolist()
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if speed > self.max_speed_mps:
            self.max_speed_mps = speed
        sv = setpoint.velocity_ned_mps.tolist()
        sa = setpoint.accel_ned_mps2.tolist()
        bad = setpoint_violations((sv[0], sv[1], sv[2]), (sa[0], sa[1], sa[2]), self._lim)
        if bad:
            self.setpoint_violations += 1
            for b in bad:
                self.violation_kinds[b] = self.violation_kinds.get(b, 0) + 1
        if not self._fence.contains(px, py, pz):
            self.geofence_violations += 1
        return min_c

    def summary(self) -> dict[str, Any]:
        n = max(self.ticks, 1)
        by = {
            i: (round(c, 4) if math.isfinite(c) else None)
            for i, c in zip(self._ids, self._min_by, strict=True)
        }
        finite = [c for c in self._min_by if math.isfinite(c)]
        return {
            "collisions": self.collisions,
            "min_clearance_m": round(min(finite), 4) if finite else None,
            "min_clearance_by_obstacle_m": by,
            "path_length_m": round(self.path_length_m, 3),
            "tracking_rms_m": round(math.sqrt(self._track_sq / n), 4),
            "rms_jerk_mps3": round(math.sqrt(self._jerk_sq / max(self._jerk_n, 1)), 4),
            "max_lateral_accel_mps2": round(self.max_lateral_accel_mps2, 4),
            "max_tilt_deg": round(self.max_tilt_deg, 3),
            "max_speed_mps": round(self.max_speed_mps, 4),
            "limit_violations": self.setpoint_violations + self.geofence_violations,
            "setpoint_limit_violations": self.setpoint_violations,
            "setpoint_violation_kinds": dict(self.violation_kinds),
            "geofence_violations": self.geofence_violations,
            "brake_ticks": self.brake_ticks,
            "escape_ticks": self.escape_ticks,
        }
