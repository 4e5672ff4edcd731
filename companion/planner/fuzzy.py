"""The FPID-APFM fuzzy gain scheduler: definition, skfuzzy oracle and compiled tables.

Theory of operation
-------------------
Inputs (paper section 4, Fig. 2): ``e``, the normalized tracking-error magnitude (universe
[0, 1] by default), and ``de``, its normalized rate (universe [-1, 1]; negative means the
vehicle converges to its path). Outputs: ``k_a`` (attractive gain, plays k_p), ``k_b``
(repulsive gain, plays k_i) and ``zeta`` (damping ratio, plays k_d), each defuzzified on a
normalized universe and then mapped onto a physical ``range``.

The system is a Mamdani FIS given entirely as data (:class:`FuzzyConfig`, loaded from
``configs/fuzzy/default.toml``): universes and their sample counts, the membership
functions of every term (``trimf``, ``trapmf``, ``gaussmf``), and one rule table per output
(rows = ``e`` terms, columns = ``de`` terms, each cell names a consequent term). Inference:
input memberships by linear interpolation of the sampled membership functions, rule firing
= min (AND), implication = clip, aggregation = max, defuzzification = centroid.

:class:`SkfuzzyOracle` builds that very system with ``skfuzzy.control`` and is the
reference (one skfuzzy ``Rule`` per consequent term, ORing its cells: the same system as
one rule per cell, and far cheaper to assemble; array inputs give one vectorized
``compute`` that equals the scalar calls). :func:`compile_fis` evaluates the same inference
exactly, vectorized in numpy, on a grid of ``grid.e_nodes`` x ``grid.de_nodes`` nodes. To
match skfuzzy to rounding, the centroid reproduces what skfuzzy really does: before
defuzzifying it inserts into the output universe the points where each term's sampled
membership function crosses its clip level, then takes the exact centroid of the
piecewise-linear aggregate over that refined universe (per segment: trapezoid area and
moment). At run time :class:`CompiledFis` interpolates the tables bilinearly, in plain
Python floats over flat lists (about 1.5 us per call).

Span mapping: a Mamdani centroid never reaches the ends of its universe (about 0.06-0.94
on [0, 1]), so the span actually attained over the grid, ``[c_min, c_max]``, is mapped
linearly onto the physical ``[min, max]`` and the result saturated. The oracle is given the
same span so that both are comparable. Inputs outside their universe are clipped; a NaN
``e`` is taken as the universe's top (1: "far from the path", which keeps ``k_b`` high) and
a NaN ``de`` as the middle of its universe (0: neither converging nor diverging); +-inf
clip like any other out-of-range value. Outputs are therefore always finite and in range.

Cache: compiling the default 201 x 201 grid takes about a second, so the tables are
cached on disk in ``$XDG_CACHE_HOME/fpid-apfm/`` (or ``~/.cache/fpid-apfm/``, or the
``cache_dir`` argument) under a key that hashes the canonical definition with
:data:`COMPILER_VERSION`. A corrupt or unreadable file is recompiled and rewritten, never
fatal; writes go to a temporary file that is renamed into place. An in-process memo makes
one definition compile (or load) once per process. Compiling is the only I/O here;
evaluation does none.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import math
import os
import tempfile
import threading
import time
import warnings
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

import numpy as np
from pydantic import Field, ValidationInfo, field_validator

from companion.config import StrictModel, config_dir, load_toml_model
from companion.errors import PlannerError

if TYPE_CHECKING:
    from collections.abc import Sequence

    from numpy.typing import ArrayLike, NDArray

    FloatArray = NDArray[np.float64]

__all__ = [
    "COMPILER_VERSION",
    "OUTPUT_NAMES",
    "CompiledFis",
    "FuzzyConfig",
    "FuzzyGains",
    "GridSettings",
    "InputVariable",
    "Inputs",
    "MembershipTerm",
    "OutputVariable",
    "Outputs",
    "SkfuzzyOracle",
    "Span",
    "benchmark_fuzzy",
    "cache_key",
    "clear_compile_memo",
    "compile_fis",
    "default_cache_dir",
    "load_fuzzy_config",
    "max_error_fraction",
]

_log = logging.getLogger(__name__)

#: Bump when the compiled tables would change for the same definition (invalidates caches).
COMPILER_VERSION = "fuzzy-compiler-1"

#: Output order in tables, spans and :meth:`SkfuzzyOracle.evaluate_many` columns.
OUTPUT_NAMES: tuple[str, str, str] = ("k_a", "k_b", "zeta")

#: One ``(low, high)`` pair per output, in :data:`OUTPUT_NAMES` order.
Span = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]

_PARAM_COUNT = {"trimf": 3, "trapmf": 4, "gaussmf": 2}
_PARAM_NAMES = {"trimf": "a <= b <= c", "trapmf": "a <= b <= c <= d", "gaussmf": "mean, sigma"}


# --------------------------------------------------------------------------------------
# Definition (pydantic)
# --------------------------------------------------------------------------------------


def _check_interval(value: tuple[float, float], what: str) -> tuple[float, float]:
    lo, hi = value
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{what} bounds must be finite, got [{lo}, {hi}]")
    if not lo < hi:
        raise ValueError(f"{what} needs min < max, got min {lo} >= max {hi}")
    return value


class MembershipTerm(StrictModel):
    """One linguistic term: a name and its membership function.

    ``trimf``: ``params = [a, b, c]``, a <= b <= c, a < c (a == b or b == c is a shoulder).
    ``trapmf``: ``[a, b, c, d]``, a <= b <= c <= d, a < d. ``gaussmf``: ``[mean, sigma]``,
    sigma > 0.
    """

    name: str = Field(pattern=r"^[A-Za-z][A-Za-z0-9_]*$", max_length=16)
    mf: Literal["trimf", "trapmf", "gaussmf"]
    params: tuple[float, ...]

    @field_validator("params")
    @classmethod
    def _check_params(cls, value: tuple[float, ...], info: ValidationInfo) -> tuple[float, ...]:
        mf = info.data.get("mf")
        if mf is None:
            return value
        n = _PARAM_COUNT[mf]
        if len(value) != n:
            raise ValueError(f"{mf} takes {n} parameters ({_PARAM_NAMES[mf]}), got {len(value)}")
        if not all(math.isfinite(p) for p in value):
            raise ValueError(f"{mf} parameters must be finite")
        if mf == "gaussmf":
            if not value[1] > 0.0:
                raise ValueError(f"gaussmf sigma must be > 0, got {value[1]}")
        else:
            if any(a > b for a, b in itertools.pairwise(value)):
                raise ValueError(f"{mf} parameters must be sorted ({_PARAM_NAMES[mf]})")
            if not value[0] < value[-1]:
                raise ValueError(f"{mf} has zero width (first == last parameter)")
        return value

    @property
    def center(self) -> float:
        """Where the membership function peaks (middle of the plateau for ``trapmf``)."""
        p = self.params
        if self.mf == "trimf":
            return p[1]
        if self.mf == "trapmf":
            return 0.5 * (p[1] + p[2])
        return p[0]

    def evaluate(self, x: ArrayLike) -> FloatArray:
        """Membership degree at the points ``x`` (the same formulas as skfuzzy's)."""
        xs = np.atleast_1d(np.asarray(x, dtype=np.float64))
        p = self.params
        if self.mf == "gaussmf":
            mean, sigma = p
            return np.exp(-((xs - mean) ** 2) / (2.0 * sigma * sigma))
        if self.mf == "trimf":
            a, b, c = p
            d = c
            c = b
        else:
            a, b, c, d = p
        y = np.zeros_like(xs)
        if a != b:
            rising = (xs > a) & (xs < b)
            y[rising] = (xs[rising] - a) / (b - a)
        if c != d:
            falling = (xs > c) & (xs < d)
            y[falling] = (d - xs[falling]) / (d - c)
        y[(xs >= b) & (xs <= c)] = 1.0
        return y


class _Variable(StrictModel):
    """A fuzzy variable: universe, its sampling, and its terms from low to high."""

    universe: tuple[float, float]
    samples: int = Field(ge=11, le=10001)
    terms: tuple[MembershipTerm, ...] = Field(min_length=2, max_length=15)

    @field_validator("universe")
    @classmethod
    def _check_universe(cls, value: tuple[float, float]) -> tuple[float, float]:
        return _check_interval(value, "universe")

    @field_validator("terms")
    @classmethod
    def _check_terms(
        cls, value: tuple[MembershipTerm, ...], info: ValidationInfo
    ) -> tuple[MembershipTerm, ...]:
        names = [t.name for t in value]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"term names must be unique, repeated: {', '.join(dupes)}")
        universe = info.data.get("universe")
        if universe is not None:
            lo, hi = universe
            for i, t in enumerate(value):
                if t.mf == "gaussmf":
                    mean, sigma = t.params
                    if not lo <= mean <= hi:
                        raise ValueError(
                            f"terms[{i}] ({t.name}): gaussmf mean {mean} outside the "
                            f"universe [{lo}, {hi}]"
                        )
                    if sigma > hi - lo:
                        raise ValueError(
                            f"terms[{i}] ({t.name}): gaussmf sigma {sigma} wider than the "
                            f"universe ({hi - lo})"
                        )
                elif not all(lo <= p <= hi for p in t.params):
                    raise ValueError(
                        f"terms[{i}] ({t.name}): {t.mf} parameters {list(t.params)} outside "
                        f"the universe [{lo}, {hi}]"
                    )
        centers = [t.center for t in value]
        for i in range(1, len(value)):
            if not centers[i - 1] < centers[i]:
                raise ValueError(
                    f"terms must be listed from low to high: terms[{i}] ({value[i].name}) "
                    f"peaks at {centers[i]}, not above terms[{i - 1}] ({value[i - 1].name}) "
                    f"at {centers[i - 1]}"
                )
        return value

    def sample_points(self) -> FloatArray:
        """The sampled universe (``samples`` evenly spaced points, ends included)."""
        lo, hi = self.universe
        return np.linspace(lo, hi, self.samples)

    def sampled_terms(self) -> FloatArray:
        """Membership of every term at every sample point, shape ``(terms, samples)``."""
        x = self.sample_points()
        return np.stack([t.evaluate(x) for t in self.terms])

    def term_index(self, name: str) -> int:
        for i, t in enumerate(self.terms):
            if t.name == name:
                return i
        raise KeyError(name)


