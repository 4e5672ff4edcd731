"""The fuzzy gain scheduler: definition, compiled tables against skfuzzy, cache, intent."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import config_dir
from companion.errors import ConfigError
from companion.fuzzy import (
    OUTPUT_NAMES,
    CompiledFis,
    FuzzyConfig,
    FuzzyGains,
    GridSettings,
    MembershipTerm,
    SkfuzzyOracle,
    benchmark_fuzzy,
    cache_key,
    clear_compile_memo,
    compile_fis,
    compiler,
    default_cache_dir,
    load_fuzzy_config,
)

DEFAULT_TOML = config_dir() / "fuzzy" / "default.toml"
TOL = 0.005  # max |compiled - skfuzzy| as a fraction of each output's range


# -- fixtures ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def config() -> FuzzyConfig:
    return load_fuzzy_config()


@pytest.fixture(scope="module")
def fis(config: FuzzyConfig) -> CompiledFis:
    return compile_fis(config, use_cache=False)


@pytest.fixture(scope="module")
def oracle(config: FuzzyConfig, fis: CompiledFis) -> SkfuzzyOracle:
    return SkfuzzyOracle(config, fis.span)


def small(config: FuzzyConfig, e_nodes: int = 21, de_nodes: int = 21) -> FuzzyConfig:
    """The default system on a coarse grid: compiles in milliseconds."""
    return config.model_copy(update={"grid": GridSettings(e_nodes=e_nodes, de_nodes=de_nodes)})


def modified(config: FuzzyConfig, edit: Any) -> FuzzyConfig:
    data = config.model_dump(mode="json")
    edit(data)
    return FuzzyConfig.model_validate(data)


def widths(fis: CompiledFis) -> np.ndarray:
    return np.array([hi - lo for lo, hi in fis.ranges])


def error_fraction(fis: CompiledFis, oracle: SkfuzzyOracle, e: Any, de: Any) -> np.ndarray:
    ref = oracle.evaluate_many(e, de)
    got = fis.evaluate_many(e, de)
    fraction: np.ndarray = np.max(np.abs(got - ref), axis=0) / widths(fis)
    return fraction


# -- compiled form against the skfuzzy oracle --------------------------------------------


def test_compiled_matches_skfuzzy_on_random_points(config, fis, oracle):
    rng = np.random.default_rng(20240607)
    (e_lo, e_hi), (d_lo, d_hi) = config.inputs.e.universe, config.inputs.de.universe
    e = rng.uniform(e_lo, e_hi, 1000)
    de = rng.uniform(d_lo, d_hi, 1000)
    err = error_fraction(fis, oracle, e, de)
    assert err.shape == (3,)
    for name, value in zip(OUTPUT_NAMES, err, strict=True):
        assert value <= TOL, f"{name}: max error {value:.5f} of its range"


def test_compiled_matches_skfuzzy_on_corners_and_edges(config, fis, oracle):
    (e_lo, e_hi), (d_lo, d_hi) = config.inputs.e.universe, config.inputs.de.universe
    ts = np.linspace(0.0, 1.0, 23)
    along_e = e_lo + ts * (e_hi - e_lo)
    along_de = d_lo + ts * (d_hi - d_lo)
    e = np.concatenate([along_e, along_e, np.full_like(ts, e_lo), np.full_like(ts, e_hi)])
    de = np.concatenate([np.full_like(ts, d_lo), np.full_like(ts, d_hi), along_de, along_de])
    err = error_fraction(fis, oracle, e, de)
    assert np.all(err <= TOL), err


def test_compiler_is_exact_at_grid_nodes(
    config: FuzzyConfig, fis: CompiledFis, oracle: SkfuzzyOracle
) -> None:
    """At the nodes the tables are skfuzzy's centroids to rounding, not approximately."""
    rng = np.random.default_rng(3)
    ge = np.linspace(*config.inputs.e.universe, config.grid.e_nodes)
    gde = np.linspace(*config.inputs.de.universe, config.grid.de_nodes)
    i = np.concatenate([[0, 0, ge.size - 1, ge.size - 1], rng.integers(0, ge.size, 150)])
    j = np.concatenate([[0, gde.size - 1, 0, gde.size - 1], rng.integers(0, gde.size, 150)])
    ref = oracle.evaluate_many_normalized(ge[i], gde[j])
    assert np.max(np.abs(fis.tables[:, i, j].T - ref)) < 1e-9
    # and the runtime interpolation returns the node values at the nodes
    got = np.array(
        [fis.evaluate_normalized(float(ge[a]), float(gde[b])) for a, b in zip(i, j, strict=True)]
    )
    assert np.max(np.abs(got - ref)) < 1e-9


