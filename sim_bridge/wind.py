"""Wind models (pure): the paper's mean + per-axis random variation (eq 5, Fig 5).

One interface, :class:`sim_bridge.plant.WindModel` (``sample(t_s, position)``), one config
model, :class:`WindConfig`, chosen in the scenario file's ``[wind]`` table, and one
factory, :func:`build_wind`.

Mean + variation: the wind is ``mean_ned_mps + v(t)`` where each axis of ``v`` is an
independent first-order Gauss-Markov process with stationary standard deviation
``variation_std_ned_mps[i]`` and correlation time ``correlation_time_s``, discretised
exactly (``v' = a v + sigma sqrt(1 - a^2) n``, ``a = exp(-dt / tau)``), so its statistics
do not depend on how often it is sampled. Seeded: the same seed and sample times give the
same wind.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from companion.config import StrictModel
from sim_bridge.plant import FloatArray

__all__ = ["MeanVariationWind", "WindConfig", "build_wind"]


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
    seed: int | None = Field(
        default=None, description="RNG seed; None uses the scenario's seed"
    )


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
            a = math.exp(-dt / self._tau)
            b = math.sqrt(1.0 - a * a)
            n = self._normal3()
            v, sd = self._v, self._std
            self._v = [a * v[k] + sd[k] * b * n[k] for k in range(3)]
            self._t = t_s
        m = self._mean
        v = self._v
        return np.array((m[0] + v[0], m[1] + v[1], m[2] + v[2]))


def build_wind(config: WindConfig, scenario_seed: int) -> MeanVariationWind:
    """The wind model a scenario asks for."""
    seed = scenario_seed if config.seed is None else config.seed
    return MeanVariationWind(config, seed)