class InputVariable(_Variable):
    """An antecedent. Its terms must cover the universe (some membership > 0 everywhere)."""

    @field_validator("terms")
    @classmethod
    def _check_coverage(
        cls, value: tuple[MembershipTerm, ...], info: ValidationInfo
    ) -> tuple[MembershipTerm, ...]:
        universe = info.data.get("universe")
        samples = info.data.get("samples")
        if universe is None or samples is None:
            return value
        x = np.linspace(universe[0], universe[1], samples)
        cover = np.max(np.stack([t.evaluate(x) for t in value]), axis=0)
        holes = np.flatnonzero(cover <= 0.0)
        if holes.size:
            raise ValueError(
                f"terms leave the universe uncovered (no membership > 0) at "
                f"{holes.size} samples, first at {x[holes[0]]:.6g}"
            )
        return value


class OutputVariable(_Variable):
    """A consequent: its terms, its physical range and its rule table.

    ``rules[i][j]`` names the term this output takes when ``e`` is its term ``i`` and ``de``
    is its term ``j``.
    """

    range: tuple[float, float]
    unit: str = ""
    rules: tuple[tuple[str, ...], ...]

    @field_validator("range")
    @classmethod
    def _check_range(cls, value: tuple[float, float]) -> tuple[float, float]:
        return _check_interval(value, "range")

    @field_validator("terms")
    @classmethod
    def _check_area(
        cls, value: tuple[MembershipTerm, ...], info: ValidationInfo
    ) -> tuple[MembershipTerm, ...]:
        universe = info.data.get("universe")
        samples = info.data.get("samples")
        if universe is None or samples is None:
            return value
        x = np.linspace(universe[0], universe[1], samples)
        for i, t in enumerate(value):
            if not np.max(t.evaluate(x)) > 0.0:
                raise ValueError(
                    f"terms[{i}] ({t.name}) is zero at every sample: widen it or raise samples"
                )
        return value

    @field_validator("rules")
    @classmethod
    def _check_rule_terms(
        cls, value: tuple[tuple[str, ...], ...], info: ValidationInfo
    ) -> tuple[tuple[str, ...], ...]:
        if not value:
            raise ValueError("the rule table is empty")
        width = len(value[0])
        for i, row in enumerate(value):
            if len(row) != width:
                raise ValueError(
                    f"rules[{i}] has {len(row)} cells but rules[0] has {width}: "
                    "the table must be rectangular"
                )
        terms = info.data.get("terms")
        if terms is not None:
            known = [t.name for t in terms]
            for i, row in enumerate(value):
                for j, cell in enumerate(row):
                    if cell not in known:
                        raise ValueError(
                            f"rules[{i}][{j}] = {cell!r} is not a term of this output "
                            f"(terms: {', '.join(known)})"
                        )
        return value

    def rule_indices(self) -> NDArray[np.intp]:
        """The rule table as term indices, shape ``(e terms, de terms)``."""
        return np.array([[self.term_index(c) for c in row] for row in self.rules], dtype=np.intp)