def test_oracle_array_compute_equals_scalar_compute(oracle):
    e = np.array([0.05, 0.62, 0.97])
    de = np.array([-0.81, 0.13, 0.55])
    many = oracle.evaluate_many_normalized(e, de)
    one = np.array([oracle.compute_normalized(a, b) for a, b in zip(e, de, strict=True)])
    assert np.max(np.abs(many - one)) < 1e-12


def test_oracle_and_compiled_share_the_input_policy(fis, oracle):
    got = np.array(fis.evaluate(math.nan, -math.inf))
    ref = np.array(oracle.evaluate(math.nan, -math.inf))
    assert np.all(np.abs(got - ref) / widths(fis) <= TOL)


def mixed_config() -> FuzzyConfig:
    """Three terms a variable, every membership-function kind, uneven tables."""

    def term(name, mf, *params):
        return {"name": name, "mf": mf, "params": list(params)}

    def output(rng, rules):
        return {
            "universe": [0.0, 1.0],
            "samples": 101,
            "range": rng,
            "terms": [
                term("lo", "trapmf", 0.0, 0.0, 0.1, 0.4),
                term("mid", "gaussmf", 0.5, 0.12),
                term("hi", "trimf", 0.55, 0.9, 1.0),
            ],
            "rules": rules,
        }

    data = {
        "grid": {"e_nodes": 11, "de_nodes": 17},
        "inputs": {
            "e": {
                "universe": [0.0, 1.0],
                "samples": 101,
                "terms": [
                    term("A", "trapmf", 0.0, 0.0, 0.2, 0.5),
                    term("B", "gaussmf", 0.5, 0.15),
                    term("C", "trimf", 0.5, 1.0, 1.0),
                ],
            },
            "de": {
                "universe": [-1.0, 1.0],
                "samples": 81,
                "terms": [
                    term("N", "trapmf", -1.0, -1.0, -0.6, 0.0),
                    term("Z", "gaussmf", 0.0, 0.3),
                    term("P", "trimf", 0.0, 0.7, 1.0),
                ],
            },
        },
        "outputs": {
            "k_a": output(
                [0.1, 1.0], [["lo", "lo", "mid"], ["lo", "mid", "hi"], ["mid", "hi", "hi"]]
            ),
            "k_b": output(
                [1.0, 9.0], [["mid", "mid", "hi"], ["mid", "hi", "hi"], ["hi", "hi", "hi"]]
            ),
            "zeta": output(
                [0.5, 2.0], [["hi", "mid", "lo"], ["hi", "mid", "lo"], ["mid", "lo", "lo"]]
            ),
        },
    }
    return FuzzyConfig.model_validate(data)


def test_compiler_is_exact_for_every_membership_kind():
    cfg = mixed_config()
    fis = compile_fis(cfg, use_cache=False)
    oracle = SkfuzzyOracle(cfg, fis.span)
    ge = np.linspace(0.0, 1.0, 11)
    gde = np.linspace(-1.0, 1.0, 17)
    E, D = np.meshgrid(ge, gde, indexing="ij")
    ref = oracle.evaluate_many_normalized(E.ravel(), D.ravel())
    assert np.max(np.abs(fis.tables.reshape(3, -1).T - ref)) < 1e-9


def test_grouped_rules_equal_one_rule_per_cell():
    """The oracle's OR-grouped rules are the same system as one skfuzzy Rule per cell."""
    cfg = mixed_config()
    span = ((0.0, 1.0), (0.0, 1.0), (0.0, 1.0))
    grouped = SkfuzzyOracle(cfg, span)
    per_cell = SkfuzzyOracle(cfg, span, rule_per_cell=True)
    # k_a and zeta name all three terms, k_b two: 8 grouped rules; 3 x 9 cells
    assert (grouped.n_rules, per_cell.n_rules) == (8, 27)
    rng = np.random.default_rng(5)
    e, de = rng.uniform(0.0, 1.0, 60), rng.uniform(-1.0, 1.0, 60)
    a = grouped.evaluate_many_normalized(e, de)
    b = per_cell.evaluate_many_normalized(e, de)
    assert np.max(np.abs(a - b)) < 1e-12


