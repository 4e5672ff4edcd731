"""Wind models (pure): mean + per-axis variation (paper eq 5, Fig 5), Dryden, 1-cosine gusts.

One interface, :class:`sim_bridge.plant.WindModel` (``sample(t_s, position)``, ``t``
non-decreasing), one config model, :class:`WindConfig` (the scenario's ``[wind]`` table),
and one factory, :func:`build_wind`, which returns the sum of the parts the table asks for
(:class:`CompositeWind`). Every part is seeded; the same seed and sample times give the same
wind. Sampling intervals may vary: each part is discretised exactly over the interval it
is asked to cover, so its statistics do not depend on how often it is sampled.

**Mean + variation** (:class:`MeanVariationWind`, the paper's model): ``mean_ned_mps + v(t)``
where each axis of ``v`` is an independent first-order Gauss-Markov process with stationary
standard deviation ``variation_std_ned_mps[i]`` and correlation time ``correlation_time_s``
(``v' = a v + sigma sqrt(1 - a^2) n``, ``a = exp(-dt / tau)``, ``n ~ N(0, 1)``).

**Dryden turbulence** (:class:`DrydenTurbulence`, ``[wind.dryden]``), MIL-F-8785C low
altitude (h in feet, 10 ft < h < 1000 ft)::

    L_w = h,    L_u = L_v = h / (0.177 + 0.000823 h)^1.2
    sigma_w = 0.1 W_20,    sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4

``W_20`` is the wind speed at 20 ft (6 m); by default the horizontal speed of the mean wind.
The altitude is the vehicle's (``-z``, clamped to the model's 10-1000 ft band) unless fixed
in the config. Frozen turbulence (Taylor) is carried past the vehicle at the advection speed
``V``, by default the magnitude of the mean wind (not a fixed 1 m/s), so the time constants
are ``T = L / V``. The spec's shaping filters::

    H_u(s) = sigma_u sqrt(2 T_u) / (1 + T_u s)
    H_v(s) = sigma_v sqrt(T_v) (1 + sqrt(3) T_v s) / (1 + T_v s)^2      (same for w)

are driven by unit-intensity white noise; these gains (the spec's ``sqrt(L / (pi V))``
written for its one-sided PSD convention) give stationary standard deviations of exactly
``sigma``. Discretisation, exact for any interval ``dt``: ``u`` is the Gauss-Markov update
above with ``a = exp(-dt / T_u)``. ``v`` and ``w`` are the two-state realisation
``x1' = (n' - x1) / T``, ``x2' = (x1 - x2) / T``, output ``sigma (sqrt(3) x1 + (1 - sqrt(3))
x2)``, scaled so its stationary covariance is ``P = [[1/2, 1/4], [1/4, 1/4]]`` whatever
``T`` is; over ``dt`` it moves by ``x <- Phi x + w`` with ``Phi = e^(-r) [[1, 0], [r, 1]]``
(``r = dt / T``) and ``w ~ N(0, P - Phi P Phi^T)`` (drawn through its 2x2 Cholesky factor).
Because ``P`` is the same for every ``T``, the state stays consistent as ``T`` changes with
the altitude. ``u`` is along the mean wind's horizontal direction (north if there is none),
``v`` to its right, ``w`` down.

**Gusts** (:class:`GustConfig`, ``[[wind.gusts]]``): discrete 1-cosine gusts,
``A/2 (1 - cos(2 pi (t - t0) / d))`` rising over ``d/2`` to the amplitude ``A`` (a NED
vector), optionally held for ``hold_s``, and falling over ``d/2``.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field, model_validator

from companion.config import StrictModel
from sim_bridge.plant import FloatArray

__all__ = [
    "CompositeWind",
    "DrydenConfig",
    "DrydenTurbulence",
    "GustConfig",
    "GustWind",
    "MeanVariationWind",
    "WindConfig",
    "build_wind",
    "dryden_scales",
]

_FT = 0.3048  # m per ft
_H_MIN_M = 10.0 * _FT
_H_MAX_M = 1000.0 * _FT
_SQRT3 = math.sqrt(3.0)
_NOISE_BLOCK = 1024
_DRYDEN_STREAM = 0x44525944  # "DRYD": the second entry of the turbulence's seed sequence


class DrydenConfig(StrictModel):
    """``[wind.dryden]``: MIL-F-8785C low-altitude Dryden turbulence."""

    wind_speed_at_6m_mps: float | None = Field(
        default=None,
        ge=0.0,
        description="W_20, the wind speed at 20 ft (6 m) that sets the intensities, m/s; "
        "None: the horizontal speed of the mean wind",
    )
    altitude_m: float | None = Field(
        default=None,
        gt=0.0,
        description="altitude for the scale lengths and intensities, m (clamped to "
        "3-305 m); None: the vehicle's altitude (-z)",
    )
    advection_speed_mps: float | None = Field(
        default=None,
        gt=0.0,
        description="speed the frozen turbulence moves past the vehicle, m/s; None: the "
        "mean wind's speed",
    )
    seed: int | None = Field(
        default=None, description="RNG seed; None derives one from the wind's seed"
    )


class GustConfig(StrictModel):
    """``[[wind.gusts]]``: one discrete 1-cosine gust."""

    start_s: float = Field(ge=0.0, description="time the gust starts, s")
    duration_s: float = Field(gt=0.0, description="rise + fall time of the 1-cosine, s")
    amplitude_ned_mps: tuple[float, float, float] = Field(
        description="peak gust velocity, NED, m/s"
    )
    hold_s: float = Field(default=0.0, ge=0.0, description="time held at the peak, s")


class WindConfig(StrictModel):
    """``[wind]`` of a scenario."""

    mean_ned_mps: tuple[float, float, float] = Field(
        default=(0.0, 0.0, 0.0), description="mean wind, NED, m/s (air motion over ground)"
    )
    variation_std_ned_mps: tuple[float, float, float] = Field(
        default=(0.0, 0.0, 0.0), description="std of the per-axis random variation, m/s"
    )
    correlation_time_s: float = Field(
        default=10.0, gt=0.0, description="correlation time of the variation, s"
    )
    seed: int | None = Field(default=None, description="RNG seed; None uses the scenario's seed")
    dryden: DrydenConfig | None = Field(
        default=None, description="Dryden turbulence on top of the mean + variation"
    )
    gusts: list[GustConfig] = Field(
        default_factory=list, description="discrete 1-cosine gusts on top"
    )

    @model_validator(mode="after")
    def _dryden_has_a_speed(self) -> WindConfig:
        if (
            self.dryden is not None
            and self.dryden.advection_speed_mps is None
            and math.sqrt(sum(c * c for c in self.mean_ned_mps)) <= 0.0
        ):
            raise ValueError(
                "dryden: the mean wind is zero, so set dryden.advection_speed_mps "
                "(the speed the turbulence moves past the vehicle)"
            )
        return self


class MeanVariationWind:
    """Mean wind plus a seeded per-axis Gauss-Markov variation."""

    def __init__(self, config: WindConfig, seed: int) -> None:
        self._mean = [float(x) for x in config.mean_ned_mps]
        self._std = [float(x) for x in config.variation_std_ned_mps]
        if any(not (math.isfinite(x) and x >= 0.0) for x in self._std):
            raise ValueError("variation_std_ned_mps must be finite and >= 0")
        self._tau = config.correlation_time_s
        self._rng = np.random.default_rng(seed)
        # start in the stationary distribution so there is no warm-up transient
        n0 = self._rng.standard_normal(3).tolist()
        self._v = [self._std[k] * n0[k] for k in range(3)]
        self._t: float | None = None
        self._noise: list[list[float]] = []
        self._ab_dt = math.nan  # the last step and its decay factors (the step rarely changes)
        self._a = self._b = 0.0

    def _normal3(self) -> list[float]:
        # standard normals drawn in blocks: the same stream as one draw at a time
        if not self._noise:
            self._noise = self._rng.standard_normal((1024, 3)).tolist()[::-1]
        return self._noise.pop()

    def sample(self, t_s: float, position_ned_m: FloatArray) -> FloatArray:  # noqa: ARG002
        if self._t is None:
            self._t = t_s
        dt = t_s - self._t
        if dt < 0.0:
            raise ValueError(f"wind sampled backwards in time ({t_s} < {self._t})")
        if dt > 0.0:
            if dt != self._ab_dt:
                self._ab_dt = dt
                self._a = math.exp(-dt / self._tau)
                self._b = math.sqrt(1.0 - self._a * self._a)
            a, b = self._a, self._b
            n0, n1, n2 = self._normal3()
            (v0, v1, v2), (s0, s1, s2) = self._v, self._std
            self._v = [a * v0 + s0 * b * n0, a * v1 + s1 * b * n1, a * v2 + s2 * b * n2]
            self._t = t_s
        m = self._mean
        v = self._v
        return np.array((m[0] + v[0], m[1] + v[1], m[2] + v[2]))


def dryden_scales(altitude_m: float, w20_mps: float) -> tuple[float, float, float, float]:
    """MIL-F-8785C low altitude: ``(L_u = L_v, L_w, sigma_u = sigma_v, sigma_w)`` in m, m/s.

    The altitude is clamped to the model's 10-1000 ft band.
    """
    h_ft = min(max(altitude_m, _H_MIN_M), _H_MAX_M) / _FT
    k = 0.177 + 0.000823 * h_ft
    l_uv = h_ft / k**1.2 * _FT
    l_w = h_ft * _FT
    sigma_w = 0.1 * w20_mps
    sigma_uv = sigma_w / k**0.4
    return (l_uv, l_w, sigma_uv, sigma_w)


class DrydenTurbulence:
    """Dryden turbulence (module docstring), returned in NED."""

    def __init__(
        self,
        config: DrydenConfig,
        mean_ned_mps: tuple[float, float, float],
        seed: int | list[int],
    ) -> None:
        mx, my, mz = (float(c) for c in mean_ned_mps)
        speed = math.sqrt(mx * mx + my * my + mz * mz)
        v_adv = config.advection_speed_mps if config.advection_speed_mps is not None else speed
        if not v_adv > 0.0:
            raise ValueError("Dryden turbulence needs an advection speed > 0")
        self._v_adv = float(v_adv)
        h_speed = math.hypot(mx, my)
        self._w20 = (
            config.wind_speed_at_6m_mps if config.wind_speed_at_6m_mps is not None else h_speed
        )
        self._fixed_alt = config.altitude_m
        # turbulence axes: u along the mean wind (horizontal), v to its right, w down
        if h_speed > 1e-9:
            self._cu, self._su = mx / h_speed, my / h_speed
        else:
            self._cu, self._su = 1.0, 0.0
        self._rng = np.random.default_rng(seed)
        self._noise = self._rng.standard_normal(_NOISE_BLOCK)
        self._k = 0
        # start in the stationary distribution (unit-variance normalised states)
        self._u = self._randn()
        self._v1, self._v2 = self._stationary_pair()
        self._w1, self._w2 = self._stationary_pair()
        self._t: float | None = None
        self._last = (0.0, 0.0, 0.0)

    def _randn(self) -> float:
        k = self._k
        if k == _NOISE_BLOCK:
            self._noise = self._rng.standard_normal(_NOISE_BLOCK)
            k = 0
        self._k = k + 1
        return float(self._noise[k])

    def _stationary_pair(self) -> tuple[float, float]:
        # P = [[1/2, 1/4], [1/4, 1/4]]: Cholesky [[sqrt(1/2), 0], [sqrt(1/8), sqrt(1/8)]]
        a = self._randn()
        b = self._randn()
        return (math.sqrt(0.5) * a, math.sqrt(0.125) * (a + b))

    def _advance_pair(self, x1: float, x2: float, r: float) -> tuple[float, float]:
        """Exact update of the two-state (v or w) filter over ``r = dt / T``."""
        e = math.exp(-r)
        e2 = e * e
        q11 = 0.5 * (1.0 - e2)
        q12 = 0.25 - e2 * (0.5 * r + 0.25)
        q22 = 0.25 - e2 * (0.5 * r * r + 0.5 * r + 0.25)
        l11 = math.sqrt(q11) if q11 > 0.0 else 0.0
        l21 = q12 / l11 if l11 > 0.0 else 0.0
        d = q22 - l21 * l21
        l22 = math.sqrt(d) if d > 0.0 else 0.0
        n1 = self._randn()
        n2 = self._randn()
        return (e * x1 + l11 * n1, e * (r * x1 + x2) + l21 * n1 + l22 * n2)

    def scales(self, altitude_m: float) -> tuple[float, float, float, float]:
        """``(L_uv, L_w, sigma_uv, sigma_w)`` at ``altitude_m`` (or the fixed altitude)."""
        h = self._fixed_alt if self._fixed_alt is not None else altitude_m
        return dryden_scales(h, self._w20)

    def sample_uvw(self, t_s: float, altitude_m: float) -> tuple[float, float, float]:
        """Turbulence along (u, v, w) at ``t_s``, m/s."""
        l_uv, l_w, s_uv, s_w = self.scales(altitude_m)
        if self._t is None:
            self._t = t_s
        dt = t_s - self._t
        if dt < 0.0:
            raise ValueError(f"wind sampled backwards in time ({t_s} < {self._t})")
        if dt > 0.0:
            v = self._v_adv
            a = math.exp(-dt * v / l_uv)
            self._u = a * self._u + math.sqrt(1.0 - a * a) * self._randn()
            self._v1, self._v2 = self._advance_pair(self._v1, self._v2, dt * v / l_uv)
            self._w1, self._w2 = self._advance_pair(self._w1, self._w2, dt * v / l_w)
            self._t = t_s
        c = 1.0 - _SQRT3
        return (
            s_uv * self._u,
            s_uv * (_SQRT3 * self._v1 + c * self._v2),
            s_w * (_SQRT3 * self._w1 + c * self._w2),
        )

    def sample(self, t_s: float, position_ned_m: FloatArray) -> FloatArray:
        u, v, w = self.sample_uvw(t_s, -float(position_ned_m[2]))
        cu, su = self._cu, self._su
        return np.array((cu * u - su * v, su * u + cu * v, w))


class GustWind:
    """A sum of discrete 1-cosine gusts (module docstring)."""

    def __init__(self, gusts: list[GustConfig]) -> None:
        self._gusts = [
            (g.start_s, g.duration_s, g.hold_s, np.asarray(g.amplitude_ned_mps, dtype=np.float64))
            for g in gusts
        ]

    @staticmethod
    def shape(t_rel_s: float, duration_s: float, hold_s: float) -> float:
        """The gust's profile, 0..1, ``t_rel_s`` after its start."""
        half = 0.5 * duration_s
        if t_rel_s <= 0.0 or t_rel_s >= duration_s + hold_s:
            return 0.0
        if t_rel_s < half:
            return 0.5 * (1.0 - math.cos(math.pi * t_rel_s / half))
        if t_rel_s <= half + hold_s:
            return 1.0
        return 0.5 * (1.0 - math.cos(math.pi * (t_rel_s - hold_s) / half))

    def sample(self, t_s: float, position_ned_m: FloatArray) -> FloatArray:  # noqa: ARG002
        out = np.zeros(3)
        for t0, d, hold, amp in self._gusts:
            s = self.shape(t_s - t0, d, hold)
            if s > 0.0:
                out += s * amp
        return out


