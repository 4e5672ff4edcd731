"""The fuzzy gain scheduler's definition: variables, membership functions and rules, as data.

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

Every rule a definition must obey is checked when it is loaded, and a broken one fails with
a :class:`~companion.errors.ConfigError` that names the field, the value and the rule.
:meth:`MembershipTerm.evaluate` computes a membership function with skfuzzy's formulas,
without skfuzzy. Apart from :func:`load_fuzzy_config` reading its TOML file, nothing here
does I/O.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import Field, ValidationInfo, field_validator

from companion.config import StrictModel, config_dir, load_toml_model

if TYPE_CHECKING:
    from numpy.typing import ArrayLike, NDArray

    FloatArray = NDArray[np.float64]

__all__ = [
    "OUTPUT_NAMES",
    "FuzzyConfig",
    "GridSettings",
    "InputVariable",
    "Inputs",
    "MembershipTerm",
    "OutputVariable",
    "Outputs",
    "load_fuzzy_config",
]

#: Output order in tables, spans and :meth:`SkfuzzyOracle.evaluate_many` columns.
OUTPUT_NAMES: tuple[str, str, str] = ("k_a", "k_b", "zeta")

_PARAM_COUNT = {"trimf": 3, "trapmf": 4, "gaussmf": 2}
_PARAM_NAMES = {"trimf": "a <= b <= c", "trapmf": "a <= b <= c <= d", "gaussmf": "mean, sigma"}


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