# -- membership functions ------------------------------------------------------------------


def test_trimf_hand_values():
    t = MembershipTerm(name="T", mf="trimf", params=(0.0, 0.5, 1.0))
    x = [-0.1, 0.0, 0.25, 0.5, 0.6, 1.0, 1.1]
    assert t.evaluate(x).tolist() == pytest.approx([0.0, 0.0, 0.5, 1.0, 0.8, 0.0, 0.0])


def test_trimf_shoulders_hand_values():
    left = MembershipTerm(name="L", mf="trimf", params=(0.0, 0.0, 0.4))
    right = MembershipTerm(name="R", mf="trimf", params=(0.6, 1.0, 1.0))
    assert left.evaluate([0.0, 0.1, 0.4, 0.5]).tolist() == pytest.approx([1.0, 0.75, 0.0, 0.0])
    assert right.evaluate([0.5, 0.7, 1.0]).tolist() == pytest.approx([0.0, 0.25, 1.0])


def test_trapmf_hand_values():
    t = MembershipTerm(name="T", mf="trapmf", params=(0.0, 0.2, 0.4, 1.0))
    x = [-0.5, 0.0, 0.1, 0.2, 0.3, 0.4, 0.7, 1.0, 1.5]
    assert t.evaluate(x).tolist() == pytest.approx([0, 0, 0.5, 1, 1, 1, 0.5, 0, 0])


def test_gaussmf_hand_values():
    t = MembershipTerm(name="G", mf="gaussmf", params=(0.5, 0.1))
    x = [0.5, 0.6, 0.3]
    assert t.evaluate(x).tolist() == pytest.approx([1.0, math.exp(-0.5), math.exp(-2.0)])


@pytest.mark.parametrize(
    ("mf", "params"),
    [
        ("trimf", (0.1, 0.37, 0.8)),
        ("trimf", (0.0, 0.0, 0.3)),
        ("trapmf", (0.05, 0.3, 0.3, 0.9)),
        ("trapmf", (0.0, 0.0, 0.41, 0.6)),
        ("gaussmf", (0.3, 0.07)),
    ],
)
def test_membership_matches_skfuzzy(mf, params):
    from skfuzzy import membership as mfs

    x = np.linspace(-0.2, 1.2, 281)
    ours = MembershipTerm(name="T", mf=mf, params=params).evaluate(x)
    ref = mfs.gaussmf(x, *params) if mf == "gaussmf" else getattr(mfs, mf)(x, list(params))
    assert np.max(np.abs(ours - ref)) < 1e-15


# -- outputs: always finite, in range; NaN/inf policy ---------------------------------------

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=400, deadline=None)
@given(e=any_float, de=any_float)
def test_gains_are_finite_and_in_range_for_any_input(fis, e, de):
    gains = fis.evaluate(e, de)
    assert isinstance(gains, FuzzyGains)
    for value, (lo, hi) in zip(gains, fis.ranges, strict=True):
        assert math.isfinite(value)
        assert lo <= value <= hi
    for value in fis.evaluate_normalized(e, de):
        assert math.isfinite(value)


@settings(max_examples=200, deadline=None)
@given(
    e=st.floats(min_value=-1e300, max_value=1e300),
    de=st.floats(min_value=-1e300, max_value=1e300),
)
def test_out_of_universe_inputs_clip(fis, config, e, de):
    (e_lo, e_hi), (d_lo, d_hi) = config.inputs.e.universe, config.inputs.de.universe
    clipped = fis.evaluate(min(max(e, e_lo), e_hi), min(max(de, d_lo), d_hi))
    assert fis.evaluate(e, de) == clipped


def test_nan_and_inf_policy(fis):
    assert fis.nan_inputs == (1.0, 0.0)
    assert fis.evaluate(math.nan, 0.3) == fis.evaluate(1.0, 0.3)
    assert fis.evaluate(0.4, math.nan) == fis.evaluate(0.4, 0.0)
    assert fis.evaluate(math.nan, math.nan) == fis.evaluate(1.0, 0.0)
    assert fis.evaluate(math.inf, math.inf) == fis.evaluate(1.0, 1.0)
    assert fis.evaluate(-math.inf, -math.inf) == fis.evaluate(0.0, -1.0)


