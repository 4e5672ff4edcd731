"""The potential field (eq 6-9) against hand-computed values, and its properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.planner.field import (
    RepulsionParams,
    _repulsion_numpy,
    _repulsion_scalar,
    attractive_force,
    repulsive_force,
)
from companion.planner.types import ObstacleSet, vec3

P = RepulsionParams(
    scale_factor=4.0, d0_min_m=3.0, d_min_m=0.05, vehicle_radius_m=0.3, closing_horizon_s=0.0
)
ZERO = vec3(0, 0, 0)


def sphere(x: float, y: float, z: float, r: float, v=(0.0, 0.0, 0.0)) -> ObstacleSet:
    return ObstacleSet.from_lists(["o"], [(x, y, z)], [r], velocities=[v])


def test_attraction_is_minus_ka_times_offset():
    f = attractive_force(vec3(1.0, 2.0, -3.0), vec3(4.0, -2.0, -3.0), 0.5)
    np.testing.assert_allclose(f, [1.5, -2.0, 0.0])


def test_repulsion_matches_eq8_gradient_by_hand():
    # vehicle at origin, sphere of radius 1 at x = 3: centre distance 3, clearance
    # d = 3 - 1 - 0.3 = 1.7; d0 = max(1 * 4, 3) = 4;
    # |F| = k_b (1/d - 1/d0) / d^2 = 2 * (1/1.7 - 0.25) / 2.89 = 0.234...
    k_b = 2.0
    r = repulsive_force(ZERO, ZERO, sphere(3.0, 0.0, 0.0, 1.0), k_b, P)
    d = 1.7
    expected = k_b * (1 / d - 1 / 4.0) / d**2
    assert r.fx == pytest.approx(-expected, rel=1e-12)  # pushed away, toward -x
    assert r.fy == 0.0
    assert r.fz == 0.0
    assert r.min_clearance_m == pytest.approx(1.7)
    assert r.active == 1
    assert r.potential == pytest.approx(0.5 * k_b * (1 / d - 0.25) ** 2)


def test_repulsion_zero_outside_influence_and_continuous_at_d0():
    # clearance exactly d0 = 4 gives zero; just inside gives a tiny force
    far = repulsive_force(ZERO, ZERO, sphere(5.3 + 0.01, 0, 0, 1.0), 2.0, P)
    assert (far.fx, far.fy, far.fz, far.active) == (0.0, 0.0, 0.0, 0)
    near = repulsive_force(ZERO, ZERO, sphere(5.3 - 0.01, 0, 0, 1.0), 2.0, P)
    assert near.active == 1
    assert 0.0 < -near.fx < 1e-3


def test_force_is_minus_gradient_of_potential():
    obs = ObstacleSet.from_lists(
        ["a", "b"], [(2.0, 1.0, -1.0), (-1.0, 2.5, 0.5)], [0.8, 0.5], half_heights=[1.0, 0.0]
    )
    p = vec3(0.3, 0.4, -0.2)
    k_b = 3.0
    r = repulsive_force(p, ZERO, obs, k_b, P)
    h = 1e-6
    grad = []
    for i in range(3):
        dp = np.zeros(3)
        dp[i] = h
        up = repulsive_force(p + dp, ZERO, obs, k_b, P).potential
        dn = repulsive_force(p - dp, ZERO, obs, k_b, P).potential
        grad.append((up - dn) / (2 * h))
    np.testing.assert_allclose([r.fx, r.fy, r.fz], -np.array(grad), rtol=1e-5, atol=1e-8)


def test_capsule_uses_the_closest_point_of_its_axis():
    # a pole from z=-10 to z=0 (centre -5, half height 5) at x=2: beside it at z=-7 the
    # closest point is level with the vehicle, so the push is purely horizontal
    pole = ObstacleSet.from_lists(["pole"], [(2.0, 0.0, -5.0)], [0.5], half_heights=[5.0])
    r = repulsive_force(vec3(0, 0, -7), ZERO, pole, 1.0, P)
    assert r.min_clearance_m == pytest.approx(2.0 - 0.5 - 0.3)
    assert r.fx < 0.0
    assert r.fz == pytest.approx(0.0, abs=1e-15)
    # above its top (z=-12) the closest point is the top: the push has an upward part
    r2 = repulsive_force(vec3(1.0, 0, -11.0), ZERO, pole, 1.0, P)
    assert r2.fz < 0.0


def test_contact_and_inside_stay_finite():
    for x in (0.0, 0.3, 1.0, 1.29):  # centre, inside, surface, clearance < 0
        r = repulsive_force(vec3(x, 0, 0), ZERO, sphere(0, 0, 0, 1.0), 5.0, P)
        assert all(math.isfinite(c) for c in (r.fx, r.fy, r.fz, r.potential))
        assert math.hypot(r.fx, r.fy, r.fz) > 0


def test_a_bird_flying_at_the_vehicle_pushes_earlier_and_harder_than_a_tree():
    moving = RepulsionParams(4.0, 3.0, 0.05, 0.3, closing_horizon_s=1.5)
    # tree and bird both 5 m (clearance) ahead on +x, the bird flies at 4 m/s toward us
    tree = sphere(5.0 + 0.5 + 0.3, 0, 0, 0.5)
    bird = sphere(5.0 + 0.5 + 0.3, 0, 0, 0.5, v=(-4.0, 0.0, 0.0))
    rt = repulsive_force(ZERO, ZERO, tree, 2.0, moving)
    rb = repulsive_force(ZERO, ZERO, bird, 2.0, moving)
    assert rt.active == 0  # 5 m > d0 = 3 m: a tree there is ignored
    assert rb.active == 1  # the bird will be at 5 - 1.5*4 < 3 m: already repels
    assert -rb.fx > 0.0
    # at the same distance inside both fields, the bird pushes harder
    tree2 = sphere(2.5 + 0.8, 0, 0, 0.5)
    bird2 = sphere(2.5 + 0.8, 0, 0, 0.5, v=(-2.0, 0.0, 0.0))
    assert (
        -repulsive_force(ZERO, ZERO, bird2, 2.0, moving).fx
        > -repulsive_force(ZERO, ZERO, tree2, 2.0, moving).fx
    )
    # a bird flying away is no worse than a tree
    away = sphere(2.5 + 0.8, 0, 0, 0.5, v=(3.0, 0.0, 0.0))
    assert repulsive_force(ZERO, ZERO, away, 2.0, moving).fx == pytest.approx(
        repulsive_force(ZERO, ZERO, tree2, 2.0, moving).fx
    )


finite = st.floats(-30, 30, allow_nan=False)


@st.composite
def obstacle_sets(draw, min_n=1, max_n=40):
    n = draw(st.integers(min_n, max_n))
    c = draw(st.lists(st.tuples(finite, finite, finite), min_size=n, max_size=n))
    r = draw(st.lists(st.floats(0.1, 3.0), min_size=n, max_size=n))
    v = draw(st.lists(st.tuples(*(st.floats(-5, 5),) * 3), min_size=n, max_size=n))
    h = draw(st.lists(st.sampled_from([0.0, 0.0, 2.0, 10.0]), min_size=n, max_size=n))
    return ObstacleSet.from_lists([f"o{i}" for i in range(n)], c, r, v, h)


@given(obstacle_sets(), st.tuples(finite, finite, finite), st.tuples(*(st.floats(-8, 8),) * 3))
def test_scalar_and_numpy_kernels_agree(obs, p, v):
    params = RepulsionParams(4.0, 3.0, 0.05, 0.3, closing_horizon_s=1.5)
    a = _repulsion_scalar(np.array(p), np.array(v), obs, 2.5, params)
    b = _repulsion_numpy(np.array(p), np.array(v), obs, 2.5, params)
    np.testing.assert_allclose(a[:6], b[:6], rtol=1e-9, atol=1e-9)


@given(
    st.floats(0.1, 3.0),
    st.floats(0.06, 8.0),
    st.floats(0.06, 8.0),
    st.floats(0.5, 20.0),
)
def test_repulsion_grows_as_distance_shrinks(radius, d1, d2, k_b):
    lo, hi = sorted((d1, d2))
    centre = radius + 0.3

    def mag(d: float) -> float:
        r = repulsive_force(ZERO, ZERO, sphere(centre + d, 0, 0, radius), k_b, P)
        return math.hypot(r.fx, r.fy, r.fz)

    assert mag(lo) >= mag(hi)
    if mag(hi) > 0:
        assert mag(lo) > mag(hi) or lo == hi


@given(obstacle_sets(), st.tuples(finite, finite, finite))
def test_repulsion_is_always_finite(obs, p):
    r = repulsive_force(np.array(p), ZERO, obs, 12.0, P)
    assert all(math.isfinite(x) for x in r[:6])
