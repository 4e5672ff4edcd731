"""The fuzzy gain scheduler's reference: the same system in scikit-fuzzy, and the benchmark.

Theory of operation
-------------------
:class:`SkfuzzyOracle` builds the system a :class:`FuzzyConfig` defines with
``skfuzzy.control`` and is the reference the compiled tables are checked against (one
skfuzzy ``Rule`` per consequent term, ORing its cells: the same system as one rule per cell,
and far cheaper to assemble; array inputs give one vectorized ``compute`` that equals the
scalar calls). It is given the compiled form's attained span and applies the same input
policy, so that its gains and :class:`~companion.fuzzy.runtime.CompiledFis`'s are
comparable. :func:`max_error_fraction` and :func:`benchmark_fuzzy` measure the compiled
form's accuracy against it, and both forms' speed.

scikit-fuzzy (with the scipy and networkx it imports) is the ``bench`` extra, not installed
on the aircraft: it is imported only when an oracle is built, never when this module is.
"""

from __future__ import annotations

import math
import tempfile
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.errors import PlannerError
from companion.fuzzy.cache import cache_path, compile_fis, load_cached_tables, store_cached_tables
from companion.fuzzy.definition import OUTPUT_NAMES, FuzzyConfig, MembershipTerm, OutputVariable
from companion.fuzzy.runtime import CompiledFis, FuzzyGains, as_span, map_to_range, sanitize_input

if TYPE_CHECKING:
    from collections.abc import Sequence

    from numpy.typing import ArrayLike, NDArray

    FloatArray = NDArray[np.float64]

__all__ = ["SkfuzzyOracle", "benchmark_fuzzy", "max_error_fraction"]


def _sampled(mfs: Any, term: MembershipTerm, x: FloatArray) -> Any:
    """``term``'s membership function at ``x``, from skfuzzy's ``membership`` module."""
    if term.mf == "trimf":
        return mfs.trimf(x, list(term.params))
    if term.mf == "trapmf":
        return mfs.trapmf(x, list(term.params))
    return mfs.gaussmf(x, term.params[0], term.params[1])


def _antecedents(ctrl: Any, mfs: Any, config: FuzzyConfig) -> tuple[Any, Any]:
    """The skfuzzy ``Antecedent`` of ``e`` and of ``de``, with their terms."""
    e_var, de_var = config.inputs.e, config.inputs.de
    ant_e = ctrl.Antecedent(e_var.sample_points(), "e")
    ant_de = ctrl.Antecedent(de_var.sample_points(), "de")
    for ant, var in ((ant_e, e_var), (ant_de, de_var)):
        x = var.sample_points()
        for t in var.terms:
            ant[t.name] = _sampled(mfs, t, x)
    return ant_e, ant_de


def _cells_by_term(
    config: FuzzyConfig, out: OutputVariable, ant_e: Any, ant_de: Any
) -> dict[str, list[Any]]:
    """The rule table of ``out`` as consequent term -> the antecedents ``e & de`` of its
    cells (in table order, terms in order of first use)."""
    e_var, de_var = config.inputs.e, config.inputs.de
    cells: dict[str, list[Any]] = {}
    for i, row in enumerate(out.rules):
        for j, cell in enumerate(row):
            both = ant_e[e_var.terms[i].name] & ant_de[de_var.terms[j].name]
            cells.setdefault(cell, []).append(both)
    return cells


def _add_consequent_terms(
    mfs: Any, con: Any, out: OutputVariable, cells: dict[str, list[Any]]
) -> None:
    """``out``'s terms onto its skfuzzy ``Consequent``: those a rule names."""
    x = out.sample_points()
    for t in out.terms:
        # A term no rule names is skipped by skfuzzy's scalar defuzzifier, and
        # crashes its array path (0.5: ``None[idx]``): leaving it out is the same
        # system.
        if t.name in cells:
            con[t.name] = _sampled(mfs, t, x)


def _rules(
    ctrl: Any, con: Any, name: str, cells: dict[str, list[Any]], rule_per_cell: bool
) -> list[Any]:
    """The skfuzzy rules of output ``name``: one per consequent term, ORing its cells, or
    with ``rule_per_cell`` one per cell."""
    rules: list[Any] = []
    for term_name, ors in cells.items():
        if rule_per_cell:
            rules.extend(
                ctrl.Rule(a, con[term_name], label=f"{name}_{term_name}_{n}")
                for n, a in enumerate(ors)
            )
        else:
            either = ors[0]
            for a in ors[1:]:
                either = either | a
            rules.append(ctrl.Rule(either, con[term_name], label=f"{name}_{term_name}"))
    return rules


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

        self._config = config
        self._span = as_span(span)
        self._ranges = as_span([o.range for o in config.outputs.as_tuple()])
        e_var, de_var = config.inputs.e, config.inputs.de
        ant_e, ant_de = _antecedents(ctrl, mfs, config)
        rules: list[Any] = []
        for name, out in zip(OUTPUT_NAMES, config.outputs.as_tuple(), strict=True):
            con = ctrl.Consequent(out.sample_points(), name, defuzzify_method="centroid")
            cells = _cells_by_term(config, out, ant_e, ant_de)
            _add_consequent_terms(mfs, con, out, cells)
            rules.extend(_rules(ctrl, con, name, cells, rule_per_cell))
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
        return sanitize_input(e, e_lo, e_hi, self._nan[0]), sanitize_input(
            de, d_lo, d_hi, self._nan[1]
        )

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
        g = map_to_range(c, self._span, self._ranges)[0]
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
        return map_to_range(self.evaluate_many_normalized(e, de), self._span, self._ranges)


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
        path = cache_path(Path(tmp), fis.cache_key)
        store_cached_tables(path, fis.cache_key, fis.tables)
        t0 = time.perf_counter()
        tables = load_cached_tables(path, fis.cache_key, fis.tables.shape)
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