class Inputs(StrictModel):
    e: InputVariable
    de: InputVariable


class Outputs(StrictModel):
    k_a: OutputVariable
    k_b: OutputVariable
    zeta: OutputVariable

    def as_tuple(self) -> tuple[OutputVariable, OutputVariable, OutputVariable]:
        return (self.k_a, self.k_b, self.zeta)


class GridSettings(StrictModel):
    """Nodes of the compiled table over ``e`` and over ``de`` (ends included)."""

    e_nodes: int = Field(ge=3, le=2001)
    de_nodes: int = Field(ge=3, le=2001)


class FuzzyConfig(StrictModel):
    """The whole gain scheduler: inputs, outputs with their rule tables, compile grid."""

    grid: GridSettings
    inputs: Inputs
    outputs: Outputs

    @field_validator("outputs")
    @classmethod
    def _check_table_shapes(cls, value: Outputs, info: ValidationInfo) -> Outputs:
        inputs = info.data.get("inputs")
        if inputs is None:
            return value
        n_e, n_de = len(inputs.e.terms), len(inputs.de.terms)
        for name, out in zip(OUTPUT_NAMES, value.as_tuple(), strict=True):
            rows, cols = len(out.rules), len(out.rules[0])
            if rows != n_e:
                raise ValueError(
                    f"outputs.{name}.rules has {rows} rows but inputs.e has {n_e} terms "
                    "(one row per e term)"
                )
            if cols != n_de:
                raise ValueError(
                    f"outputs.{name}.rules has {cols} columns but inputs.de has {n_de} "
                    "terms (one column per de term)"
                )
        return value


