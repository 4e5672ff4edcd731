"""The FPID-APFM fuzzy gain scheduler: (e, de) -> k_a, k_b, zeta (paper section 4).

One concern a module, dependencies running down the list:

- :mod:`~companion.fuzzy.definition`: the Mamdani system as data (pydantic models,
  membership functions, rule tables) and :func:`load_fuzzy_config`;
- :mod:`~companion.fuzzy.compiler`: exact inference on a grid, into tables (pure);
- :mod:`~companion.fuzzy.runtime`: :class:`CompiledFis`, the tables interpolated every tick
  (pure, the hot path);
- :mod:`~companion.fuzzy.cache`: :func:`compile_fis`, the tables memoized in-process and
  cached on disk (the package's one I/O);
- :mod:`~companion.fuzzy.oracle`: :class:`SkfuzzyOracle`, the same system in scikit-fuzzy
  (the ``bench`` extra, imported only when an oracle is built) and the benchmark.

Typical use: ``compile_fis(load_fuzzy_config(path)).evaluate(e, de)``.
"""

from __future__ import annotations

from companion.fuzzy.cache import cache_key, clear_compile_memo, compile_fis, default_cache_dir
from companion.fuzzy.compiler import COMPILER_VERSION
from companion.fuzzy.definition import (
    OUTPUT_NAMES,
    FuzzyConfig,
    GridSettings,
    Inputs,
    InputVariable,
    MembershipTerm,
    Outputs,
    OutputVariable,
    load_fuzzy_config,
)
from companion.fuzzy.oracle import SkfuzzyOracle, benchmark_fuzzy, max_error_fraction
from companion.fuzzy.runtime import CompiledFis, FuzzyGains, Span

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
