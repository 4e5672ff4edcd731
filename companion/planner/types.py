"""Plain values that flow through the planner: vehicle state, obstacles, setpoints.

Frames and units: MAVLink LOCAL_NED (x north, y east, z down), metres, seconds, radians.
Vectors are numpy float64 arrays of shape (3,); obstacle sets are structure-of-arrays so
that the potential field is evaluated for all obstacles at once.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "SCALAR_MAX_OBSTACLES",
    "FloatArray",
    "ObstacleSet",
    "Setpoint",
    "SetpointMode",
    "VehicleState",
    "vec3",
]

FloatArray = NDArray[np.float64]

#: Below this many obstacles plain-float loops beat numpy's per-call overhead (about 1 us
#: per array operation); the kernels that switch on it are tested against each other.
SCALAR_MAX_OBSTACLES = 24


def vec3(x: float, y: float, z: float) -> FloatArray:
    """A float64 3-vector."""
    return np.array((x, y, z), dtype=np.float64)


@dataclass(slots=True)
class VehicleState:
    """What the planner knows of the vehicle at time ``t_s`` (the vehicle's own clock)."""

    t_s: float
    position_ned_m: FloatArray
    velocity_ned_mps: FloatArray
    yaw_rad: float = 0.0


class SetpointMode(enum.Enum):
    """Why a setpoint has the value it has."""

    TRACK = "track"  # FPID-APFM (or the baseline) computed it
    ESCAPE = "escape"  # tracking, with the local-minimum escape active
    BRAKE_HOLD = "brake_hold"  # inputs stale or planning failed: brake to zero and hold


@dataclass(slots=True)
class Setpoint:
    """A velocity + acceleration setpoint in LOCAL_NED, as SET_POSITION_TARGET_LOCAL_NED."""

    t_s: float
    velocity_ned_mps: FloatArray
    accel_ned_mps2: FloatArray
    yaw_rad: float = float("nan")  # NaN: not commanded
    yaw_rate_rps: float = float("nan")  # NaN: not commanded
    mode: SetpointMode = SetpointMode.TRACK


@dataclass(frozen=True, slots=True)
class ObstacleSet:
    """Obstacles at one instant, structure-of-arrays.

    Each obstacle is a vertical capsule: the set of points within ``radius_m`` of the
    vertical segment from ``z_top`` to ``z_bottom`` (NED, so top < bottom) through
    ``center``. A sphere has ``half_height_m == 0``; a tree or pole has a half height.
    ``velocity_ned_mps`` is zero for static obstacles.
    """

    ids: tuple[str, ...]
    center_ned_m: FloatArray  # (N, 3): centre of the segment
    velocity_ned_mps: FloatArray  # (N, 3)
    radius_m: FloatArray  # (N,)
    half_height_m: FloatArray  # (N,)
    _cache: dict[str, list[float]] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = len(self.ids)
        if (
            self.center_ned_m.shape != (n, 3)
            or self.velocity_ned_mps.shape != (n, 3)
            or self.radius_m.shape != (n,)
            or self.half_height_m.shape != (n,)
        ):
            msg = f"ObstacleSet arrays disagree with {n} ids"
            raise ValueError(msg)

    @property
    def count(self) -> int:
        return len(self.ids)

    def shape_lists(self) -> tuple[list[float], list[float]]:
        """Radii and half heights as Python lists, computed once per set.

        A set's shapes never change (a world moves its obstacles by updating the centre and
        velocity arrays in place), so the hot loops read these instead of converting the
        arrays every tick.
        """
        c = self._cache
        if not c:
            c["r"] = self.radius_m.tolist()
            c["hh"] = self.half_height_m.tolist()
        return c["r"], c["hh"]

    @staticmethod
    def empty() -> ObstacleSet:
        z3 = np.zeros((0, 3))
        return ObstacleSet((), z3, z3.copy(), np.zeros(0), np.zeros(0))

    @staticmethod
    def from_lists(
        ids: list[str] | tuple[str, ...],
        centers: list[tuple[float, float, float]] | FloatArray,
        radii: list[float] | FloatArray,
        velocities: list[tuple[float, float, float]] | FloatArray | None = None,
        half_heights: list[float] | FloatArray | None = None,
    ) -> ObstacleSet:
        n = len(ids)
        c = np.asarray(centers, dtype=np.float64).reshape(n, 3)
        v = (
            np.zeros((n, 3))
            if velocities is None
            else np.asarray(velocities, dtype=np.float64).reshape(n, 3)
        )
        r = np.asarray(radii, dtype=np.float64).reshape(n)
        h = np.zeros(n) if half_heights is None else np.asarray(half_heights, np.float64).reshape(n)
        return ObstacleSet(tuple(ids), c, v, r, h)

    def surface_distances(self, x: float, y: float, z: float) -> list[float]:
        """Distance from a point to each obstacle's surface, as a list (negative inside).

        Scalar arithmetic below :data:`SCALAR_MAX_OBSTACLES` obstacles, numpy above.
        """
        if self.count > SCALAR_MAX_OBSTACLES:
            d: list[float] = self.surface_distance_m(np.array((x, y, z))).tolist()
            return d
        out: list[float] = []
        radii, hhs = self.shape_lists()
        for (cx, cy, cz), r, hh in zip(self.center_ned_m.tolist(), radii, hhs, strict=True):
            rz = z - cz
            rz = rz - hh if rz > hh else (rz + hh if rz < -hh else 0.0)
            rx = x - cx
            ry = y - cy
            out.append(math.sqrt(rx * rx + ry * ry + rz * rz) - r)
        return out

    def surface_distance_m(self, point_ned_m: FloatArray) -> FloatArray:
        """Distance from ``point`` to each obstacle's surface (negative inside)."""
        if self.count == 0:
            return np.zeros(0)
        rel = point_ned_m - self.center_ned_m
        dz = np.clip(rel[:, 2], -self.half_height_m, self.half_height_m)
        rel[:, 2] -= dz
        dist: FloatArray = np.sqrt(np.einsum("ij,ij->i", rel, rel))
        return dist - self.radius_m
