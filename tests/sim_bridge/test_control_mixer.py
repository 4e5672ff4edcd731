"""Quad-X mixer: exact inverse when feasible; attitude first, then thrust, then yaw."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bridge.control.mixer import QuadXMixer
from sim_bridge.vehicle.airframe import default_airframe

MODEL = default_airframe().control_model()
KF = MODEL.thrust_coefficient_n_per_radps2
F_MAX = KF * 1209.6**2  # N per rotor at 16.8 V


def mixer(f_min: float = 0.0, f_max: float = F_MAX) -> QuadXMixer:
    m = QuadXMixer(MODEL)
    m.set_rotor_limits(f_min, f_max)
    return m


def test_geometry_is_px4_quad_x():
    m = mixer()
    d = 0.225 / math.sqrt(2)
    c = MODEL.torque_to_thrust_m
    # rotor 1 (front right, CCW): rolls left (-x), pitches up (+y), yaws right (+z)
    t, tx, ty, tz = m.forward(1.0, 0.0, 0.0, 0.0)
    assert (t, tx, ty, tz) == pytest.approx((1.0, -d, d, c))
    # rotor 3 (front left, CW): rolls right, pitches up, yaws left
    assert m.forward(0.0, 0.0, 1.0, 0.0) == pytest.approx((1.0, d, d, -c))


def test_hover_splits_the_weight_evenly():
    m = mixer()
    w = MODEL.mass_kg * MODEL.gravity_mps2
    f = m.mix_thrusts(w, 0.0, 0.0, 0.0)
    assert f == pytest.approx((w / 4,) * 4)
    speeds = m.mix(w, 0.0, 0.0, 0.0)
    assert speeds == pytest.approx((math.sqrt(w / 4 / KF),) * 4)
    assert not m.saturated_roll_pitch
    assert not m.saturated_yaw


torque = st.floats(-50.0, 50.0)


@settings(max_examples=300, deadline=None)
@given(st.floats(0.0, 4 * F_MAX), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-0.1, 0.1))
def test_feasible_demands_are_met_exactly(t, tx, ty, tz):
    m = mixer()
    # the exact allocation, from the geometry's 4x4 matrix
    a = np.array([m.forward(*row) for row in np.eye(4)]).T
    exact = np.linalg.solve(a, [t, tx, ty, tz])
    f = m.mix_thrusts(t, tx, ty, tz)
    if np.all((exact >= 0.0) & (exact <= F_MAX)):
        assert f == pytest.approx(tuple(exact), abs=1e-9)
        assert not m.saturated_roll_pitch
        assert not m.saturated_yaw
    elif np.any((exact < -1e-6) | (exact > F_MAX + 1e-6)):
        assert f != pytest.approx(tuple(exact), abs=1e-9)


@settings(max_examples=400, deadline=None)
@given(
    st.floats(-1e9, 1e9),
    st.floats(-1e9, 1e9),
    st.floats(-1e9, 1e9),
    st.floats(-1e9, 1e9),
    st.floats(0.0, 2.0),
)
def test_outputs_stay_within_the_rotor_limits(t, tx, ty, tz, f_min):
    m = mixer(f_min, F_MAX)
    f = m.mix_thrusts(t, tx, ty, tz)
    assert all(f_min <= x <= F_MAX for x in f)
    w = m.mix(t, tx, ty, tz)
    assert all(math.sqrt(f_min / KF) - 1e-9 <= x <= math.sqrt(F_MAX / KF) + 1e-9 for x in w)


@settings(max_examples=300, deadline=None)
@given(st.floats(0.0, 4 * F_MAX), st.floats(-20.0, 20.0), st.floats(-20.0, 20.0), torque)
def test_roll_pitch_keep_their_direction_and_come_first(t, tx, ty, tz):
    m = mixer()
    f = m.mix_thrusts(t, tx, ty, tz)
    _, ax, ay, _ = m.forward(*f)
    if m.saturated_roll_pitch:
        # scaled down, same direction
        assert ax * ty == pytest.approx(ay * tx, abs=1e-6 * (1 + abs(tx * ty)))
        assert abs(ax) <= abs(tx) + 1e-9
        assert abs(ay) <= abs(ty) + 1e-9
    else:
        # roll and pitch exact, whatever yaw and collective had to give
        assert (ax, ay) == pytest.approx((tx, ty), abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-10.0, 50.0),
    st.floats(-20.0, 20.0),
    st.floats(-20.0, 20.0),
    torque,
    st.tuples(*(st.floats(-1.0, 1.0),) * 4),
)
def test_the_mix_is_continuous_in_the_demand(t, tx, ty, tz, dirn):
    # no jump where saturation begins: a small change in demand moves the rotors little
    m = mixer()
    f = np.array(m.mix_thrusts(t, tx, ty, tz))
    eps = 1e-6
    g = np.array(m.mix_thrusts(t + eps * dirn[0], tx + eps * dirn[1], ty + eps * dirn[2],
                               tz + eps * dirn[3]))  # fmt: skip
    assert np.abs(g - f).max() <= 1e-6 * 200.0


def test_yaw_is_never_injected():
    m = mixer()
    for t in (0.0, 2.0, 30.0, 40.0):
        for tx, ty in ((3.0, 0.0), (0.0, -3.0), (1.0, 1.0)):
            _, _, _, tz = m.forward(*m.mix_thrusts(t, tx, ty, 0.0))
            assert tz == pytest.approx(0.0, abs=1e-12)
            _, _, _, tz = m.forward(*m.mix_thrusts(t, tx, ty, 0.2))
            assert -1e-12 <= tz <= 0.2 + 1e-12


def test_thrust_gives_way_to_attitude_and_yaw_to_both():
    m = mixer()
    d = 0.225 / math.sqrt(2)
    # full collective plus a roll demand: thrust drops so the roll fits
    t, tx, _, _ = m.forward(*m.mix_thrusts(4 * F_MAX, 0.5, 0.0, 0.0))
    assert tx == pytest.approx(0.5)
    assert t == pytest.approx(4 * F_MAX - 4 * 0.5 / (4 * d))
    assert not m.saturated_roll_pitch
    # a huge yaw demand at hover: yaw is clipped, thrust and roll untouched
    w = MODEL.mass_kg * MODEL.gravity_mps2
    t, tx, ty, tz = m.forward(*m.mix_thrusts(w, 0.2, 0.0, 10.0))
    assert m.saturated_yaw
    assert (t, tx, ty) == pytest.approx((w, 0.2, 0.0))
    assert 0.0 < tz < 10.0
    with pytest.raises(ValueError):
        m.set_rotor_limits(2.0, 1.0)
