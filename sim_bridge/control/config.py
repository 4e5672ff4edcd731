"""Gains and limits of the PX4-style multicopter cascade (pydantic, one model per loop).

Every gain is in acceleration units so that it does not depend on the airframe: the
velocity loop outputs m/s^2, the rate loop outputs rad/s^2 (the controller multiplies by
the inertia it was given to get N m). The ``[controller]`` table of an airframe file
(``configs/airframes/*.toml``) is a :class:`ControllerConfig`.
"""

from __future__ import annotations

import math

from pydantic import Field

from companion.config import StrictModel

__all__ = [
    "AttitudeGains",
    "ControllerConfig",
    "PositionGains",
    "RateGains",
    "ThrustLimits",
    "VelocityGains",
]


class PositionGains(StrictModel):
    """Position P loop (position error -> velocity setpoint) and its speed limits."""

    kp_xy_per_s: float = Field(0.95, ge=0, description="horizontal position P gain, 1/s")
    kp_z_per_s: float = Field(1.0, ge=0, description="vertical position P gain, 1/s")
    max_speed_xy_mps: float = Field(12.0, gt=0, description="horizontal speed limit, m/s")
    max_climb_mps: float = Field(4.0, gt=0, description="climb-rate limit, m/s")
    max_descent_mps: float = Field(3.0, gt=0, description="descent-rate limit, m/s")
    brake_accel_mps2: float = Field(
        4.0, gt=0, description="deceleration assumed when hold latches its stop point, m/s^2"
    )


class VelocityGains(StrictModel):
    """Velocity PID (velocity error -> acceleration setpoint), with anti-windup."""

    kp_xy_per_s: float = Field(5.0, ge=0, description="horizontal velocity P gain, 1/s")
    ki_xy_per_s2: float = Field(1.75, ge=0, description="horizontal velocity I gain, 1/s^2")
    kd_xy: float = Field(0.1, ge=0, description="horizontal velocity D gain, s/s (-)")
    kp_z_per_s: float = Field(6.0, ge=0, description="vertical velocity P gain, 1/s")
    ki_z_per_s2: float = Field(3.0, ge=0, description="vertical velocity I gain, 1/s^2")
    kd_z: float = Field(0.0, ge=0, description="vertical velocity D gain, s/s (-)")
    max_integral_xy_mps2: float = Field(
        8.0, ge=0, description="clamp on the horizontal integrator, m/s^2"
    )
    max_integral_z_mps2: float = Field(
        6.0, ge=0, description="clamp on the vertical integrator, m/s^2"
    )
    max_accel_ff_mps2: float = Field(
        20.0, gt=0, description="clamp on each acceleration feed-forward component, m/s^2"
    )


class ThrustLimits(StrictModel):
    """Collective-thrust and tilt limits applied to the acceleration setpoint."""

    max_tilt_rad: float = Field(
        math.radians(45.0),
        gt=0,
        lt=math.pi / 2,
        description="tilt limit of the thrust vector, rad (PX4 MPC_TILTMAX_AIR, 45 deg)",
    )
    min_thrust_fraction: float = Field(
        0.08, ge=0, lt=1, description="minimum collective thrust / maximum thrust, -"
    )
    max_thrust_fraction: float = Field(
        0.95, gt=0, le=1, description="maximum collective thrust / maximum thrust, -"
    )
    xy_margin_fraction: float = Field(
        0.3,
        ge=0,
        lt=1,
        description="thrust kept for horizontal control when climbing at the limit, / max, -",
    )


class AttitudeGains(StrictModel):
    """Quaternion attitude P loop (tilt first, yaw weighted) -> body-rate setpoint."""

    kp_roll_pitch_per_s: float = Field(11.0, gt=0, description="roll/pitch P gain, 1/s")
    kp_yaw_per_s: float = Field(3.0, ge=0, description="yaw P gain, 1/s")
    max_rate_roll_pitch_rps: float = Field(
        math.radians(220.0), gt=0, description="roll/pitch rate limit, rad/s"
    )
    max_rate_yaw_rps: float = Field(math.radians(200.0), gt=0, description="yaw rate limit, rad/s")


class RateGains(StrictModel):
    """Body-rate PID -> angular-acceleration demand (times inertia: torque)."""

    kp_roll_pitch_per_s: float = Field(40.0, ge=0, description="roll/pitch rate P, 1/s")
    ki_roll_pitch_per_s2: float = Field(10.0, ge=0, description="roll/pitch rate I, 1/s^2")
    kd_roll_pitch: float = Field(0.2, ge=0, description="roll/pitch rate D, s/s (-)")
    kp_yaw_per_s: float = Field(12.0, ge=0, description="yaw rate P, 1/s")
    ki_yaw_per_s2: float = Field(5.0, ge=0, description="yaw rate I, 1/s^2")
    max_integral_rad_s2: float = Field(
        30.0, ge=0, description="clamp on each rate integrator, rad/s^2"
    )


class ControllerConfig(StrictModel):
    """The whole cascade; ``outer_loop_rate_hz`` is the position/velocity loop rate."""

    outer_loop_rate_hz: float = Field(
        50.0,
        gt=0,
        description="position + velocity loop rate, Hz (attitude, rate and mixer run at the "
        "physics rate)",
    )
    position: PositionGains = Field(PositionGains(), description="position loop, 1/s, m/s")
    velocity: VelocityGains = Field(VelocityGains(), description="velocity PID, 1/s, 1/s^2")
    thrust: ThrustLimits = Field(ThrustLimits(), description="tilt (rad), thrust fractions")
    attitude: AttitudeGains = Field(AttitudeGains(), description="attitude P loop, 1/s, rad/s")
    rate: RateGains = Field(RateGains(), description="body-rate PID, 1/s, 1/s^2")
