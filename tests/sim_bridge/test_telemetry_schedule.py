"""The per-link telemetry schedule keeps exact long-run rates in simulated time."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from sim_bridge.autopilot.telemetry import Schedule


@given(st.sampled_from([0.01, 0.004, 0.02]), st.sampled_from([0.02, 0.05, 0.1, 1.0]))
def test_long_runs_keep_the_rate_whatever_the_tick(tick, interval):
    sch = Schedule({32: interval})
    n = 0
    steps = round(600.0 / tick)
    for k in range(1, steps + 1):
        n += len(sch.due(k * tick))  # the tick's float error must not double the rate
    expected = 600.0 / max(interval, tick)
    assert abs(n - expected) <= 1


def test_set_interval_disable_and_default():
    sch = Schedule({32: 0.1})
    assert sch.set_interval_us(32, 20_000, 0.0)
    assert sch.interval_s(32) == 0.02
    assert sch.set_interval_us(32, -1, 0.0)
    assert sch.interval_s(32) is None
    assert sch.set_interval_us(32, 0, 0.0)
    assert sch.interval_s(32) == 0.1
    assert not sch.set_interval_us(32, -5, 0.0)
    assert not sch.set_interval_us(32, float("nan"), 0.0)
