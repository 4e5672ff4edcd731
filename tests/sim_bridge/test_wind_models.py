"""Wind: Dryden turbulence (MIL-F-8785C), 1-cosine gusts, the composite and its config."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from companion.config import load_toml_model
from sim_bridge.wind import (
    DrydenConfig,
    DrydenTurbulence,
    GustConfig,
    GustWind,
    MeanVariationWind,
    WindConfig,
    build_wind,
    dryden_scales,
)

FT = 0.3048


def series(turb: DrydenTurbulence, n: int, dt: float, altitude_m: float) -> np.ndarray:
    return np.array([turb.sample_uvw(k * dt, altitude_m) for k in range(n)])


def acf(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


def test_scale_lengths_and_intensities_follow_mil_f_8785c():
    # hand-computed at h = 100 ft, W20 = 30 kt (15.43 m/s, "moderate"):
    # 0.177 + 0.000823 * 100 = 0.2593; L_u = 100 / 0.2593^1.2 = 505.3 ft; L_w = 100 ft
    # sigma_w = 0.1 W20 = 1.543 m/s; sigma_u = sigma_w / 0.2593^0.4 = 2.649 m/s
    l_uv, l_w, s_uv, s_w = dryden_scales(100 * FT, 15.4333)
    assert l_uv / FT == pytest.approx(505.3, rel=1e-3)
    assert l_w / FT == pytest.approx(100.0)
    assert s_w == pytest.approx(1.54333)
    assert s_uv == pytest.approx(2.649, rel=1e-3)
    # below 10 ft and above 1000 ft the model is clamped to its band
    assert dryden_scales(0.5, 10.0) == dryden_scales(10 * FT, 10.0)
    assert dryden_scales(1000.0, 10.0) == dryden_scales(1000 * FT, 10.0)


def test_dryden_has_the_specified_standard_deviations_and_spectra():
    # 20 m/s mean wind at 10 ft: T_u = L_u / V = 1.15 s, T_w = 0.15 s. 12,000 s of turbulence
    # at 20 Hz, about 5,000 correlation times of u: the std is within 5 % at > 4 sigma.
    mean = (20.0, 0.0, 0.0)
    turb = DrydenTurbulence(DrydenConfig(), mean, seed=123)
    dt = 0.05
    x = series(turb, 240_000, dt, altitude_m=3.0)
    l_uv, l_w, s_uv, s_w = dryden_scales(3.0, 20.0)
    assert x.mean(axis=0) == pytest.approx((0.0, 0.0, 0.0), abs=0.1)
    assert x.std(axis=0) == pytest.approx((s_uv, s_uv, s_w), rel=0.05)
    # u is first order: autocorrelation e^-1 one time constant later
    t_u = l_uv / 20.0
    assert acf(x[:, 0], round(t_u / dt)) == pytest.approx(math.exp(-1), abs=0.03)
    # v and w: R(tau) = (1 - tau / 2T) e^(-tau/T): 0.5 e^-1 at tau = T, 0 at tau = 2T
    assert acf(x[:, 1], round(t_u / dt)) == pytest.approx(0.5 * math.exp(-1), abs=0.03)
    assert acf(x[:, 1], round(2 * t_u / dt)) == pytest.approx(0.0, abs=0.03)
    t_w = l_w / 20.0
    tau = 3 * dt
    assert acf(x[:, 2], 3) == pytest.approx((1 - tau / (2 * t_w)) * math.exp(-tau / t_w), abs=0.03)
    # the three components are independent
    assert abs(np.corrcoef(x.T)[0, 1]) < 0.03
    assert abs(np.corrcoef(x.T)[1, 2]) < 0.03


def test_dryden_statistics_do_not_depend_on_the_sample_interval():
    mean = (15.0, 0.0, 0.0)
    fine = series(DrydenTurbulence(DrydenConfig(), mean, seed=1), 60_000, 0.02, 3.0)
    coarse = series(DrydenTurbulence(DrydenConfig(), mean, seed=2), 6_000, 1.0, 3.0)
    _, _, s_uv, s_w = dryden_scales(3.0, 15.0)
    assert fine.std(axis=0) == pytest.approx((s_uv, s_uv, s_w), rel=0.1)
    assert coarse.std(axis=0) == pytest.approx((s_uv, s_uv, s_w), rel=0.1)


def test_turbulence_is_advected_at_the_mean_wind_speed():
    # the same frozen field blown past twice as fast decorrelates twice as fast in time
    dt = 0.05
    lag = 20  # 1 s
    out = {}
    for speed in (5.0, 20.0):
        cfg = DrydenConfig(wind_speed_at_6m_mps=10.0)
        u = series(DrydenTurbulence(cfg, (speed, 0.0, 0.0), seed=9), 120_000, dt, 3.0)[:, 0]
        out[speed] = acf(u, lag)
        t_u = dryden_scales(3.0, 10.0)[0] / speed
        assert out[speed] == pytest.approx(math.exp(-1.0 / t_u), abs=0.03)
    assert out[5.0] > out[20.0] + 0.3
    # an explicit advection speed overrides the mean wind's
    cfg = DrydenConfig(wind_speed_at_6m_mps=10.0, advection_speed_mps=20.0)
    u = series(DrydenTurbulence(cfg, (5.0, 0.0, 0.0), seed=9), 120_000, dt, 3.0)[:, 0]
    assert acf(u, lag) == pytest.approx(out[20.0], abs=0.03)


def test_turbulence_axes_follow_the_mean_wind_and_the_altitude():
    cfg = WindConfig(mean_ned_mps=(0.0, 12.0, 0.0), dryden=DrydenConfig())  # blowing east
    w = build_wind(cfg, 5)
    low = np.array([w.sample(0.1 * k, np.array([0.0, 0.0, -5.0])) for k in range(20_000)])
    # u (along the wind, east) is stronger than v (north) at low altitude; w vertical
    s = (low - low.mean(axis=0)).std(axis=0)
    _, _, s_uv, s_w = dryden_scales(5.0, 12.0)
    assert s[1] == pytest.approx(s_uv, rel=0.15)
    assert s[2] == pytest.approx(s_w, rel=0.15)
    assert s_uv > 1.5 * s_w
    # intensity follows the vehicle's altitude
    assert dryden_scales(100.0, 12.0)[2] < dryden_scales(5.0, 12.0)[2]


def test_one_cosine_gusts():
    g = GustConfig(start_s=2.0, duration_s=4.0, amplitude_ned_mps=(0.0, 6.0, -2.0), hold_s=1.0)
    wind = GustWind([g])
    at = {t: wind.sample(t, np.zeros(3)) for t in (1.9, 2.0, 3.0, 4.0, 4.5, 5.0, 6.0, 7.0, 7.1)}
    assert at[1.9].tolist() == [0.0, 0.0, 0.0]
    assert at[2.0].tolist() == [0.0, 0.0, 0.0]
    assert at[3.0] == pytest.approx((0.0, 3.0, -1.0))  # halfway up: (1 - cos(pi/2)) / 2
    assert at[4.0] == pytest.approx((0.0, 6.0, -2.0))  # the peak ...
    assert at[4.5] == pytest.approx((0.0, 6.0, -2.0))  # ... held for 1 s
    assert at[6.0] == pytest.approx((0.0, 3.0, -1.0))
    assert at[7.0] == pytest.approx((0.0, 0.0, 0.0))
    assert at[7.1].tolist() == [0.0, 0.0, 0.0]


def test_build_wind_composes_mean_variation_dryden_and_gusts():
    base = WindConfig(mean_ned_mps=(8.0, 6.0, 0.0), variation_std_ned_mps=(1.5, 1.5, 0.5))
    full = base.model_copy(
        update={
            "dryden": DrydenConfig(),
            "gusts": [GustConfig(start_s=5.0, duration_s=2.0, amplitude_ned_mps=(5, 0, 0))],
        }
    )
    p = np.array([0.0, 0.0, -20.0])
    a = build_wind(base, 3)
    ref = MeanVariationWind(base, 3)
    w_full = build_wind(full, 3)
    parts_d = build_wind(full, 3).turbulence
    assert parts_d is not None
    for k in range(400):
        t = 0.05 * k
        wa = a.sample(t, p)
        assert wa.tolist() == ref.sample(t, p).tolist()  # mean + variation unchanged
        d = parts_d.sample(t, p)
        gust = 5.0 * GustWind.shape(t - 5.0, 2.0, 0.0)
        assert w_full.sample(t, p) == pytest.approx(wa + d + np.array([gust, 0, 0]))
    # seeded: same seed, same wind; another seed, another wind
    w1 = build_wind(full, 1)
    w2 = build_wind(full, 1)
    w3 = build_wind(full, 2)
    s1 = [w1.sample(0.1 * k, p).tolist() for k in range(50)]
    assert s1 == [w2.sample(0.1 * k, p).tolist() for k in range(50)]
    assert s1 != [w3.sample(0.1 * k, p).tolist() for k in range(50)]
    with pytest.raises(ValueError, match="backwards"):
        w1.sample(1.0, p)


def test_wind_config_rules_and_the_scenario_files_still_load(tmp_path):
    with pytest.raises(ValidationError, match="advection"):
        WindConfig(dryden=DrydenConfig())  # no mean wind and no advection speed
    WindConfig(dryden=DrydenConfig(advection_speed_mps=5.0))
    with pytest.raises(ValidationError):
        GustConfig(start_s=0.0, duration_s=0.0, amplitude_ned_mps=(1, 0, 0))
    with pytest.raises(ValidationError):
        WindConfig.model_validate({"dryden": {"intensity": 3}})
    f = tmp_path / "wind.toml"
    f.write_text(
        "mean_ned_mps = [8.0, 6.0, 0.0]\n"
        "variation_std_ned_mps = [1.5, 1.5, 0.5]\n"
        "correlation_time_s = 8.0\n"
        "[dryden]\nwind_speed_at_6m_mps = 12.0\n"
        "[[gusts]]\nstart_s = 100.0\nduration_s = 3.0\namplitude_ned_mps = [0.0, 8.0, 0.0]\n"
    )
    cfg = load_toml_model(WindConfig, f)
    assert cfg.dryden is not None
    assert cfg.dryden.wind_speed_at_6m_mps == 12.0
    assert cfg.gusts[0].amplitude_ned_mps == (0.0, 8.0, 0.0)