def test_span_maps_onto_the_physical_range(fis):
    """Attained centroid span: inside the universe, and its ends map onto min and max."""
    ge = np.linspace(0.0, 1.0, fis.tables.shape[1])
    gde = np.linspace(-1.0, 1.0, fis.tables.shape[2])
    for col, (table, (s_lo, s_hi), (r_lo, r_hi)) in enumerate(
        zip(fis.tables, fis.span, fis.ranges, strict=True)
    ):
        assert 0.0 < s_lo < s_hi < 1.0  # a centroid never reaches the universe's ends
        i, j = np.unravel_index(np.argmin(table), table.shape)
        assert fis.evaluate(float(ge[i]), float(gde[j]))[col] == pytest.approx(r_lo, abs=1e-12)
        i, j = np.unravel_index(np.argmax(table), table.shape)
        assert fis.evaluate(float(ge[i]), float(gde[j]))[col] == pytest.approx(r_hi, abs=1e-12)


def test_default_physical_ranges(fis):
    assert fis.ranges == ((0.15, 1.2), (2.0, 12.0), (0.7, 1.6))


# -- rule intent (paper 4.1-4.3) ------------------------------------------------------------


def drawdown(table: np.ndarray, axis: int) -> float:
    """Largest fall below the running maximum along ``axis`` (0 for a monotone rise)."""
    a = np.moveaxis(table, axis, -1)
    return float(np.max(np.maximum.accumulate(a, axis=-1) - a))


# A monotone rule table gives a Mamdani (min-AND) surface that is monotone only up to a
# ripple: where one cell's firing rises faster than its neighbour's, the centroid dips.
# Measured below 2% of the span for the default tables; a reversed trend is ~100%.
RIPPLE = 0.025


def test_k_a_grows_with_error(fis):
    assert fis.evaluate(0.9, 0.0).k_a > fis.evaluate(0.1, 0.0).k_a
    (s_lo, s_hi) = fis.span[0]
    assert drawdown(fis.tables[0], axis=0) <= RIPPLE * (s_hi - s_lo)  # rises with e
    assert drawdown(fis.tables[0], axis=1) <= RIPPLE * (s_hi - s_lo)  # rises with de


def test_intent_ripple_check_can_fail(fis):
    (s_lo, s_hi) = fis.span[0]
    assert drawdown(fis.tables[0][::-1], axis=0) > RIPPLE * (s_hi - s_lo)


def test_k_a_smaller_when_converging_fast(fis):
    for e in (0.2, 0.5, 0.8):
        assert fis.evaluate(e, -0.9).k_a < fis.evaluate(e, 0.0).k_a < fis.evaluate(e, 0.9).k_a


def test_zeta_high_when_converging_low_when_diverging(fis):
    assert fis.evaluate(0.5, -0.9).zeta > fis.evaluate(0.5, 0.9).zeta
    (s_lo, s_hi) = fis.span[2]
    assert drawdown(fis.tables[2][:, ::-1], axis=1) <= RIPPLE * (s_hi - s_lo)  # falls with de
    assert drawdown(fis.tables[2][::-1, :], axis=0) <= RIPPLE * (s_hi - s_lo)  # falls with e
    assert fis.evaluate(0.05, 0.0).zeta > fis.evaluate(0.95, 0.0).zeta  # high near the path
    lo, hi = fis.ranges[2]
    assert fis.evaluate(0.95, 0.95).zeta < lo + 0.1 * (hi - lo)  # far and diverging: low


def test_k_b_never_collapses_off_path_and_rises_when_pushed(fis):
    lo, hi = fis.ranges[1]
    grid_e = np.linspace(1 / 3, 1.0, 21)
    grid_de = np.linspace(-1.0, 1.0, 41)
    off_path = min(fis.evaluate(e, de).k_b for e in grid_e for de in grid_de)
    assert off_path >= lo + 0.2 * (hi - lo)
    for e in (0.1, 0.5, 0.9):
        assert fis.evaluate(e, 0.9).k_b > fis.evaluate(e, 0.0).k_b > fis.evaluate(e, -0.9).k_b
    (s_lo, s_hi) = fis.span[1]
    assert drawdown(fis.tables[1], axis=1) <= RIPPLE * (s_hi - s_lo)  # rises with de