def load_fuzzy_config(path: Path | str | None = None) -> FuzzyConfig:
    """Load a gain-scheduler definition; ``None`` loads ``configs/fuzzy/default.toml``.

    Raises :class:`~companion.errors.ConfigError` naming the field, the value and the rule.
    """
    p = config_dir() / "fuzzy" / "default.toml" if path is None else Path(path)
    return load_toml_model(FuzzyConfig, p)


# --------------------------------------------------------------------------------------
# Exact vectorized Mamdani evaluation (the compiler)
# --------------------------------------------------------------------------------------


class FuzzyGains(NamedTuple):
    """Scheduled gains in physical units, each saturated to its configured range."""

    k_a: float  # attractive gain [1/s^2]
    k_b: float  # repulsive gain [m^4/s^2]
    zeta: float  # damping ratio [-]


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


def _compile_tables(config: FuzzyConfig) -> FloatArray:
    """Normalized centroid tables on the grid, shape ``(3, e_nodes, de_nodes)``."""
    ge, gde = _grid_axes(config)
    E, D = np.meshgrid(ge, gde, indexing="ij")
    flat = _mamdani(config, E.reshape(-1), D.reshape(-1))
    return np.ascontiguousarray(flat.T.reshape(len(OUTPUT_NAMES), ge.size, gde.size))


