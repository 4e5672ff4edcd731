"""Limits (eq 3, eq 4, tilt, speed) and the cylindrical geofence."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.config import validate_model
from companion.errors import ConfigError
from companion.planner.limits import (
    GRAVITY_MPS2,
    Fence,
    GeofenceConfig,
    Limits,
    LimitsConfig,
    fence_limit_velocity,
    limit_accel,
    limit_velocity,
    setpoint_violations,
)

G = GRAVITY_MPS2
CFG = LimitsConfig(
    max_speed_horizontal_mps=6.0,
    max_speed_up_mps=2.5,
    max_speed_down_mps=1.5,
    max_accel_lateral_mps2=4.0,
    max_accel_up_mps2=3.0,
    max_accel_down_mps2=3.0,
    max_tilt_deg=35.0,
    mass_kg=1.5,
    thrust_coefficient_n_per_v=2.0,
    max_voltage_v=16.8,
    thrust_margin=0.8,
)
LIM = Limits.of(CFG)
FENCE_CFG = GeofenceConfig(
    center_ne_m=(0.0, 0.0), radius_m=50.0, min_altitude_m=3.0, max_altitude_m=45.0, margin_m=1.5
)
FENCE = Fence.of(FENCE_CFG, LIM)


def test_eq3_thrust_bound_as_specific_force():
    # 0.8 * 2.0 N/V * 16.8 V / 1.5 kg = 17.92 m/s^2
    assert CFG.max_specific_thrust_mps2 == pytest.approx(17.92)
    assert CFG.effective_accel_up_mps2 == pytest.approx(3.0)  # the configured cap is lower
    weak = CFG.model_copy(update={"max_voltage_v": 11.1, "thrust_margin": 0.75})
    # 0.75 * 2 * 11.1 / 1.5 = 11.1 m/s^2: only 1.29 m/s^2 of climb acceleration left
    assert weak.effective_accel_up_mps2 == pytest.approx(11.1 - G)


def test_limits_that_cannot_hover_are_rejected_naming_the_rule():
    with pytest.raises(ConfigError, match=r"must exceed 1\.05 g"):
        validate_model(
            LimitsConfig, {"thrust_coefficient_n_per_v": 0.5, "max_voltage_v": 12.0}, "test"
        )


def test_lateral_accel_eq4_is_scaled_keeping_direction():
    ax, ay, az = limit_accel(6.0, 8.0, 0.0, LIM)  # 10 m/s^2 -> 4
    assert math.hypot(ax, ay) == pytest.approx(4.0)
    assert ay / ax == pytest.approx(8.0 / 6.0)
    assert az == 0.0


def test_tilt_limit_binds_when_descending():
    # descending at 3 m/s^2: vertical specific thrust g - 3 = 6.80665; tan 35 deg = 0.7002
    # -> lateral cap 4.766, above eq 4's 4: eq 4 binds. With a 20 deg tilt limit it is tilt.
    lim = Limits.of(CFG.model_copy(update={"max_tilt_deg": 20.0}))
    ax, _, az = limit_accel(10.0, 0.0, 3.0, lim)
    assert az == 3.0
    assert ax == pytest.approx((G - 3.0) * math.tan(math.radians(20.0)))


def test_thrust_limit_binds_when_climbing_hard():
    # f_max 11.5: climbing at 1.5 m/s^2 needs 11.30665 vertical, leaving
    # sqrt(11.5^2 - 11.30665^2) = 2.1 m/s^2 laterally
    lim = Limits.of(
        CFG.model_copy(update={"max_voltage_v": 11.5 * 1.5 / 1.6, "max_accel_up_mps2": 5.0})
    )
    assert lim.f_max == pytest.approx(11.5)
    assert lim.accel_up == pytest.approx(11.5 - G)
    ax, _, az = limit_accel(3.0, 0.0, -1.5, lim)
    assert az == -1.5
    assert ax == pytest.approx(math.sqrt(11.5**2 - (G + 1.5) ** 2))


def test_vertical_accel_clamped_both_ways():
    assert limit_accel(0.0, 0.0, -20.0, LIM)[2] == -3.0
    assert limit_accel(0.0, 0.0, 20.0, LIM)[2] == 3.0


def test_speed_limits():
    assert limit_velocity(6.0, 8.0, -5.0, LIM) == pytest.approx((3.6, 4.8, -2.5))
    assert limit_velocity(0.0, 0.0, 4.0, LIM)[2] == 1.5


any_float = st.floats(allow_nan=True, allow_infinity=True)


@given(any_float, any_float, any_float, any_float, any_float, any_float)
def test_every_limit_holds_for_any_input(vx, vy, vz, ax, ay, az):
    v = limit_velocity(vx, vy, vz, LIM)
    a = limit_accel(ax, ay, az, LIM)
    assert setpoint_violations(v, a, LIM) == []


def test_violations_are_named():
    assert setpoint_violations((7.0, 0.0, 0.0), (0.0, 0.0, 0.0), LIM) == ["speed_horizontal"]
    assert "tilt" in setpoint_violations((0.0, 0.0, 0.0), (7.0, 0.0, 0.0), LIM)
    assert setpoint_violations((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0), LIM) == ["non_finite"]


def test_fence_outward_speed_is_what_can_still_be_braked():
    # 4.5 m from the wall's margin (radius_in 48.5, r = 44): braking at half the lateral
    # limit (2 m/s^2), v_out <= sqrt(2 * 2 * 4.5) = 4.24
    c = fence_limit_velocity(44.0, 0.0, -20.0, 6.0, 0.0, 0.0, FENCE)
    assert c.vx == pytest.approx(math.sqrt(2 * 0.5 * 4.0 * 4.5))
    assert c.vy == 0.0
    assert c.radial_normal == pytest.approx((1.0, 0.0))


def test_fence_tangential_speed_must_also_stop_inside():
    # at r = 47 moving tangentially at 5 m/s: braking at 2 m/s^2 takes 6.25 m, which would
    # end at r = sqrt(47^2 + 6.25^2) = 47.41 < 48.5: allowed. At 8 m/s (16 m) it would not.
    ok = fence_limit_velocity(47.0, 0.0, -20.0, 0.0, 5.0, 0.0, FENCE)
    assert (ok.vx, ok.vy, ok.clipped) == (0.0, 5.0, False)
    c = fence_limit_velocity(47.0, 0.0, -20.0, 0.0, 8.0, 0.0, FENCE)
    k = math.sqrt(48.5**2 - 47.0**2)  # longest tangential stop that stays inside
    assert c.vy == pytest.approx(math.sqrt(2 * 2.0 * k))
    assert math.hypot(47.0, c.vy**2 / 4.0) == pytest.approx(48.5)
    # inward motion is never clipped
    assert fence_limit_velocity(44.0, 0.0, -20.0, -6.0, 0.0, 0.0, FENCE).clipped is False


def test_fence_beyond_margin_asks_to_come_back():
    c = fence_limit_velocity(49.5, 0.0, -20.0, 0.0, 0.0, 0.0, FENCE)  # 1 m past margin
    assert c.vx == pytest.approx(-1.0)
    top = fence_limit_velocity(0.0, 0.0, -44.0, 0.0, 0.0, 0.0, FENCE)  # above 43.5
    assert top.vz == pytest.approx(0.5)
    assert top.top
    bot = fence_limit_velocity(0.0, 0.0, -4.0, 0.0, 0.0, 0.0, FENCE)  # below 4.5
    assert bot.vz == pytest.approx(-0.5)
    assert bot.bottom


inside = st.tuples(st.floats(-35, 35), st.floats(-35, 35), st.floats(-43.0, -5.0))
vel = st.tuples(st.floats(-6, 6), st.floats(-6, 6), st.floats(-2.5, 1.5))


@given(inside, vel, st.lists(vel, min_size=1, max_size=30))
def test_a_vehicle_following_the_setpoints_never_leaves_the_fence(
    p0: tuple[float, float, float],
    v0: tuple[float, float, float],
    wishes: list[tuple[float, float, float]],
) -> None:
    """Kinematic vehicle that tracks each clipped velocity within the acceleration limits.

    The fence plans its braking with half the lateral limit; the vehicle has the whole
    limit (as the autopilot does), the other half covering the tangential motion.
    """
    px, py, pz = p0
    vx, vy, vz = fence_limit_velocity(px, py, pz, *v0, FENCE)[:3]
    dt = 0.02
    for wish in wishes:
        for _ in range(50):
            c = fence_limit_velocity(px, py, pz, *limit_velocity(*wish, LIM), FENCE)
            sx, sy, sz = limit_velocity(c.vx, c.vy, c.vz, LIM)
            # track with the braking accelerations the fence planned with
            ax, ay = (sx - vx) / dt, (sy - vy) / dt
            h = math.hypot(ax, ay)
            if h > LIM.accel_lat:
                ax, ay = ax * LIM.accel_lat / h, ay * LIM.accel_lat / h
            az = max(-LIM.accel_up, min(LIM.accel_down, (sz - vz) / dt))
            vx, vy, vz = vx + ax * dt, vy + ay * dt, vz + az * dt
            px, py, pz = px + vx * dt, py + vy * dt, pz + vz * dt
            assert FENCE_CFG.contains(px, py, pz), (px, py, pz)
