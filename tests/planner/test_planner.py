"""The FPID-APFM step: safety invariants as properties, the control law, damping, gains."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.fuzzy import compile_fis, load_fuzzy_config
from companion.planner.limits import (
    Fence,
    GeofenceConfig,
    Limits,
    LimitsConfig,
    setpoint_violations,
)
from companion.planner.paths import HelixPathConfig, WaypointPath
from companion.planner.planner import FixedGains, Planner, PlannerConfig
from companion.planner.types import ObstacleSet, SetpointMode, VehicleState, vec3

LIMITS = LimitsConfig()
FENCE = GeofenceConfig(radius_m=50.0, min_altitude_m=3.0, max_altitude_m=45.0, margin_m=1.5)
FIS = compile_fis(load_fuzzy_config())
HELIX = HelixPathConfig(
    radius_m=30.0, speed_mps=3.0, start_altitude_m=15.0, end_altitude_m=25.0, duration_s=300.0
).build()


def fpid(path=HELIX, **cfg) -> Planner:
    return Planner(PlannerConfig(**cfg), LIMITS, FENCE, path, FIS)


def classic(path=HELIX, **cfg) -> Planner:
    return Planner(PlannerConfig(kind="classic", **cfg), LIMITS, FENCE, path)


def outward_allowed(p, fence: Fence):
    """The fence's promise, recomputed independently: (radial, up, down) allowed speeds."""
    r = math.hypot(p[0] - fence.cx, p[1] - fence.cy)

    def allowed(dist, a):
        return math.sqrt(2 * a * dist) if dist > 0 else fence.return_gain * dist

    return (
        allowed(fence.radius_in - r, fence.a_brake_h),
        allowed(fence.alt_top + p[2], fence.a_brake_top),
        allowed(-p[2] - fence.alt_bottom, fence.a_brake_bottom),
    )


coord = st.floats(-60, 60, allow_nan=False)
speed = st.floats(-15, 15, allow_nan=False)


@st.composite
def worlds(draw):
    n = draw(st.integers(0, 30))
    c = draw(st.lists(st.tuples(coord, coord, st.floats(-50, 0)), min_size=n, max_size=n))
    r = draw(st.lists(st.floats(0.1, 4.0), min_size=n, max_size=n))
    v = draw(st.lists(st.tuples(speed, speed, speed), min_size=n, max_size=n))
    h = draw(st.lists(st.sampled_from([0.0, 5.0, 20.0]), min_size=n, max_size=n))
    return ObstacleSet.from_lists([f"o{i}" for i in range(n)], c, r, v, h)


@given(
    st.sampled_from(["fpid", "classic"]),
    st.lists(
        st.tuples(st.tuples(coord, coord, st.floats(-55, 0)), st.tuples(speed, speed, speed)),
        min_size=1,
        max_size=12,
    ),
    worlds(),
    st.floats(0.0, 400.0),
)
def test_every_setpoint_is_finite_within_limits_and_the_fence(kind, states, obstacles, t0):
    pl = fpid() if kind == "fpid" else classic()
    lim = Limits.of(LIMITS)
    fence = Fence.of(FENCE, lim)
    for k, (p, v) in enumerate(states):
        sp = pl.step(VehicleState(t0 + 0.02 * k, np.array(p), np.array(v)), obstacles)
        vel = tuple(sp.velocity_ned_mps.tolist())
        acc = tuple(sp.accel_ned_mps2.tolist())
        assert all(math.isfinite(x) for x in vel + acc)
        assert setpoint_violations(vel, acc, lim) == []
        radial, up, down = outward_allowed(p, fence)
        r = math.hypot(p[0], p[1])
        if r > 1e-6:
            v_out = (vel[0] * p[0] + vel[1] * p[1]) / r
            # clipped to the braking envelope, or (after the speed limit) still inward
            assert v_out <= max(radial, 0.0) + 1e-9 or v_out <= 1e-9
        assert -vel[2] <= max(up, 0.0) + 1e-9
        assert vel[2] <= max(down, 0.0) + 1e-9


@given(
    st.tuples(
        st.sampled_from([math.nan, math.inf, -math.inf, 1.0]),
        st.sampled_from([math.nan, 2.0]),
        st.sampled_from([-10.0, math.inf]),
    )
)
def test_non_finite_inputs_brake_and_hold(p):
    if all(math.isfinite(x) for x in p):
        return
    sp = fpid().step(VehicleState(1.0, np.array(p), vec3(1, 1, 0)), ObstacleSet.empty())
    assert sp.mode is SetpointMode.BRAKE_HOLD
    assert sp.velocity_ned_mps.tolist() == [0.0, 0.0, 0.0]
    assert sp.accel_ned_mps2.tolist() == [0.0, 0.0, 0.0]