def _sanitize(value: float, lo: float, hi: float, nan_value: float) -> float:
    """The input policy shared by the compiled form and the oracle."""
    if value > lo:
        return hi if value > hi else float(value)
    if value <= lo:
        return lo
    return nan_value  # NaN


def _as_span(pairs: Sequence[tuple[float, float]]) -> Span:
    if len(pairs) != len(OUTPUT_NAMES):
        raise PlannerError(f"need one (low, high) pair per output, got {len(pairs)}")
    a, b, c = pairs
    return ((float(a[0]), float(a[1])), (float(b[0]), float(b[1])), (float(c[0]), float(c[1])))


def _map_to_range(c: FloatArray, span: Span, ranges: Span) -> FloatArray:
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
        span = _as_span([(float(t.min()), float(t.max())) for t in tables])
        if any(not lo < hi for lo, hi in span):
            raise PlannerError(
                "an output is constant over the whole grid: its span cannot be mapped"
            )
        self._span = span
        self._ranges = _as_span([o.range for o in outs])
        self._tables = tables.copy()
        self._tables.setflags(write=False)
        self._key = key
        self._origin = origin

        phys = _map_to_range(tables.reshape(len(outs), -1).T, self._span, self._ranges)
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
        e = _sanitize(e, self._e_lo, self._e_hi, self._e_nan)
        de = _sanitize(de, self._de_lo, self._de_hi, self._de_nan)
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


# --------------------------------------------------------------------------------------
# Cache
# --------------------------------------------------------------------------------------

_MEMO: dict[str, CompiledFis] = {}
_MEMO_LOCK = threading.Lock()


def cache_key(config: FuzzyConfig) -> str:
    """SHA-256 of the canonical definition and :data:`COMPILER_VERSION`."""
    canonical = json.dumps(
        {"compiler": COMPILER_VERSION, "definition": config.model_dump(mode="json")},
        sort_keys=True,
        separators=(",", ":"),
        allow_nan=False,
    )
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()


