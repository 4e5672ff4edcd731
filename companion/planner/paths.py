"""Nominal paths: the reference ``q_d(tau)`` the attractive force drives to (paper sec 5).

A path is sampled at *path time* ``tau`` (seconds of nominal progress, 0 to ``duration_s``)
and gives the reference position, velocity and acceleration (NED). After ``duration_s`` it
holds its end point with zero velocity. The planner advances ``tau`` with a governor (the
reference waits for a vehicle that has fallen far behind), so path time is not wall time.

Shapes, each a pydantic config with ``kind``:

* ``waypoints``: straight legs between points at a constant speed;
* ``helix``: circles about a vertical axis at a horizontal speed, climbing (or not) from a
  start to an end altitude: a periodic path inside the cylindrical workspace;
* ``lawnmower``: the survey pattern of environmental monitoring, back-and-forth passes
  ``spacing_m`` apart over a rectangle, built as waypoints.
"""

from __future__ import annotations

import bisect
import math
from typing import Annotated, Literal, Protocol

from pydantic import Field, model_validator

from companion.config import StrictModel

__all__ = [
    "HelixPath",
    "HelixPathConfig",
    "LawnmowerPathConfig",
    "NominalPath",
    "PathConfig",
    "PathSample",
    "WaypointPath",
    "WaypointPathConfig",
    "build_path",
]

Vec = tuple[float, float, float]
PathSample = tuple[Vec, Vec, Vec]  # position, velocity, acceleration


class NominalPath(Protocol):
    @property
    def duration_s(self) -> float: ...

    @property
    def end_point(self) -> Vec: ...

    def sample(self, tau: float) -> PathSample:
        """Reference position, velocity and acceleration at path time ``tau``."""
        ...


_ZERO: Vec = (0.0, 0.0, 0.0)


class WaypointPath:
    """Constant-speed straight legs through the points."""

    def __init__(self, points: list[Vec], speed_mps: float) -> None:
        if len(points) < 2:
            raise ValueError("a waypoint path needs at least two points")
        if speed_mps <= 0:
            raise ValueError("speed_mps must be > 0")
        self._pts = [tuple(map(float, p)) for p in points]
        self._speed = speed_mps
        cum = [0.0]
        for a, b in zip(self._pts, self._pts[1:], strict=False):
            cum.append(cum[-1] + math.dist(a, b))
        if cum[-1] <= 0:
            raise ValueError("waypoints must not all coincide")
        self._cum = cum
        self._length = cum[-1]

    @property
    def duration_s(self) -> float:
        return self._length / self._speed

    @property
    def length_m(self) -> float:
        return self._length

    @property
    def end_point(self) -> Vec:
        p = self._pts[-1]
        return (p[0], p[1], p[2])

    def sample(self, tau: float) -> PathSample:
        s = self._speed * tau
        if s >= self._length:
            return self.end_point, _ZERO, _ZERO
        s = max(s, 0.0)
        i = bisect.bisect_right(self._cum, s) - 1
        while self._cum[i + 1] - self._cum[i] <= 0.0:  # zero-length leg
            i += 1
        a = self._pts[i]
        b = self._pts[i + 1]
        seg = self._cum[i + 1] - self._cum[i]
        f = (s - self._cum[i]) / seg
        ux = (b[0] - a[0]) / seg
        uy = (b[1] - a[1]) / seg
        uz = (b[2] - a[2]) / seg
        pos = (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2]))
        v = self._speed
        return pos, (v * ux, v * uy, v * uz), _ZERO


