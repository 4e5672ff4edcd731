"""Outer loops: per-axis setpoint modes, hold, limits of the thrust vector, anti-windup."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bridge.control.config import ControllerConfig
from sim_bridge.control.position import AxisMode, PositionController
from sim_bridge.plant import TargetLocalNed
from sim_bridge.vehicle.airframe import default_airframe

AF = default_airframe()
MODEL = AF.control_model()
CFG = ControllerConfig()
T_MAX = AF.max_thrust_n
G = MODEL.gravity_mps2
NAN = math.nan


def controller() -> PositionController:
    pc = PositionController(CFG, MODEL, 0.02)
    pc.set_max_thrust(T_MAX)
    return pc


def target(pos=(NAN,) * 3, vel=(NAN,) * 3, acc=(NAN,) * 3, yaw=NAN, yaw_rate=NAN, hold=False):
    return TargetLocalNed(np.array(pos), np.array(vel), np.array(acc), yaw, yaw_rate, hold)


HERE = (1.0, 2.0, -10.0)
STILL = (0.0, 0.0, 0.0)


def test_each_axis_picks_its_mode_from_its_finite_fields():
    pc = controller()
    pc.set_target(target(pos=(5.0, NAN, NAN), vel=(NAN, 1.0, NAN), acc=(NAN, NAN, 0.5)), HERE,
                  STILL, 0.0)  # fmt: skip
    assert pc.modes == (AxisMode.POSITION, AxisMode.VELOCITY, AxisMode.ACCEL)
    fx, fy, fz, _, _ = pc.update(HERE, STILL)
    vsp = pc.velocity_setpoint
    assert vsp[0] == pytest.approx(CFG.position.kp_xy_per_s * 4.0)
    assert vsp[1] == pytest.approx(1.0)
    # the acceleration-only axis: thrust for a = 0.5 m/s^2 down, nothing else
    assert fz == pytest.approx(-MODEL.mass_kg * (G - 0.5))
    assert fx > 0.0
    assert fy > 0.0
    # an axis with nothing finite (inf counts as nothing) holds where it was
    pc.set_target(target(vel=(math.inf, 0.0, 0.0)), HERE, STILL, 0.0)
    assert pc.modes[0] == AxisMode.POSITION
    pc.update((3.0, 2.0, -10.0), STILL)
    assert pc.velocity_setpoint[0] == pytest.approx(-2.0 * CFG.position.kp_xy_per_s)


def test_hold_latches_a_stop_point_ahead_and_the_yaw():
    pc = controller()
    v = (4.0, 0.0, 0.0)
    pc.set_target(target(hold=True), HERE, v, 0.7)
    stop = HERE[0] + 16.0 / (2 * CFG.position.brake_accel_mps2)
    pc.update((stop, 2.0, -10.0), v)
    assert pc.velocity_setpoint == pytest.approx((0.0, 0.0, 0.0))
    assert pc.yaw_setpoint_rad == 0.7
    # a second hold keeps the first stop point
    pc.set_target(target(hold=True), (stop, 2.0, -10.0), STILL, 0.0)
    assert pc.yaw_setpoint_rad == 0.7


def test_yaw_rate_is_integrated_and_fed_forward():
    pc = controller()
    pc.set_target(target(vel=(0, 0, 0), yaw_rate=0.5), HERE, STILL, 1.0)
    out = [pc.update(HERE, STILL) for _ in range(50)]
    assert out[-1][3] == pytest.approx(1.0 + 0.5 * 50 * 0.02)
    assert out[-1][4] == 0.5


def test_velocity_limits():
    pc = controller()
    pc.set_target(target(vel=(30.0, 40.0, -20.0)), HERE, STILL, 0.0)
    pc.update(HERE, STILL)
    vx, vy, vz = pc.velocity_setpoint
    assert math.hypot(vx, vy) == pytest.approx(CFG.position.max_speed_xy_mps)
    assert vx / vy == pytest.approx(0.75)
    assert vz == -CFG.position.max_climb_mps


extreme = st.floats(-1e300, 1e300) | st.just(NAN) | st.just(math.inf)


@settings(max_examples=300, deadline=None)
@given(
    st.tuples(extreme, extreme, extreme),
    st.tuples(extreme, extreme, extreme),
    st.tuples(extreme, extreme, extreme),
    extreme,
    extreme,
    st.booleans(),
    st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-50, 50)),
)
def test_thrust_vector_is_finite_and_within_tilt_and_thrust_limits(p, v, a, yaw, rate, hold, vel):
    pc = controller()
    for _ in range(3):
        pc.set_target(target(p, v, a, yaw, rate, hold), HERE, vel, 0.0)
        fx, fy, fz, yaw_sp, yaw_ff = pc.update(HERE, vel)
        assert all(math.isfinite(c) for c in (fx, fy, fz, yaw_sp, yaw_ff))
        up = -fz
        t = math.sqrt(fx * fx + fy * fy + fz * fz)
        assert up >= CFG.thrust.min_thrust_fraction * T_MAX * (1 - 1e-12)
        assert t <= CFG.thrust.max_thrust_fraction * T_MAX * (1 + 1e-12)
        assert math.atan2(math.hypot(fx, fy), up) <= CFG.thrust.max_tilt_rad + 1e-12
        assert all(
            abs(i) <= lim + 1e-12
            for i, lim in zip(
                pc.integrals,
                (CFG.velocity.max_integral_xy_mps2,) * 2 + (CFG.velocity.max_integral_z_mps2,),
                strict=True,
            )
        )


def test_integrator_does_not_wind_up_against_the_tilt_limit():
    vel = CFG.velocity.model_copy(update={"max_integral_xy_mps2": 100.0})
    pc = PositionController(CFG.model_copy(update={"velocity": vel}), MODEL, 0.02)
    pc.set_max_thrust(T_MAX)
    pc.set_target(target(vel=(20.0, 0.0, 0.0)), HERE, STILL, 0.0)
    for _ in range(1000):  # 20 s pinned at the tilt limit
        pc.update(HERE, STILL)
    # a plain integrator would hold ki * e * t = 1.75 * 12 * 20 = 420 m/s^2; back-calculation
    # stops it at the acceleration the limited thrust vector gives, g tan(45 deg)
    assert pc.integrals[0] == pytest.approx(G * math.tan(CFG.thrust.max_tilt_rad), rel=1e-3)
