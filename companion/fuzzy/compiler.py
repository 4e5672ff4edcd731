"""The fuzzy gain scheduler's compiler: exact Mamdani inference, vectorized, on a grid.

Theory of operation
-------------------
:func:`compile_tables` evaluates the inference of a definition (:class:`FuzzyConfig`)
exactly, vectorized in numpy, on a grid of ``grid.e_nodes`` x ``grid.de_nodes`` nodes
spanning the two input universes (ends included), and returns the normalized centroid of
every output at every node, shape ``(3, e_nodes, de_nodes)`` in :data:`OUTPUT_NAMES` order.

To match skfuzzy (the reference, :mod:`companion.fuzzy.oracle`) to rounding, the centroid
reproduces what skfuzzy really does: before defuzzifying it inserts into the output
universe the points where each term's sampled membership function crosses its clip level,
then takes the exact centroid of the piecewise-linear aggregate over that refined universe
(per segment: trapezoid area and moment). Inputs are fuzzified by linear interpolation of
the sampled membership functions, rule firing is min, aggregation max.

Pure: a definition in, arrays out; no I/O, no clock, no global state. The default 201 x
201 grid takes about a second, which is why :mod:`companion.fuzzy.cache` keeps the tables
on disk. :data:`COMPILER_VERSION` is part of the cache key: bump it whenever the tables
would change for the same definition.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from companion.errors import PlannerError
from companion.fuzzy.definition import OUTPUT_NAMES, FuzzyConfig, InputVariable, OutputVariable

if TYPE_CHECKING:
    from numpy.typing import NDArray

    FloatArray = NDArray[np.float64]

__all__ = ["COMPILER_VERSION", "compile_tables"]

#: Bump when the compiled tables would change for the same definition (invalidates caches).
COMPILER_VERSION = "fuzzy-compiler-1"


def _fuzzify(var: InputVariable, values: FloatArray) -> FloatArray:
    """Membership of each value in each term, ``(n, terms)``, as skfuzzy computes it."""
    x = var.sample_points()
    mf = var.sampled_terms()
    return np.stack([np.interp(values, x, m, left=0.0, right=0.0) for m in mf], axis=1)


def _term_cuts(
    mu_e: FloatArray, mu_de: FloatArray, table: NDArray[np.intp], n_terms: int
) -> FloatArray:
    """Clip level of each output term: max over its rules of min(mu_e, mu_de)."""
    firing = np.minimum(mu_e[:, :, None], mu_de[:, None, :]).reshape(mu_e.shape[0], -1)
    flat = table.reshape(-1)
    cuts = np.zeros((mu_e.shape[0], n_terms))
    for k in range(n_terms):
        sel = flat == k
        if np.any(sel):
            cuts[:, k] = np.max(firing[:, sel], axis=1)
    return cuts


def _crossings(x: FloatArray, m: FloatArray, cuts: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Where a unimodal sampled term ``m`` crosses each clip level (rising, falling side).

    The points skfuzzy inserts (``_interp_universe_fast``): on the interval where
    ``m >= cut`` changes truth value, linearly interpolated. NaN where there is none.
    """
    n = m.size
    peak = int(np.argmax(m))
    rising = m[: peak + 1]
    falling_rev = m[peak:][::-1]
    if np.any(np.diff(rising) < 0.0) or np.any(np.diff(falling_rev) < 0.0):
        raise PlannerError("sampled membership function is not unimodal")
    active = cuts > 0.0  # a zero cut adds only points that are already samples

    j = np.searchsorted(rising, cuts, side="left")  # first sample >= cut on the rising side
    ok_r = active & (j >= 1) & (j <= peak)
    i_r = np.clip(j - 1, 0, n - 2)
    n_ge = falling_rev.size - np.searchsorted(falling_rev, cuts, side="left")
    i_f = peak + n_ge - 1  # last sample >= cut on the falling side
    ok_f = active & (n_ge >= 1) & (i_f <= n - 2)
    i_f = np.clip(i_f, 0, n - 2)

    def point(i: NDArray[np.intp], ok: NDArray[np.bool_]) -> FloatArray:
        dm = m[i + 1] - m[i]
        safe = np.where(ok, dm, 1.0)
        p = x[i] + (cuts - m[i]) * (x[i + 1] - x[i]) / safe
        return np.where(ok, p, np.nan)

    return point(i_r, ok_r), point(i_f, ok_f)


