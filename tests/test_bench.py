"""``companion bench`` runs and reports every figure the issues name (values not asserted
against targets: speed is reported, not tested)."""

from __future__ import annotations

import json
import math

import pytest

from companion.cli import main


@pytest.mark.slow  # ~45 s: it flies the daemon in real time and a short demo (CI runs it)
def test_bench_quick_json_has_every_key(capsys):
    assert main(["bench", "--quick", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    for k in ("fuzzy_skfuzzy_us", "fuzzy_compiled_us", "fuzzy_speedup", "fuzzy_max_err"):
        assert isinstance(r[k], float)
        assert math.isfinite(r[k])
        assert r[k] > 0
    assert r["fuzzy_speedup"] == round(r["fuzzy_skfuzzy_us"] / r["fuzzy_compiled_us"], 3) or (
        abs(r["fuzzy_speedup"] - r["fuzzy_skfuzzy_us"] / r["fuzzy_compiled_us"])
        < 0.01 * r["fuzzy_speedup"]
    )
    # the accuracy is a property of the code, not of the machine: it is checked
    assert r["fuzzy_max_err"] <= 0.005
    assert set(r["planner_step_us"]) == {"4", "64", "1024"}
    for v in r["planner_step_us"].values():
        assert 0 < v["p50"] <= v["p99"]
    assert r["sim_realtime_factor"] > 0
    assert r["physics_steps_per_s"] > 0
    assert r["sim_quadrotor_realtime_factor"] > 0
    assert r["sitl_lockstep_realtime_factor"] > 0  # the lockstep peer flew to the end
    # the daemon's figures: measured on a real flight, with the 100 MQTT obstacles in use
    assert "e2e_problems" not in r, r.get("e2e_problems")
    lat = r["e2e_latency_ms"]
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert 0 < r["daemon_cpu_percent"] < 200
    assert r["e2e_obstacles_used"] >= 100
    assert 40 <= r["e2e_setpoint_rate_hz"] <= 60
    assert r["demo_wall_s"] > 0
    assert r["replay_msgs_per_s"] > 0
    assert r["replay_vs_pymavlink"] > 0
    assert r["replay_messages"] == 7120  # SOURCES.md's count for the quick run's log
    assert r["machine"]["cpus"] >= 1


def test_bench_human_table(capsys):
    from fpid_harness.bench import format_bench

    text = format_bench(
        {
            "fuzzy_speedup": 20000.0,
            "fuzzy_max_err": 0.01,
            "planner_step_us": {"4": {"p50": 10.0, "p99": 20.0}},
            "machine": {"processor": "x", "cpus": 2, "python": "3", "numpy": "2"},
        }
    )
    assert "fuzzy_speedup" in text
    assert "met" in text
    assert "MISSED" in text  # 0.01 > 0.005
    assert "planner_step_us.4.p50" in text
    nested = format_bench(
        {
            "e2e_latency_ms": {"p50": 0.5, "p99": 3.0, "max": 4.0},
            "demo_completed": None,
            "e2e_problems": ["x"],
            "machine": {},
        }
    )
    assert "e2e_latency_ms.p99" in nested
    assert "<= 2  MISSED" in nested
    assert "demo_completed" in nested