def test_brake_is_zero_and_tracking_resumes_from_the_measured_velocity():
    pl = fpid()
    p0 = np.array(HELIX.sample(0.0)[0])
    pl.step(VehicleState(0.0, p0, vec3(0, 3, 0)), ObstacleSet.empty())
    b = pl.brake(0.02)
    assert b.mode is SetpointMode.BRAKE_HOLD
    assert not b.velocity_ned_mps.any()
    sp = pl.step(VehicleState(0.04, p0, vec3(0.5, 0.0, 0.0)), ObstacleSet.empty())
    # re-anchored on the measured 0.5 m/s, not on the 3 m/s before the brake
    assert abs(sp.velocity_ned_mps[0] - 0.5) < 0.2


def test_control_law_by_hand_when_no_limit_binds():
    # stationary reference (end of a waypoint path): v_d = a_d = 0
    path = WaypointPath([(0.0, 0.0, -20.0), (1.0, 0.0, -20.0)], 1.0)
    g = FixedGains(k_a=0.5, k_b=5.0, zeta=0.9)
    pl = classic(path, classic_gains=g)
    pl._s.tau = path.duration_s  # at the end: reference holds (1, 0, -20)
    state = VehicleState(0.0, vec3(0.0, 0.5, -20.0), vec3(0.2, 0.0, 0.0))
    sp = pl.step(state, ObstacleSet.empty())
    c = 2 * 0.9 * math.sqrt(0.5)
    expected = np.array([0.5 * 1.0 - c * 0.2, 0.5 * -0.5, 0.0])
    np.testing.assert_allclose(sp.accel_ned_mps2, expected, atol=1e-12)
    # first tick integrates from the measured velocity over one nominal period
    np.testing.assert_allclose(
        sp.velocity_ned_mps, np.array([0.2, 0.0, 0.0]) + expected * 0.02, atol=1e-12
    )


def fly_1d(zeta: float, k_a: float = 0.5, seconds: float = 40.0) -> np.ndarray:
    """An ideal vehicle (velocity = setpoint) released 5 m from a fixed reference."""
    path = WaypointPath([(0.0, 0.0, -20.0), (1.0, 0.0, -20.0)], 1.0)
    pl = classic(path, classic_gains=FixedGains(k_a=k_a, k_b=1.0, zeta=zeta), leash_mps=50.0)
    pl._s.tau = path.duration_s
    p = np.array([-4.0, 0.0, -20.0])
    v = np.zeros(3)
    xs = []
    for k in range(int(seconds * 50)):
        sp = pl.step(VehicleState(k * 0.02, p, v), ObstacleSet.empty())
        v = sp.velocity_ned_mps
        p = p + v * 0.02
        xs.append(p[0] - 1.0)
    return np.array(xs)


def settle_time(err: np.ndarray, band: float = 0.05) -> float:
    outside = np.nonzero(np.abs(err) > band)[0]
    return (outside[-1] + 1) * 0.02 if outside.size else 0.0


def test_higher_zeta_is_more_damped_and_slower():
    """Paper section 4.3: higher damping, less oscillation; too high, slow convergence."""
    under, crit, over = fly_1d(0.3), fly_1d(1.0), fly_1d(3.0)
    overshoot = [max(0.0, float(x.max())) for x in (under, crit, over)]
    assert overshoot[0] > 0.5  # zeta 0.3 overshoots a 5 m step by metres
    assert overshoot[1] < 0.1 * overshoot[0]
    assert overshoot[2] <= overshoot[1] + 1e-9
    assert settle_time(over) > settle_time(crit)  # overdamped converges slowly


def test_reference_waits_for_a_vehicle_held_back():
    pl = fpid()
    p = np.array(HELIX.sample(0.0)[0])
    for k in range(500):  # vehicle stuck at the start for 10 s
        pl.step(VehicleState(k * 0.02, p, np.zeros(3)), ObstacleSet.empty())
    # the reference stopped once it was max_lead_m (10 m) ahead: 10/3 s of path time, + lead
    assert pl.path_time_s < 5.0
    assert pl.diagnostics.e_m <= pl.config.reference.max_lead_m + 0.1


