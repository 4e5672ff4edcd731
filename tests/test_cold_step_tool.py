"""tools/cold_step.py: a planner step timed back to back and after idle gaps, per gap."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

TOOL = Path(__file__).resolve().parent.parent / "tools" / "cold_step.py"


def test_cold_steps_measures_every_gap(capsys) -> None:
    spec = importlib.util.spec_from_file_location("cold_step", TOOL)
    assert spec is not None
    assert spec.loader is not None
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    out = tool.cold_steps(n_obstacles=16, steps=30, gaps_s=(0.0, 0.001))
    assert list(out) == [0.0, 0.001]
    for r in out.values():
        assert 0.0 < r["p50"] <= r["p99"]
        assert math.isfinite(r["p99"])