@pytest.mark.parametrize("name", OUTPUT_NAMES)
def test_rule_tables_are_smooth(config, name):
    idx = getattr(config.outputs, name).rule_indices()
    assert idx.shape == (len(config.inputs.e.terms), len(config.inputs.de.terms)) == (7, 7)
    assert np.max(np.abs(np.diff(idx, axis=0))) <= 1, "rows: neighbours differ by > 1 term"
    assert np.max(np.abs(np.diff(idx, axis=1))) <= 1, "columns: neighbours differ by > 1 term"


def test_strong_attraction_comes_with_strong_repulsion(config):
    ka = config.outputs.k_a.rule_indices()
    kb = config.outputs.k_b.rule_indices()
    strong = ka >= config.outputs.k_a.term_index("MH")
    assert np.any(strong)
    assert np.all(kb[strong] >= ka[strong])


def test_rule_table_smoothness_check_can_fail(config):
    def roughen(d):
        d["outputs"]["k_a"]["rules"][3][3] = "VH"

    idx = modified(config, roughen).outputs.k_a.rule_indices()
    assert np.max(np.abs(np.diff(idx, axis=1))) > 1


# -- cache -----------------------------------------------------------------------------------


@pytest.fixture
def no_memo():
    clear_compile_memo()
    yield
    clear_compile_memo()


def counting_compiler(monkeypatch) -> list[int]:
    calls: list[int] = []
    real = compiler.compile_tables

    def wrapped(cfg):
        calls.append(1)
        return real(cfg)

    monkeypatch.setattr(compiler, "compile_tables", wrapped)
    return calls


def forbid_compiler(monkeypatch) -> None:
    def boom(cfg):
        raise AssertionError("compiled although a cache should have been used")

    monkeypatch.setattr(compiler, "compile_tables", boom)


def test_second_compile_loads_from_disk(config, tmp_path, monkeypatch, no_memo):
    cfg = small(config)
    first = compile_fis(cfg, cache_dir=tmp_path)
    assert first.origin == "compiled"
    path = tmp_path / f"fis-{cache_key(cfg)}.npz"
    assert path.is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temp files left
    clear_compile_memo()
    forbid_compiler(monkeypatch)
    second = compile_fis(cfg, cache_dir=tmp_path)
    assert second is not first
    assert second.origin == "disk"
    assert np.array_equal(second.tables, first.tables)
    assert second.evaluate(0.37, -0.21) == first.evaluate(0.37, -0.21)


def test_memo_compiles_once_per_process(config, tmp_path, monkeypatch, no_memo):
    cfg = small(config, 15, 17)
    calls = counting_compiler(monkeypatch)
    a = compile_fis(cfg, cache_dir=tmp_path)
    b = compile_fis(cfg, cache_dir=tmp_path / "elsewhere")
    assert a is b
    assert calls == [1]


def test_use_cache_false_always_compiles(config, tmp_path, monkeypatch, no_memo):
    cfg = small(config)
    calls = counting_compiler(monkeypatch)
    compile_fis(cfg, cache_dir=tmp_path, use_cache=False)
    compile_fis(cfg, cache_dir=tmp_path, use_cache=False)
    assert calls == [1, 1]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "wrong_key", "nan"])