def test_fpid_gains_follow_the_fuzzy_system_and_stay_in_range():
    pl = fpid()
    ranges = FIS.ranges
    rng = np.random.default_rng(1)
    for k in range(300):
        p = np.array(HELIX.sample(k * 0.02)[0]) + rng.normal(0, 3, 3)
        pl.step(VehicleState(k * 0.02, p, rng.normal(0, 2, 3)), ObstacleSet.empty())
        d = pl.diagnostics
        exp = FIS.evaluate(d.e_norm, d.de_norm)
        assert (d.k_a, d.k_b, d.zeta) == pytest.approx(tuple(exp))
        for val, (lo, hi) in zip((d.k_a, d.k_b, d.zeta), ranges, strict=True):
            assert lo - 1e-12 <= val <= hi + 1e-12


def test_classic_baseline_has_fixed_gains_and_ignores_obstacle_velocity():
    pl = classic()
    p = np.array(HELIX.sample(0.0)[0])
    still = ObstacleSet.from_lists(["b"], [tuple(p + np.array([4.0, 0, 0]))], [0.5])
    flying = ObstacleSet.from_lists(
        ["b"], [tuple(p + np.array([4.0, 0, 0]))], [0.5], [(-5.0, 0, 0)]
    )
    a1 = pl.step(VehicleState(0.0, p, np.zeros(3)), still).accel_ned_mps2
    pl.reset()
    a2 = pl.step(VehicleState(0.0, p, np.zeros(3)), flying).accel_ned_mps2
    np.testing.assert_allclose(a1, a2)
    g = pl.config.classic_gains
    assert (pl.diagnostics.k_a, pl.diagnostics.k_b, pl.diagnostics.zeta) == (g.k_a, g.k_b, g.zeta)
    f = fpid()
    f.step(VehicleState(0.0, p, np.zeros(3)), still)
    b1 = f.step(VehicleState(0.02, p, np.zeros(3)), still).accel_ned_mps2
    f.reset()
    f.step(VehicleState(0.0, p, np.zeros(3)), flying)
    b2 = f.step(VehicleState(0.02, p, np.zeros(3)), flying).accel_ned_mps2
    assert b2[0] < b1[0]  # FPID brakes harder for the bird flying at it


def test_fpid_needs_a_fuzzy_system():
    with pytest.raises(ValueError, match="fuzzy"):
        Planner(PlannerConfig(), LIMITS, FENCE, HELIX, None)


def test_duplicate_timestamps_do_not_jump():
    pl = fpid()
    p = np.array(HELIX.sample(0.0)[0])
    a = pl.step(VehicleState(1.0, p, np.zeros(3)), ObstacleSet.empty())
    b = pl.step(VehicleState(1.0, p, np.zeros(3)), ObstacleSet.empty())
    assert np.linalg.norm(b.velocity_ned_mps - a.velocity_ned_mps) < 1e-3


@pytest.mark.parametrize("kind", ["fpid", "classic"])
def test_closed_loop_vehicle_stays_inside_the_fence_against_wind(kind):
    """A reference outside the wall, 10 m/s of wind blowing out: the fence still holds."""
    from sim_bridge.plant import TargetLocalNed
    from sim_bridge.vehicle.pointmass import PointMassConfig, PointMassPlant
    from sim_bridge.wind import MeanVariationWind, WindConfig

    outside = WaypointPath([(40.0, 0.0, -20.0), (70.0, 0.0, -50.0)], 4.0)
    pl = (fpid if kind == "fpid" else classic)(outside)
    plant = PointMassPlant(PointMassConfig(), (40.0, 0.0, -20.0), (5.0, 2.0, -1.0))
    wind = MeanVariationWind(
        WindConfig(mean_ned_mps=(10.0, 0.0, -0.5), variation_std_ned_mps=(2.0, 2.0, 0.5)), 3
    )
    st = plant.state
    for k in range(60 * 50):
        sp = pl.step(
            VehicleState(k * 0.02, st.position_ned_m, st.velocity_ned_mps), ObstacleSet.empty()
        )
        st = plant.step(
            TargetLocalNed(velocity_mps=sp.velocity_ned_mps, accel_mps2=sp.accel_ned_mps2),
            0.02,
            wind,
        )
        assert FENCE.contains(*st.position_ned_m.tolist()), (k, st.position_ned_m)
    # and it got as close as the margin allows
    assert math.hypot(*st.position_ned_m[:2]) > FENCE.radius_m - FENCE.margin_m - 1.0