def _segments(
    xa: FloatArray, ya: FloatArray, xb: FloatArray, yb: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Area and moment x area of the trapezoids under the segments (xa, ya)-(xb, yb).

    skfuzzy's ``centroid`` formula per segment, written so that it needs no division:
    area = dx (ya + yb) / 2, moment x area = dx ((ya + yb) xa + dx (ya + 2 yb) / 3) / 2.
    """
    dx = xb - xa
    s = ya + yb
    return 0.5 * dx * s, 0.5 * dx * (s * xa + dx * (ya + 2.0 * yb) / 3.0)


class _OutputKernel:
    """Precomputed pieces of one output's clipped-centroid evaluation."""

    def __init__(self, var: OutputVariable) -> None:
        self.x = var.sample_points()
        self.mf = var.sampled_terms()
        self.table = var.rule_indices()
        x = self.x
        dx = np.diff(x)
        zero = np.zeros(1)
        # Plain polyline over the samples: sum of _segments() as two dot products.
        left = np.concatenate([dx, zero])  # segment starting at sample j
        right = np.concatenate([zero, dx])  # segment ending at sample j
        x_left = np.concatenate([x[:-1], zero])
        x_prev = np.concatenate([zero, x[:-1]])
        self.w_area = 0.5 * (left + right)
        self.w_moment = 0.5 * left * (x_left + left / 3.0) + 0.5 * right * (
            x_prev + 2.0 * right / 3.0
        )
        nz = [np.flatnonzero(m > 0.0) for m in self.mf]
        self.support = [slice(int(i[0]), int(i[-1]) + 1) for i in nz]

    def centroid(self, cuts: FloatArray) -> FloatArray:
        """Centroid of max_k min(cut_k, term_k) for each row of ``cuts`` (``(n, terms)``).

        skfuzzy refines the output universe with the points where each term crosses its
        cut, then integrates the piecewise-linear aggregate exactly. Here: the integral over
        the plain samples, corrected on the intervals that contain inserted points.
        """
        x, mf = self.x, self.mf
        n_rows, n_x = cuts.shape[0], x.size
        agg = np.zeros((n_rows, n_x))
        pts_list: list[FloatArray] = []
        for k in range(mf.shape[0]):
            cut = cuts[:, k : k + 1]
            sup = self.support[k]
            view = agg[:, sup]
            np.maximum(view, np.minimum(mf[k][sup][None, :], cut), out=view)
            up, down = _crossings(x, mf[k], cuts[:, k])
            pts_list.extend((up, down))
        area = agg @ self.w_area
        moment = agg @ self.w_moment

        pts = np.sort(np.stack(pts_list, axis=1), axis=1)  # NaN (no point) sorts last
        valid = ~np.isnan(pts)
        pts = np.where(valid, pts, x[0])
        y_pts = np.zeros_like(pts)
        for k in range(mf.shape[0]):
            vals = np.interp(pts, x, mf[k], left=0.0, right=0.0)
            np.maximum(y_pts, np.minimum(vals, cuts[:, k : k + 1]), out=y_pts)
        iv = np.clip(np.searchsorted(x, pts, side="right") - 1, 0, n_x - 2)
        rows = np.arange(n_rows)[:, None]
        x_lo, x_hi = x[iv], x[iv + 1]
        y_lo, y_hi = agg[rows, iv], agg[rows, iv + 1]

        prev_same = np.zeros_like(valid)
        prev_same[:, 1:] = valid[:, 1:] & valid[:, :-1] & (iv[:, 1:] == iv[:, :-1])
        next_same = np.zeros_like(valid)
        next_same[:, :-1] = prev_same[:, 1:]
        first = valid & ~prev_same
        last = valid & ~next_same
        xl = np.where(prev_same, np.roll(pts, 1, axis=1), x_lo)
        yl = np.where(prev_same, np.roll(y_pts, 1, axis=1), y_lo)

        a_l, m_l = _segments(xl, yl, pts, y_pts)  # from the left neighbour to the point
        a_r, m_r = _segments(pts, y_pts, x_hi, y_hi)  # from the last point to the sample
        a_p, m_p = _segments(x_lo, y_lo, x_hi, y_hi)  # the plain segment it replaces
        area = area + np.sum(
            np.where(valid, a_l, 0.0) + np.where(last, a_r, 0.0) - np.where(first, a_p, 0.0),
            axis=1,
        )
        moment = moment + np.sum(
            np.where(valid, m_l, 0.0) + np.where(last, m_r, 0.0) - np.where(first, m_p, 0.0),
            axis=1,
        )
        result: FloatArray = moment / np.fmax(area, np.finfo(np.float64).eps)
        return result


def _mamdani(config: FuzzyConfig, e: FloatArray, de: FloatArray, chunk: int = 2048) -> FloatArray:
    """Exact normalized centroids of all outputs at the points ``(e, de)``: ``(n, 3)``."""
    kernels = [_OutputKernel(o) for o in config.outputs.as_tuple()]
    result = np.empty((e.size, len(kernels)))
    for start in range(0, e.size, chunk):
        sl = slice(start, start + chunk)
        mu_e = _fuzzify(config.inputs.e, e[sl])
        mu_de = _fuzzify(config.inputs.de, de[sl])
        for col, kern in enumerate(kernels):
            cuts = _term_cuts(mu_e, mu_de, kern.table, kern.mf.shape[0])
            result[sl, col] = kern.centroid(cuts)
    return result


def _grid_axes(config: FuzzyConfig) -> tuple[FloatArray, FloatArray]:
    e_lo, e_hi = config.inputs.e.universe
    de_lo, de_hi = config.inputs.de.universe
    return (
        np.linspace(e_lo, e_hi, config.grid.e_nodes),
        np.linspace(de_lo, de_hi, config.grid.de_nodes),
    )


def compile_tables(config: FuzzyConfig) -> FloatArray:
    """Normalized centroid tables on the grid, shape ``(3, e_nodes, de_nodes)``."""
    ge, gde = _grid_axes(config)
    E, D = np.meshgrid(ge, gde, indexing="ij")
    flat = _mamdani(config, E.reshape(-1), D.reshape(-1))
    return np.ascontiguousarray(flat.T.reshape(len(OUTPUT_NAMES), ge.size, gde.size))