class HelixPath:
    """Circles of ``radius_m`` about a vertical axis, altitude linear in path time."""

    def __init__(
        self,
        center_ne_m: tuple[float, float],
        radius_m: float,
        speed_mps: float,
        start_altitude_m: float,
        end_altitude_m: float,
        duration_s: float,
        start_angle_rad: float = 0.0,
        clockwise: bool = True,
    ) -> None:
        self._cn, self._ce = center_ne_m
        self._r = radius_m
        self._w = (speed_mps / radius_m) * (1.0 if clockwise else -1.0)
        self._alt0 = start_altitude_m
        self._climb = (end_altitude_m - start_altitude_m) / duration_s
        self._dur = duration_s
        self._th0 = start_angle_rad

    @property
    def duration_s(self) -> float:
        return self._dur

    @property
    def end_point(self) -> Vec:
        return self.sample(self._dur)[0]

    def sample(self, tau: float) -> PathSample:
        moving = 0.0 <= tau < self._dur
        t = min(max(tau, 0.0), self._dur)
        th = self._th0 + self._w * t
        c = math.cos(th)
        s = math.sin(th)
        r = self._r
        pos = (self._cn + r * c, self._ce + r * s, -(self._alt0 + self._climb * t))
        if not moving:
            return pos, _ZERO, _ZERO
        w = self._w
        vel = (-r * w * s, r * w * c, -self._climb)
        acc = (-r * w * w * c, -r * w * w * s, 0.0)
        return pos, vel, acc


class WaypointPathConfig(StrictModel):
    kind: Literal["waypoints"] = "waypoints"
    points_ned_m: list[tuple[float, float, float]] = Field(min_length=2, description="NED, m")
    speed_mps: float = Field(gt=0, description="m/s along the legs")

    def build(self) -> WaypointPath:
        return WaypointPath(list(self.points_ned_m), self.speed_mps)


class HelixPathConfig(StrictModel):
    kind: Literal["helix"] = "helix"
    center_ne_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = Field(gt=0, description="m")
    speed_mps: float = Field(gt=0, description="horizontal speed along the circle, m/s")
    start_altitude_m: float = Field(description="m above the local origin")
    end_altitude_m: float = Field(description="m above the local origin")
    duration_s: float = Field(gt=0, description="path time from start to end, s")
    start_angle_deg: float = Field(0.0, description="angle from north of the start point")
    clockwise: bool = Field(True, description="seen from above (N to E)")

    def build(self) -> HelixPath:
        return HelixPath(
            self.center_ne_m,
            self.radius_m,
            self.speed_mps,
            self.start_altitude_m,
            self.end_altitude_m,
            self.duration_s,
            math.radians(self.start_angle_deg),
            self.clockwise,
        )


class LawnmowerPathConfig(StrictModel):
    kind: Literal["lawnmower"] = "lawnmower"
    origin_ne_m: tuple[float, float] = Field(description="first corner N, E, m")
    length_m: float = Field(gt=0, description="pass length along the heading, m")
    width_m: float = Field(gt=0, description="extent across the passes, m")
    spacing_m: float = Field(gt=0, description="distance between passes, m")
    altitude_m: float = Field(gt=0, description="m above the local origin")
    heading_deg: float = Field(0.0, description="direction of the first pass from north")
    speed_mps: float = Field(gt=0, description="m/s")

    @model_validator(mode="after")
    def _passes(self) -> LawnmowerPathConfig:
        if self.width_m / self.spacing_m > 1000:
            raise ValueError("more than 1000 passes: spacing_m too small for width_m")
        return self

    def waypoints(self) -> list[Vec]:
        h = math.radians(self.heading_deg)
        along = (math.cos(h), math.sin(h))
        across = (-math.sin(h), math.cos(h))
        n_pass = math.floor(self.width_m / self.spacing_m + 1e-9) + 1
        pts: list[Vec] = []
        z = -self.altitude_m
        for k in range(n_pass):
            off = k * self.spacing_m
            a0 = 0.0 if k % 2 == 0 else self.length_m
            a1 = self.length_m - a0
            pts.extend(
                (
                    self.origin_ne_m[0] + a * along[0] + off * across[0],
                    self.origin_ne_m[1] + a * along[1] + off * across[1],
                    z,
                )
                for a in (a0, a1)
            )
        return pts

    def build(self) -> WaypointPath:
        return WaypointPath(self.waypoints(), self.speed_mps)


PathConfig = Annotated[
    WaypointPathConfig | HelixPathConfig | LawnmowerPathConfig, Field(discriminator="kind")
]


def build_path(config: WaypointPathConfig | HelixPathConfig | LawnmowerPathConfig) -> NominalPath:
    return config.build()
