"""The fuzzy gain scheduler at run time: compiled tables, interpolated every control tick.

Theory of operation
-------------------
:class:`CompiledFis` holds the normalized centroid tables made by
:func:`~companion.fuzzy.compiler.compile_tables` (get one with
:func:`~companion.fuzzy.cache.compile_fis`) and interpolates them bilinearly, in plain
Python floats over one interleaved flat list (about 1.5 us per call). It is what the
planner calls every tick, so :meth:`CompiledFis.evaluate` is written out by hand: no numpy,
no helper calls, no allocation but the result.

Span mapping: a Mamdani centroid never reaches the ends of its universe (about 0.06-0.94
on [0, 1]), so the span actually attained over the grid, ``[c_min, c_max]``, is mapped
linearly onto the physical ``[min, max]`` and the result saturated. The oracle
(:mod:`companion.fuzzy.oracle`) is given the same span, and the same input policy
(:func:`sanitize_input`), so that both are comparable. Inputs outside their universe are
clipped; a NaN ``e`` is taken as the universe's top (1: "far from the path", which keeps
``k_b`` high) and a NaN ``de`` as the middle of its universe (0: neither converging nor
diverging); +-inf clip like any other out-of-range value. Outputs are therefore always
finite and in range.

Pure: no I/O, no clock, no global state; an instance never changes after construction.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from companion.errors import PlannerError
from companion.fuzzy.definition import OUTPUT_NAMES, FuzzyConfig

if TYPE_CHECKING:
    from collections.abc import Sequence

    from numpy.typing import ArrayLike, NDArray

    FloatArray = NDArray[np.float64]

__all__ = [
    "CompiledFis",
    "FuzzyGains",
    "Span",
    "as_span",
    "map_to_range",
    "sanitize_input",
]

#: One ``(low, high)`` pair per output, in :data:`OUTPUT_NAMES` order.
Span = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


class FuzzyGains(NamedTuple):
    """Scheduled gains in physical units, each saturated to its configured range."""

    k_a: float  # attractive gain [1/s^2]
    k_b: float  # repulsive gain [m^4/s^2]
    zeta: float  # damping ratio [-]


def sanitize_input(value: float, lo: float, hi: float, nan_value: float) -> float:
    """The input policy shared by the compiled form and the oracle."""
    if value > lo:
        return hi if value > hi else float(value)
    if value <= lo:
        return lo
    return nan_value  # NaN


def as_span(pairs: Sequence[tuple[float, float]]) -> Span:
    if len(pairs) != len(OUTPUT_NAMES):
        raise PlannerError(f"need one (low, high) pair per output, got {len(pairs)}")
    a, b, c = pairs
    return ((float(a[0]), float(a[1])), (float(b[0]), float(b[1])), (float(c[0]), float(c[1])))


def map_to_range(c: FloatArray, span: Span, ranges: Span) -> FloatArray:
    """Map normalized centroids ``(n, 3)`` onto the physical ranges and saturate."""
    out = np.empty_like(c)
    for col, ((s_lo, s_hi), (r_lo, r_hi)) in enumerate(zip(span, ranges, strict=True)):
        scale = (r_hi - r_lo) / (s_hi - s_lo)
        out[:, col] = np.clip(r_lo + (c[:, col] - s_lo) * scale, r_lo, r_hi)
    return out


class CompiledFis:
    """The gain scheduler as interpolated tables: what the control loop calls.

    Build it with :func:`compile_fis`. :meth:`evaluate` is pure and allocation-light: it
    clips its inputs (NaN ``e`` -> top of the universe, NaN ``de`` -> its middle), looks up
    the four surrounding grid nodes in one interleaved flat list and interpolates
    bilinearly, so every gain is a convex combination of in-range node values, and then
    saturates anyway.
    """

    __slots__ = (
        "_de_hi",
        "_de_inv",
        "_de_lo",
        "_de_nan",
        "_e_hi",
        "_e_inv",
        "_e_lo",
        "_e_nan",
        "_i_max",
        "_j_max",
        "_key",
        "_lims",
        "_n_de",
        "_norm",
        "_origin",
        "_phys",
        "_ranges",
        "_span",
        "_tables",
    )

    def __init__(self, *, config: FuzzyConfig, tables: FloatArray, key: str, origin: str) -> None:
        shape = (len(OUTPUT_NAMES), config.grid.e_nodes, config.grid.de_nodes)
        if tables.shape != shape or not np.all(np.isfinite(tables)):
            raise PlannerError(f"compiled tables must be finite with shape {shape}")
        outs = config.outputs.as_tuple()
        span = as_span([(float(t.min()), float(t.max())) for t in tables])
        if any(not lo < hi for lo, hi in span):
            raise PlannerError(
                "an output is constant over the whole grid: its span cannot be mapped"
            )
        self._span = span
        self._ranges = as_span([o.range for o in outs])
        self._tables = tables.copy()
        self._tables.setflags(write=False)
        self._key = key
        self._origin = origin

        phys = map_to_range(tables.reshape(len(outs), -1).T, self._span, self._ranges)
        # Interleaved: node (i, j) holds its three values at 3 * (i * n_de + j).
        self._phys: list[float] = phys.reshape(-1).tolist()
        self._norm: list[float] = tables.reshape(len(outs), -1).T.reshape(-1).tolist()
        self._lims = tuple(v for r in self._ranges for v in r)

        (e_lo, e_hi), (de_lo, de_hi) = config.inputs.e.universe, config.inputs.de.universe
        self._e_lo, self._e_hi = float(e_lo), float(e_hi)
        self._de_lo, self._de_hi = float(de_lo), float(de_hi)
        self._e_nan = self._e_hi
        self._de_nan = 0.0 if de_lo <= 0.0 <= de_hi else 0.5 * (de_lo + de_hi)
        self._e_inv = (config.grid.e_nodes - 1) / (e_hi - e_lo)
        self._de_inv = (config.grid.de_nodes - 1) / (de_hi - de_lo)
        self._i_max = config.grid.e_nodes - 2
        self._j_max = config.grid.de_nodes - 2
        self._n_de = config.grid.de_nodes

    # -- properties -------------------------------------------------------------------

    @property
    def ranges(self) -> Span:
        """Physical ``(min, max)`` of ``k_a``, ``k_b``, ``zeta``."""
        return self._ranges

    @property
    def span(self) -> Span:
        """Attained normalized centroid ``(min, max)`` of each output over the grid."""
        return self._span

    @property
    def tables(self) -> FloatArray:
        """Read-only normalized centroid tables, ``(3, e_nodes, de_nodes)``."""
        return self._tables

    @property
    def cache_key(self) -> str:
        return self._key

    @property
    def origin(self) -> str:
        """``"compiled"`` or ``"disk"``: how this instance's tables were obtained."""
        return self._origin

    @property
    def nan_inputs(self) -> tuple[float, float]:
        """The ``(e, de)`` a NaN input is replaced with."""
        return (self._e_nan, self._de_nan)

    # -- evaluation -------------------------------------------------------------------

    def evaluate(self, e: float, de: float) -> FuzzyGains:
        """Gains in physical units at ``(e, de)``; any float in, finite in-range gains out."""
        lo = self._e_lo
        if e > lo:
            if e > self._e_hi:
                e = self._e_hi
        elif e <= lo:
            e = lo
        else:
            e = self._e_nan
        lo_d = self._de_lo
        if de > lo_d:
            if de > self._de_hi:
                de = self._de_hi
        elif de <= lo_d:
            de = lo_d
        else:
            de = self._de_nan
        u = (e - lo) * self._e_inv
        i = int(u)
        if i > self._i_max:
            i = self._i_max
        u -= i
        v = (de - lo_d) * self._de_inv
        j = int(v)
        if j > self._j_max:
            j = self._j_max
        v -= j
        t = self._phys
        k = 3 * (i * self._n_de + j)
        m = k + 3 * self._n_de
        a0 = t[k] + v * (t[k + 3] - t[k])
        a = a0 + u * (t[m] + v * (t[m + 3] - t[m]) - a0)
        b0 = t[k + 1] + v * (t[k + 4] - t[k + 1])
        b = b0 + u * (t[m + 1] + v * (t[m + 4] - t[m + 1]) - b0)
        c0 = t[k + 2] + v * (t[k + 5] - t[k + 2])
        c = c0 + u * (t[m + 2] + v * (t[m + 5] - t[m + 2]) - c0)
        a_lo, a_hi, b_lo, b_hi, c_lo, c_hi = self._lims
        if a > a_hi:
            a = a_hi
        elif a < a_lo:
            a = a_lo
        if b > b_hi:
            b = b_hi
        elif b < b_lo:
            b = b_lo
        if c > c_hi:
            c = c_hi
        elif c < c_lo:
            c = c_lo
        return FuzzyGains(a, b, c)

    def evaluate_normalized(self, e: float, de: float) -> tuple[float, float, float]:
        """The interpolated raw centroids (normalized universe), before the span mapping."""
        e = sanitize_input(e, self._e_lo, self._e_hi, self._e_nan)
        de = sanitize_input(de, self._de_lo, self._de_hi, self._de_nan)
        u = (e - self._e_lo) * self._e_inv
        i = min(int(u), self._i_max)
        u -= i
        v = (de - self._de_lo) * self._de_inv
        j = min(int(v), self._j_max)
        v -= j
        t = self._norm
        k = 3 * (i * self._n_de + j)
        m = k + 3 * self._n_de
        out = []
        for q in range(3):
            r0 = t[k + q] + v * (t[k + q + 3] - t[k + q])
            r1 = t[m + q] + v * (t[m + q + 3] - t[m + q])
            out.append(r0 + u * (r1 - r0))
        return (out[0], out[1], out[2])

    def evaluate_many(self, e: ArrayLike, de: ArrayLike) -> FloatArray:
        """Physical gains at many points, ``(n, 3)``: a loop over :meth:`evaluate`."""
        ea = np.asarray(e, dtype=np.float64).reshape(-1)
        da = np.asarray(de, dtype=np.float64).reshape(-1)
        ev = self.evaluate
        return np.array(
            [ev(x, y) for x, y in zip(ea.tolist(), da.tolist(), strict=True)], dtype=np.float64
        ).reshape(-1, 3)