class CompositeWind:
    """The sum of the configured wind parts; what :func:`build_wind` returns."""

    def __init__(
        self,
        base: MeanVariationWind,
        turbulence: DrydenTurbulence | None = None,
        gusts: GustWind | None = None,
    ) -> None:
        self.base = base
        self.turbulence = turbulence
        self.gusts = gusts

    def sample(self, t_s: float, position_ned_m: FloatArray) -> FloatArray:
        w = self.base.sample(t_s, position_ned_m)
        if self.turbulence is not None:
            w = w + self.turbulence.sample(t_s, position_ned_m)
        if self.gusts is not None:
            w = w + self.gusts.sample(t_s, position_ned_m)
        return w


def build_wind(config: WindConfig, scenario_seed: int) -> CompositeWind:
    """The wind model a scenario asks for (mean + variation, plus Dryden and gusts)."""
    seed = scenario_seed if config.seed is None else config.seed
    base = MeanVariationWind(config, seed)
    turb = None
    if config.dryden is not None:
        d_seed = config.dryden.seed
        # an independent stream: the mean + variation keeps the numbers it had without it
        turb_seed: int | list[int] = [seed, _DRYDEN_STREAM] if d_seed is None else d_seed
        turb = DrydenTurbulence(config.dryden, config.mean_ned_mps, turb_seed)
    gusts = GustWind(config.gusts) if config.gusts else None
    return CompositeWind(base, turb, gusts)
