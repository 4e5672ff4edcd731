"""Attitude setpoint from a thrust vector, the quaternion P loop and the rate PID."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bridge.control.attitude import (
    AttitudeController,
    attitude_from_thrust,
    rotation_to_quaternion,
)
from sim_bridge.control.config import AttitudeGains, RateGains
from sim_bridge.control.rate import RateController
from sim_bridge.vehicle.airframe import default_airframe

MODEL = default_airframe().control_model()


def rot(q):
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_euler(roll, pitch, yaw):
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


unit = st.floats(-1.0, 1.0)


@settings(max_examples=300, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-50, -0.1), st.floats(-7.0, 7.0))
def test_thrust_vector_sets_body_z_and_yaw_sets_heading(fx, fy, fz, yaw):
    q = attitude_from_thrust(fx, fy, fz, yaw)
    assert math.fsum(c * c for c in q) == pytest.approx(1.0)
    r = rot(q)
    f = np.array([fx, fy, fz])
    # thrust along body -z
    assert r[:, 2] == pytest.approx(-f / np.linalg.norm(f), abs=1e-9)
    # body x lies in the vertical plane of the heading, pointing forward
    heading = np.array([math.cos(yaw), math.sin(yaw)])
    bx = r[:2, 0]
    if np.linalg.norm(bx) > 1e-3:
        assert heading[0] * bx[1] - heading[1] * bx[0] == pytest.approx(0.0, abs=1e-9)
        assert heading @ bx > 0


def test_level_thrust_is_the_identity_and_a_tilted_one_rolls():
    assert attitude_from_thrust(0.0, 0.0, -10.0, 0.0) == pytest.approx((1, 0, 0, 0))
    # thrust leaning east (+y) is a right roll (positive about body x)
    q = attitude_from_thrust(0.0, 10.0 * math.tan(0.3), -10.0, 0.0)
    assert q == pytest.approx(quat_from_euler(0.3, 0.0, 0.0), abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.floats(-3, 3), st.floats(-1.5, 1.5), st.floats(-3, 3))
def test_rotation_to_quaternion_round_trips(roll, pitch, yaw):
    q = quat_from_euler(roll, pitch, yaw)
    q2 = rotation_to_quaternion(*rot(q).ravel())
    sign = 1.0 if q[0] >= 0 else -1.0
    assert q2 == pytest.approx(tuple(sign * c for c in q), abs=1e-9)


GAINS = AttitudeGains()


def test_small_errors_give_proportional_rates_tilt_and_yaw_separately():
    ctl = AttitudeController(GAINS)
    ctl.set_setpoint(quat_from_euler(0.01, 0.0, 0.0), 0.0)
    p, q, r = ctl.update(1.0, 0.0, 0.0, 0.0)
    assert p == pytest.approx(GAINS.kp_roll_pitch_per_s * 0.01, rel=1e-4)
    assert abs(q) < 1e-9
    assert abs(r) < 1e-9
    ctl.set_setpoint(quat_from_euler(0.0, 0.0, 0.02), 0.0)
    p, q, r = ctl.update(1.0, 0.0, 0.0, 0.0)
    assert r == pytest.approx(GAINS.kp_yaw_per_s * 0.02, rel=1e-3)
    assert abs(p) < 1e-12
    assert abs(q) < 1e-12
    ctl.set_setpoint((1.0, 0.0, 0.0, 0.0), 0.5)  # yaw-rate feed-forward, level
    assert ctl.update(1.0, 0.0, 0.0, 0.0) == pytest.approx((0.0, 0.0, 0.5))


def test_tilt_is_corrected_before_yaw():
    # 0.2 rad of tilt error and 2 rad of yaw error at once: the tilt rate is the whole
    # tilt error times kp (2 kp sin(0.1)), as if there were no yaw error; yaw gets the rest
    kp = GAINS.kp_roll_pitch_per_s
    ctl = AttitudeController(GAINS)
    ctl.set_setpoint(quat_from_euler(0.2, 0.0, 2.0), 0.0)
    p, q, r = ctl.update(1.0, 0.0, 0.0, 0.0)
    assert math.hypot(p, q) == pytest.approx(2 * kp * math.sin(0.1), rel=1e-9)
    w = GAINS.kp_yaw_per_s / kp
    assert r == pytest.approx(
        min(2 * kp * math.cos(0.1) * math.sin(w * 1.0), GAINS.max_rate_yaw_rps), rel=1e-9
    )


@settings(max_examples=300, deadline=None)
@given(st.tuples(unit, unit, unit, unit), st.tuples(unit, unit, unit, unit), st.floats(-1e6, 1e6))
def test_rate_setpoints_are_finite_and_limited(q, qd, ff):
    nq = math.sqrt(sum(c * c for c in q))
    nd = math.sqrt(sum(c * c for c in qd))
    if nq < 1e-3 or nd < 1e-3:
        return
    ctl = AttitudeController(GAINS)
    ctl.set_setpoint(tuple(c / nd for c in qd), ff)
    rates = ctl.update(*(c / nq for c in q))
    assert all(math.isfinite(x) for x in rates)
    assert abs(rates[0]) <= GAINS.max_rate_roll_pitch_rps
    assert abs(rates[1]) <= GAINS.max_rate_roll_pitch_rps
    assert abs(rates[2]) <= GAINS.max_rate_yaw_rps


def test_rate_pid_scales_by_inertia_and_freezes_its_integrator_when_saturated():
    g = RateGains()
    rc = RateController(g, MODEL, 0.004)
    tx, ty, tz = rc.update(1.0, 0.0, -1.0, 0.0, 0.0, 0.0, False, False)
    ixx, _, izz = MODEL.inertia_kgm2
    assert tx == pytest.approx(ixx * g.kp_roll_pitch_per_s)
    assert ty == 0.0
    assert tz == pytest.approx(-izz * g.kp_yaw_per_s)
    assert rc.integrals[0] == pytest.approx(g.ki_roll_pitch_per_s2 * 0.004)
    before = rc.integrals
    rc.update(1.0, 0.0, -1.0, 0.0, 0.0, 0.0, True, True)
    assert rc.integrals == before
    for _ in range(10_000):
        rc.update(1.0, 1.0, 1.0, 0.0, 0.0, 0.0, False, False)
    assert max(abs(i) for i in rc.integrals) <= g.max_integral_rad_s2
