"""The point-mass plant: hover, velocity tracking, wind rejection, limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.plant import TargetLocalNed
from sim_bridge.vehicle.pointmass import PointMassConfig, PointMassPlant
from sim_bridge.wind import MeanVariationWind, WindConfig


def calm():
    return MeanVariationWind(WindConfig(), seed=0)


def fly(plant, target, seconds, wind=None, dt=0.02):
    wind = wind or calm()
    for _ in range(int(seconds / dt)):
        st = plant.step(target, dt, wind)
    return st


def test_hover_holds_still_in_calm_air():
    p = PointMassPlant(PointMassConfig(), (0.0, 0.0, -10.0))
    st = fly(p, TargetLocalNed(velocity_mps=np.zeros(3)), 5.0)
    assert np.allclose(st.position_ned_m, [0, 0, -10], atol=1e-6)
    assert st.tilt_rad == pytest.approx(0.0, abs=1e-9)


def test_tracks_a_velocity_setpoint():
    p = PointMassPlant(PointMassConfig(), (0.0, 0.0, -10.0))
    target = TargetLocalNed(velocity_mps=np.array([3.0, -1.0, -0.5]))
    wind = calm()
    peak = 0.0
    for _ in range(int(15.0 / 0.02)):
        st = p.step(target, 0.02, wind)
        peak = max(peak, float(st.velocity_ned_mps[0]))
    assert peak < 3.0 * 1.1  # the integrator that fights drag overshoots by < 10 %
    assert st.velocity_ned_mps == pytest.approx([3.0, -1.0, -0.5], abs=0.02)


def test_integrator_rejects_a_steady_10_mps_wind():
    wind = MeanVariationWind(WindConfig(mean_ned_mps=(8.0, 6.0, 0.0)), seed=0)
    p = PointMassPlant(PointMassConfig(), (0.0, 0.0, -10.0))
    st = fly(p, TargetLocalNed(velocity_mps=np.zeros(3)), 30.0, wind)
    assert np.linalg.norm(st.velocity_ned_mps) < 0.02
    # leaning into the wind: the thrust tilt balances the drag
    c = PointMassConfig()
    drag = c.drag_linear_per_s * 10 + c.drag_quadratic_per_m * 100
    assert st.tilt_rad == pytest.approx(math.atan2(drag, 9.80665), rel=0.02)
    assert np.allclose(st.wind_ned_mps, [8, 6, 0])


def test_hold_keeps_the_position_where_it_started():
    p = PointMassPlant(PointMassConfig(), (0.0, 0.0, -10.0), (2.0, 0.0, 0.0))
    st = fly(p, TargetLocalNed(hold=True), 10.0)
    assert np.linalg.norm(st.velocity_ned_mps) < 0.05
    assert abs(st.position_ned_m[0]) < 3.0  # braked from 2 m/s, then held


def test_tilt_is_limited():
    c = PointMassConfig(max_tilt_deg=25.0)
    p = PointMassPlant(c, (0.0, 0.0, -10.0))
    worst = 0.0
    wind = calm()
    for _ in range(200):
        st = p.step(TargetLocalNed(velocity_mps=np.array([20.0, 0.0, 0.0])), 0.02, wind)
        worst = max(worst, st.tilt_rad)
    assert math.degrees(worst) <= 25.0 + 1e-6


def test_mean_variation_wind_statistics():
    cfg = WindConfig(
        mean_ned_mps=(8.0, 6.0, 0.0), variation_std_ned_mps=(1.5, 1.0, 0.5), correlation_time_s=2.0
    )
    w = MeanVariationWind(cfg, seed=0)
    xs = np.array([w.sample(k * 0.1, np.zeros(3)) for k in range(60_000)])
    # 6000 s at tau = 2 s: about 1500 independent samples, standard error 0.04 m/s
    assert xs.mean(axis=0) == pytest.approx([8.0, 6.0, 0.0], abs=0.15)
    assert xs.std(axis=0) == pytest.approx([1.5, 1.0, 0.5], rel=0.08)
    # same seed, same wind
    w2 = MeanVariationWind(cfg, seed=0)
    assert np.array_equal(w2.sample(0.0, np.zeros(3)), xs[0])
    with pytest.raises(ValueError, match="backwards"):
        w.sample(1.0, np.zeros(3))