def default_cache_dir() -> Path | None:
    """``$XDG_CACHE_HOME/fpid-apfm`` or ``~/.cache/fpid-apfm``; ``None`` without a home."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    if xdg and Path(xdg).is_absolute():
        return Path(xdg) / "fpid-apfm"
    try:
        return Path.home() / ".cache" / "fpid-apfm"
    except RuntimeError:
        return None


def clear_compile_memo() -> None:
    """Forget the in-process memo (the next :func:`compile_fis` goes to disk or compiles)."""
    with _MEMO_LOCK:
        _MEMO.clear()


def _cache_path(cache_dir: Path, key: str) -> Path:
    return cache_dir / f"fis-{key}.npz"


def _load_cached(path: Path, key: str, shape: tuple[int, ...]) -> FloatArray | None:
    """The cached tables, or ``None`` if the file is missing, corrupt or not ours."""
    try:
        with np.load(path, allow_pickle=False) as data:
            stored_key = str(data["key"][()])
            tables = np.array(data["tables"], dtype=np.float64)
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        _log.warning("fuzzy cache %s unreadable (%s): recompiling", path, exc)
        return None
    if stored_key != key or tables.shape != shape or not np.all(np.isfinite(tables)):
        _log.warning("fuzzy cache %s does not match its definition: recompiling", path)
        return None
    return tables


def _store_cached(path: Path, key: str, tables: FloatArray) -> None:
    """Write atomically (temporary file in the same folder, then rename); never raise."""
    tmp: str | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".fis-", suffix=".tmp")
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, key=np.array(key), tables=tables)
            fh.flush()
            os.fsync(fh.fileno())
        Path(tmp).replace(path)
        tmp = None
    except OSError as exc:
        _log.warning("fuzzy cache %s not written (%s)", path, exc)
    finally:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)


def compile_fis(
    config: FuzzyConfig, *, cache_dir: Path | None = None, use_cache: bool = True
) -> CompiledFis:
    """The compiled scheduler for ``config``: memo, else disk cache, else compile (and store).

    ``use_cache=False`` always compiles afresh and touches neither the memo nor the disk.
    """
    key = cache_key(config)
    shape = (len(OUTPUT_NAMES), config.grid.e_nodes, config.grid.de_nodes)
    if not use_cache:
        return CompiledFis(
            config=config, tables=_compile_tables(config), key=key, origin="compiled"
        )
    with _MEMO_LOCK:
        hit = _MEMO.get(key)
        if hit is not None:
            return hit
        folder = cache_dir if cache_dir is not None else default_cache_dir()
        path = _cache_path(folder, key) if folder is not None else None
        tables = _load_cached(path, key, shape) if path is not None else None
        if tables is not None:
            fis = CompiledFis(config=config, tables=tables, key=key, origin="disk")
        else:
            tables = _compile_tables(config)
            fis = CompiledFis(config=config, tables=tables, key=key, origin="compiled")
            if path is not None:
                _store_cached(path, key, tables)
        _MEMO[key] = fis
        return fis


# --------------------------------------------------------------------------------------
# The reference: scikit-fuzzy
# --------------------------------------------------------------------------------------


class SkfuzzyOracle:
    """The same system built with ``skfuzzy.control``: the reference the tables are checked on.

    ``span`` is the compiled form's attained span (:attr:`CompiledFis.span`), so that both
    map centroids onto the physical ranges identically. Inputs get the same clip/NaN policy.

    By default the rules of one output that share a consequent term are one skfuzzy
    ``Rule`` whose antecedent ORs the cells' ``e & de``; OR is ``fmax`` like the
    accumulation, so this is the same system as one rule per cell
    (``rule_per_cell=True``), which skfuzzy needs seconds to assemble (its ``addrule`` is
    quadratic) and computes about 4x slower. Tests and benchmarks only: tens of ms per
    scalar call.
    """

    def __init__(
        self,
        config: FuzzyConfig,
        span: Sequence[tuple[float, float]],
        *,
        rule_per_cell: bool = False,
    ) -> None:
        from skfuzzy import control as ctrl  # noqa: PLC0415 - heavy, and only the oracle needs it
        from skfuzzy import membership as mfs  # noqa: PLC0415

        def sampled(term: MembershipTerm, x: FloatArray) -> Any:
            if term.mf == "trimf":
                return mfs.trimf(x, list(term.params))
            if term.mf == "trapmf":
                return mfs.trapmf(x, list(term.params))
            return mfs.gaussmf(x, term.params[0], term.params[1])

        self._config = config
        self._span = _as_span(span)
        self._ranges = _as_span([o.range for o in config.outputs.as_tuple()])
        e_var, de_var = config.inputs.e, config.inputs.de
        ant_e = ctrl.Antecedent(e_var.sample_points(), "e")
        ant_de = ctrl.Antecedent(de_var.sample_points(), "de")
        for ant, var in ((ant_e, e_var), (ant_de, de_var)):
            x = var.sample_points()
            for t in var.terms:
                ant[t.name] = sampled(t, x)
        rules: list[Any] = []
        for name, out in zip(OUTPUT_NAMES, config.outputs.as_tuple(), strict=True):
            con = ctrl.Consequent(out.sample_points(), name, defuzzify_method="centroid")
            x = out.sample_points()
            cells: dict[str, list[Any]] = {}
            for i, row in enumerate(out.rules):
                for j, cell in enumerate(row):
                    both = ant_e[e_var.terms[i].name] & ant_de[de_var.terms[j].name]
                    cells.setdefault(cell, []).append(both)
            for t in out.terms:
                # A term no rule names is skipped by skfuzzy's scalar defuzzifier, and
                # crashes its array path (0.5: ``None[idx]``): leaving it out is the same
                # system.
                if t.name in cells:
                    con[t.name] = sampled(t, x)
            for term_name, antecedents in cells.items():
                if rule_per_cell:
                    rules.extend(
                        ctrl.Rule(a, con[term_name], label=f"{name}_{term_name}_{n}")
                        for n, a in enumerate(antecedents)
                    )
                else:
                    either = antecedents[0]
                    for a in antecedents[1:]:
                        either = either | a
                    rules.append(ctrl.Rule(either, con[term_name], label=f"{name}_{term_name}"))
        self._system = ctrl.ControlSystem(rules)
        self._simulation = ctrl.ControlSystemSimulation
        self._scalar = ctrl.ControlSystemSimulation(self._system, cache=False)
        lo, hi = de_var.universe
        self._nan = (e_var.universe[1], 0.0 if lo <= 0.0 <= hi else 0.5 * (lo + hi))

    @property
    def n_rules(self) -> int:
        """How many skfuzzy ``Rule`` objects the system holds."""
        return sum(1 for _ in self._system.rules)

    def _clean(self, e: float, de: float) -> tuple[float, float]:
        (e_lo, e_hi), (d_lo, d_hi) = self._config.inputs.e.universe, self._config.inputs.de.universe
        return _sanitize(e, e_lo, e_hi, self._nan[0]), _sanitize(de, d_lo, d_hi, self._nan[1])

    def compute_normalized(self, e: float, de: float) -> tuple[float, float, float]:
        """One scalar ``ControlSystemSimulation.compute``: the raw centroids."""
        ce, cde = self._clean(e, de)
        sim = self._scalar
        sim.input["e"] = ce
        sim.input["de"] = cde
        with warnings.catch_warnings():
            # skfuzzy 0.5 passes ``out`` positionally to np.maximum (NumPy 2 deprecation).
            warnings.simplefilter("ignore", DeprecationWarning)
            sim.compute()
        return (
            float(sim.output["k_a"]),
            float(sim.output["k_b"]),
            float(sim.output["zeta"]),
        )

    def evaluate(self, e: float, de: float) -> FuzzyGains:
        c = np.array([self.compute_normalized(e, de)])
        g = _map_to_range(c, self._span, self._ranges)[0]
        return FuzzyGains(float(g[0]), float(g[1]), float(g[2]))

    def evaluate_many_normalized(self, e: ArrayLike, de: ArrayLike) -> FloatArray:
        """Raw centroids at many points, ``(n, 3)``, with one array ``compute``."""
        ea = np.asarray(e, dtype=np.float64).reshape(-1)
        da = np.asarray(de, dtype=np.float64).reshape(-1)
        if ea.shape != da.shape:
            raise PlannerError(f"e and de differ in shape: {ea.shape} vs {da.shape}")
        clean = [self._clean(x, y) for x, y in zip(ea.tolist(), da.tolist(), strict=True)]
        # A fresh simulation per call: skfuzzy warns when an array input changes shape.
        sim = self._simulation(self._system, cache=False)
        sim.input["e"] = np.array([c[0] for c in clean])
        sim.input["de"] = np.array([c[1] for c in clean])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            sim.compute()
        return np.stack(
            [np.asarray(sim.output[n], dtype=np.float64).reshape(-1) for n in OUTPUT_NAMES],
            axis=1,
        )

    def evaluate_many(self, e: ArrayLike, de: ArrayLike) -> FloatArray:
        """Physical gains at many points, ``(n, 3)`` columns ``k_a, k_b, zeta``."""
        return _map_to_range(self.evaluate_many_normalized(e, de), self._span, self._ranges)


# --------------------------------------------------------------------------------------
# Benchmark
# --------------------------------------------------------------------------------------


def _random_inputs(config: FuzzyConfig, n: int, seed: int) -> tuple[FloatArray, FloatArray]:
    rng = np.random.default_rng(seed)
    (e_lo, e_hi), (d_lo, d_hi) = config.inputs.e.universe, config.inputs.de.universe
    return rng.uniform(e_lo, e_hi, n), rng.uniform(d_lo, d_hi, n)


def max_error_fraction(
    fis: CompiledFis, oracle: SkfuzzyOracle, e: FloatArray, de: FloatArray
) -> tuple[float, float, float]:
    """Max |compiled - oracle| at the points, as a fraction of each output's range."""
    ref = oracle.evaluate_many(e, de)
    got = fis.evaluate_many(e, de)
    widths = np.array([hi - lo for lo, hi in fis.ranges])
    err = np.max(np.abs(got - ref), axis=0) / widths
    return (float(err[0]), float(err[1]), float(err[2]))