def test_corrupt_cache_file_is_recompiled(config, tmp_path, monkeypatch, no_memo, damage):
    cfg = small(config)
    good = compile_fis(cfg, cache_dir=tmp_path)
    path = tmp_path / f"fis-{cache_key(cfg)}.npz"
    blob = path.read_bytes()
    if damage == "garbage":
        path.write_bytes(b"definitely not an npz file")
    elif damage == "truncated":
        path.write_bytes(blob[: len(blob) // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "wrong_key":
        with path.open("wb") as fh:
            np.savez(fh, key=np.array("0" * 64), tables=good.tables)
    else:
        bad = good.tables.copy()
        bad[1, 2, 3] = np.nan
        with path.open("wb") as fh:
            np.savez(fh, key=np.array(cache_key(cfg)), tables=bad)
    clear_compile_memo()
    calls = counting_compiler(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a log record, never a crash or a warning
        again = compile_fis(cfg, cache_dir=tmp_path)
    assert calls == [1]
    assert again.origin == "compiled"
    assert np.array_equal(again.tables, good.tables)
    # ... and the file was rewritten: the next process loads it
    clear_compile_memo()
    forbid_compiler(monkeypatch)
    assert compile_fis(cfg, cache_dir=tmp_path).origin == "disk"


def test_unwritable_cache_dir_still_compiles(config, tmp_path, no_memo):
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    fis = compile_fis(small(config), cache_dir=not_a_dir)
    assert fis.origin == "compiled"
    assert math.isfinite(fis.evaluate(0.5, 0.5).k_a)


def test_changed_definition_changes_the_cache_key(config):
    base = cache_key(config)
    assert cache_key(load_fuzzy_config()) == base  # canonical: same definition, same key

    def rule(d):
        d["outputs"]["zeta"]["rules"][0][0] = "H"

    def param(d):
        d["inputs"]["e"]["terms"][1]["params"] = [0.0, 0.18, 0.33]

    def rng(d):
        d["outputs"]["k_b"]["range"] = [2.0, 12.5]

    keys = {
        base,
        cache_key(modified(config, rule)),
        cache_key(modified(config, param)),
        cache_key(modified(config, rng)),
        cache_key(small(config)),
    }
    assert len(keys) == 5


def test_compiler_version_is_part_of_the_key(config, monkeypatch):
    base = cache_key(config)
    monkeypatch.setattr(compiler, "COMPILER_VERSION", compiler.COMPILER_VERSION + "-next")
    assert cache_key(config) != base


def test_default_cache_dir_follows_xdg(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "fpid-apfm"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/is/ignored")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "fpid-apfm"


def test_default_location_is_used_without_cache_dir(config, tmp_path, monkeypatch, no_memo):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    cfg = small(config, 11, 13)
    compile_fis(cfg)
    assert (tmp_path / "fpid-apfm" / f"fis-{cache_key(cfg)}.npz").is_file()


# -- bad definitions --------------------------------------------------------------------------

BAD_EDITS = [
    pytest.param(
        '["VL", "VL", "VL", "L", "L", "ML", "ML"],  # e ZE',
        '["VL", "XX", "VL", "L", "L", "ML", "ML"],',
        ["outputs.k_a.rules", "rules[0][1]", "'XX'", "not a term"],
        id="unknown-term-in-rule",
    ),
    pytest.param(
        '    ["M", "MH", "H", "VH", "VH", "VH", "VH"],   # e EB\n',
        "",
        ["outputs.k_b.rules has 6 rows", "inputs.e has 7 terms"],
        id="too-few-rows",
    ),
    pytest.param(
        '["VH", "VH", "H", "H", "MH", "MH", "M"],    # e ZE',
        '["VH", "VH", "H", "H", "MH", "MH"],',
        ["outputs.zeta.rules", "rectangular"],
        id="ragged-row",
    ),
    pytest.param(
        "range = [2.0, 12.0]",
        "range = [12.0, 2.0]",
        ["outputs.k_b.range", "min < max"],
        id="range-min-above-max",
    ),
    pytest.param(
        "range = [0.7, 1.6]",
        "range = [0.7, 0.7]",
        ["outputs.zeta.range", "min < max"],
        id="range-min-equals-max",
    ),
    pytest.param(
        "de_nodes = 201",
        'de_nodes = 201\ncolour = "red"',
        ["grid.colour", "Extra inputs are not permitted"],
        id="unknown-key",
    ),
    pytest.param(
        'name = "VS", mf = "trimf", params = [0.0, 0.17, 0.33]',
        'name = "VS", mf = "trimf", params = [0.17, 0.0, 0.33]',
        ["inputs.e.terms.1.params", "sorted"],
        id="unsorted-params",
    ),
    pytest.param(
        'name = "VB", mf = "trimf", params = [0.67, 0.83, 1.0]',
        'name = "VB", mf = "trimf", params = [0.67, 0.83, 1.2]',
        ["inputs.e.terms", "VB", "outside the universe"],
        id="params-outside-universe",
    ),
    pytest.param(
        'name = "NS", mf = "trimf", params = [-0.67, -0.33, 0.0]',
        'name = "NS", mf = "trimf", params = [-0.67, -0.33]',
        ["inputs.de.terms.2.params", "takes 3 parameters"],
        id="wrong-param-count",
    ),
    pytest.param(
        'name = "NS", mf = "trimf", params = [-0.67, -0.33, 0.0]',
        'name = "NS", mf = "gaussmf", params = [-0.33, 0.0]',
        ["inputs.de.terms.2.params", "sigma must be > 0"],
        id="gauss-sigma-zero",
    ),
    pytest.param(
        'name = "NS", mf = "trimf", params = [-0.67, -0.33, 0.0]',
        'name = "NS", mf = "sigmf", params = [-0.67, -0.33, 0.0]',
        ["inputs.de.terms.2.mf", "sigmf"],
        id="unknown-mf",
    ),
    pytest.param(
        'name = "NS", mf = "trimf", params = [-0.67, -0.33, 0.0]',
        'name = "NM", mf = "trimf", params = [-0.67, -0.33, 0.0]',
        ["inputs.de.terms", "unique", "NM"],
        id="duplicate-term",
    ),
    pytest.param(
        'name = "M", mf = "trimf", params = [0.33, 0.5, 0.67] },\n'
        '    { name = "B", mf = "trimf", params = [0.5, 0.67, 0.83]',
        'name = "M", mf = "trimf", params = [0.33, 0.5, 0.55] },\n'
        '    { name = "B", mf = "trimf", params = [0.6, 0.67, 0.83]',
        ["inputs.e.terms", "uncovered"],
        id="hole-in-input-coverage",
    ),
    pytest.param(
        "e_nodes = 201",
        "e_nodes = 2",
        ["grid.e_nodes", "greater than or equal to 3"],
        id="grid-too-small",
    ),
]


@pytest.mark.parametrize(("old", "new", "expected"), BAD_EDITS)
def test_bad_definition_names_the_field(tmp_path, old, new, expected):
    text = DEFAULT_TOML.read_text(encoding="utf-8")
    assert old in text, "the default file changed: update this test's edit"
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(old, new, 1), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_fuzzy_config(bad)
    message = str(info.value)
    assert str(bad) in message
    for piece in expected:
        assert piece in message


def test_default_file_is_valid_and_complete():
    raw = tomllib.loads(DEFAULT_TOML.read_text(encoding="utf-8"))
    cfg = load_fuzzy_config(DEFAULT_TOML)
    assert cfg == load_fuzzy_config()
    assert set(raw["outputs"]) == set(OUTPUT_NAMES)
    for var in (cfg.inputs.e, cfg.inputs.de, *cfg.outputs.as_tuple()):
        assert len(var.terms) == 7
    assert cfg.inputs.e.universe == (0.0, 1.0)
    assert cfg.inputs.de.universe == (-1.0, 1.0)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_fuzzy_config(tmp_path / "nope.toml")


# -- benchmark helper ---------------------------------------------------------------------------


def test_benchmark_reports_its_numbers(config):
    result = benchmark_fuzzy(small(config, 51, 101), n_points=40, n_timed_skfuzzy=1, seed=1)
    for key in (
        "fuzzy_skfuzzy_us",
        "fuzzy_compiled_us",
        "fuzzy_speedup",
        "fuzzy_max_err",
        "fuzzy_compile_cold_ms",
        "fuzzy_cache_load_ms",
    ):
        assert math.isfinite(result[key])
        assert result[key] > 0.0
    assert result["fuzzy_max_err"] == max(
        result["fuzzy_max_err_k_a"], result["fuzzy_max_err_k_b"], result["fuzzy_max_err_zeta"]
    )


def test_path_argument_accepts_str():
    assert load_fuzzy_config(str(DEFAULT_TOML)) == load_fuzzy_config(Path(DEFAULT_TOML))


# -- what the aircraft loads ----------------------------------------------------------------


@pytest.mark.parametrize(
    "module", ["companion.fuzzy", "companion.fuzzy.runtime", "companion.planner.planner"]
)
def test_runtime_and_planner_load_no_skfuzzy(module):
    """scikit-fuzzy (and the scipy and networkx it brings) is the bench extra: only an
    oracle, built at run time, imports it."""
    code = (
        f"import sys, json, {module}\n"
        "print(json.dumps(sorted(m for m in sys.modules "
        "if m.split('.')[0] in ('skfuzzy', 'scipy', 'networkx'))))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert json.loads(out.stdout.splitlines()[-1]) == []
