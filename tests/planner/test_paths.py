"""Nominal paths: positions, velocities (as derivatives), ends."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.planner.paths import (
    HelixPathConfig,
    LawnmowerPathConfig,
    WaypointPath,
    WaypointPathConfig,
)


def test_waypoints_constant_speed_and_end_hold():
    path = WaypointPathConfig(points_ned_m=[(0, 0, -5), (10, 0, -5), (10, 5, -5)], speed_mps=2.0)
    p = path.build()
    assert p.duration_s == pytest.approx(7.5)
    pos, vel, acc = p.sample(2.5)
    assert pos == pytest.approx((5.0, 0.0, -5.0))
    assert vel == pytest.approx((2.0, 0.0, 0.0))
    assert acc == (0.0, 0.0, 0.0)
    pos, vel, _ = p.sample(6.0)  # 12 m along: 2 m up the second leg
    assert pos == pytest.approx((10.0, 2.0, -5.0))
    assert vel == pytest.approx((0.0, 2.0, 0.0))
    assert p.sample(100.0) == ((10.0, 5.0, -5.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert p.sample(-1.0)[0] == pytest.approx((0.0, 0.0, -5.0))


def test_waypoints_reject_degenerate_input():
    with pytest.raises(ValueError, match="at least two"):
        WaypointPath([(0.0, 0.0, 0.0)], 1.0)
    with pytest.raises(ValueError, match="coincide"):
        WaypointPath([(1.0, 1.0, 1.0), (1.0, 1.0, 1.0)], 1.0)


def test_waypoints_tolerate_repeated_points():
    p = WaypointPath([(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (4.0, 0.0, 0.0)], 1.0)
    assert p.sample(1.0)[0] == pytest.approx((1.0, 0.0, 0.0))


def test_helix_radius_speed_and_climb():
    cfg = HelixPathConfig(
        center_ne_m=(1.0, 2.0),
        radius_m=30.0,
        speed_mps=3.0,
        start_altitude_m=15.0,
        end_altitude_m=25.0,
        duration_s=100.0,
    )
    p = cfg.build()
    for tau in (0.0, 13.0, 57.5, 99.0):
        pos, vel, acc = p.sample(tau)
        assert math.hypot(pos[0] - 1.0, pos[1] - 2.0) == pytest.approx(30.0)
        assert -pos[2] == pytest.approx(15.0 + 0.1 * tau)
        assert math.hypot(vel[0], vel[1]) == pytest.approx(3.0)
        assert vel[2] == pytest.approx(-0.1)
        assert math.hypot(acc[0], acc[1]) == pytest.approx(9.0 / 30.0)  # v^2 / r
    assert p.sample(150.0)[1] == (0.0, 0.0, 0.0)


@given(st.floats(0.5, 90.0), st.booleans())
def test_helix_velocity_and_acceleration_are_derivatives(tau, cw):
    p = HelixPathConfig(
        radius_m=12.0,
        speed_mps=4.0,
        start_altitude_m=10.0,
        end_altitude_m=30.0,
        duration_s=100.0,
        clockwise=cw,
        start_angle_deg=33.0,
    ).build()
    h = 1e-5
    (p1, v1, _), (p2, v2, _) = p.sample(tau - h), p.sample(tau + h)
    _, vel, acc = p.sample(tau)
    np.testing.assert_allclose((np.subtract(p2, p1)) / (2 * h), vel, atol=1e-5)
    np.testing.assert_allclose((np.subtract(v2, v1)) / (2 * h), acc, atol=1e-4)


def test_lawnmower_passes_and_spacing():
    cfg = LawnmowerPathConfig(
        origin_ne_m=(-30, -30),
        length_m=60,
        width_m=60,
        spacing_m=12,
        altitude_m=8,
        speed_mps=2.5,
    )
    pts = cfg.waypoints()
    assert len(pts) == 12  # 6 passes, 2 points each
    assert pts[0] == pytest.approx((-30, -30, -8))
    assert pts[1] == pytest.approx((30, -30, -8))
    assert pts[2] == pytest.approx((30, -18, -8))  # next pass 12 m across, reversed
    assert pts[-1] == pytest.approx((-30, 30, -8))
    p = cfg.build()
    assert p.duration_s == pytest.approx((6 * 60 + 5 * 12) / 2.5)