def _time_per_call(fn: Any, args: Sequence[tuple[float, float]], repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for a, b in args:
            fn(a, b)
        best = min(best, time.perf_counter() - t0)
    return best / len(args)


def benchmark_fuzzy(
    config: FuzzyConfig, *, n_points: int = 1000, n_timed_skfuzzy: int = 30, seed: int = 0
) -> dict[str, float]:
    """Speed and accuracy of the compiled scheduler against skfuzzy.

    ``fuzzy_skfuzzy_us``: mean of ``n_timed_skfuzzy`` scalar ``compute`` calls (distinct
    points). ``fuzzy_compiled_us``: best of 5 runs of 20,000 :meth:`CompiledFis.evaluate`
    calls. ``fuzzy_max_err``: max over outputs of the max error at ``n_points`` random
    points, as a fraction of the range (also per output). Compile and cache-load times are
    measured cold (no memo, no disk) and warm (from a freshly written file).
    """
    t0 = time.perf_counter()
    fis = compile_fis(config, use_cache=False)
    cold_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="fpid-fuzzy-bench-") as tmp:
        path = _cache_path(Path(tmp), fis.cache_key)
        _store_cached(path, fis.cache_key, fis.tables)
        t0 = time.perf_counter()
        tables = _load_cached(path, fis.cache_key, fis.tables.shape)
        assert tables is not None
        CompiledFis(config=config, tables=tables, key=fis.cache_key, origin="disk")
        warm_s = time.perf_counter() - t0

    oracle = SkfuzzyOracle(config, fis.span)
    e, de = _random_inputs(config, max(n_points, 1), seed)
    errs = max_error_fraction(fis, oracle, e, de)

    pts = list(zip(e.tolist(), de.tolist(), strict=True))
    n_sk = max(1, min(n_timed_skfuzzy, len(pts)))
    oracle.compute_normalized(*pts[0])  # warm-up
    t0 = time.perf_counter()
    for a, b in pts[:n_sk]:
        oracle.compute_normalized(a, b)
    sk_s = (time.perf_counter() - t0) / n_sk

    reps = (pts * (20000 // len(pts) + 1))[:20000]
    comp_s = _time_per_call(fis.evaluate, reps, repeats=5)
    return {
        "fuzzy_skfuzzy_us": sk_s * 1e6,
        "fuzzy_compiled_us": comp_s * 1e6,
        "fuzzy_speedup": sk_s / comp_s,
        "fuzzy_max_err": max(errs),
        "fuzzy_max_err_k_a": errs[0],
        "fuzzy_max_err_k_b": errs[1],
        "fuzzy_max_err_zeta": errs[2],
        "fuzzy_compile_cold_ms": cold_s * 1e3,
        "fuzzy_cache_load_ms": warm_s * 1e3,
        "fuzzy_grid_nodes": float(config.grid.e_nodes * config.grid.de_nodes),
    }
