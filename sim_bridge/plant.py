"""The plant interface: anything the planner's setpoints can fly.

A plant is the vehicle *with* its autopilot's setpoint tracking: it takes the target that
``SET_POSITION_TARGET_LOCAL_NED`` carries (:class:`TargetLocalNed`) and advances the
physics by one control period under a wind model. Two plants implement it: the point-mass
(:mod:`sim_bridge.vehicle.pointmass`, the paper's appendix loop) and the 6-DOF quadrotor
with its PX4-style cascade (:mod:`sim_bridge.vehicle.quadrotor`).

Pure and synchronous: no sockets, no clock. Time advances only through ``step``.

The value types here are plain (not frozen) slotted dataclasses because they are built on
every control tick and frozen ones cost three times as much to construct; treat them as
immutable values all the same.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = ["NAN3", "Plant", "PlantState", "TargetLocalNed", "WindModel"]

FloatArray = NDArray[np.float64]


def _nan3() -> FloatArray:
    return np.full(3, np.nan)


NAN3: FloatArray = _nan3()


@dataclass(slots=True)
class TargetLocalNed:
    """A setpoint in the form SET_POSITION_TARGET_LOCAL_NED carries (frame LOCAL_NED).

    Any mix per axis: a NaN component is "not commanded". ``hold`` asks the controller to
    hold the position it has (hover/brake), whatever else is set.
    """

    position_m: FloatArray = field(default_factory=_nan3)
    velocity_mps: FloatArray = field(default_factory=_nan3)
    accel_mps2: FloatArray = field(default_factory=_nan3)
    yaw_rad: float = math.nan
    yaw_rate_rps: float = math.nan
    hold: bool = False


@dataclass(slots=True)
class PlantState:
    """The vehicle's true state after a step (NED, SI)."""

    t_s: float
    position_ned_m: FloatArray
    velocity_ned_mps: FloatArray
    accel_ned_mps2: FloatArray  # true kinematic acceleration over the last step
    quaternion_wxyz: FloatArray  # body FRD -> NED attitude
    tilt_rad: float  # angle between body z and the vertical
    landed: bool = False
    wind_ned_mps: FloatArray = field(default_factory=lambda: np.zeros(3))


class WindModel(Protocol):
    """Wind as a function of time (non-decreasing across calls) and position."""

    def sample(self, t_s: float, position_ned_m: FloatArray) -> FloatArray:
        """The wind velocity (NED, m/s, the air's motion over the ground) at ``t_s``."""
        ...


class Plant(Protocol):
    """A vehicle plus its setpoint tracking, advanced one control period at a time."""

    @property
    def state(self) -> PlantState: ...

    def step(self, target: TargetLocalNed, dt_s: float, wind: WindModel) -> PlantState:
        """Track ``target`` for ``dt_s`` seconds under ``wind``; return the new state."""
        ...
