"""The daemon's control step: stale inputs brake and hold, errors brake, feed loss caps."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from companion.control import ControlLoop, Reason
from companion.planner.build import build_planner
from companion.planner.limits import Limits, setpoint_violations
from companion.planner.types import ObstacleSet, SetpointMode, VehicleState
from companion.settings import FailsafeConfig
from sim_bridge.scenario import load_scenario

SC = load_scenario("paper")
FS = FailsafeConfig(position_stale_s=0.5, feed_lost_speed_cap_mps=1.0)
P0 = np.array(SC.start_position())


def loop() -> ControlLoop:
    return ControlLoop(build_planner(SC), FS)


def state(t: float, v=(0.0, 3.0, 0.0)) -> VehicleState:
    return VehicleState(t, P0.copy(), np.array(v))


def test_no_or_stale_position_brakes_and_holds():
    c = loop()
    d = c.decide(None, math.inf, ObstacleSet.empty(), feed_lost=False)
    assert d.reason is Reason.NO_POSITION
    assert d.setpoint.mode is SetpointMode.BRAKE_HOLD
    assert not d.setpoint.velocity_ned_mps.any()
    d = c.decide(state(1.0), 0.6, ObstacleSet.empty(), feed_lost=False)
    assert d.reason is Reason.STALE_POSITION
    assert d.setpoint.mode is SetpointMode.BRAKE_HOLD
    assert d.time_boot_ms == 1000


def test_fresh_position_plans_once_per_position():
    c = loop()
    d1 = c.decide(state(2.0), 0.01, ObstacleSet.empty(), feed_lost=False)
    assert d1.reason is Reason.PLANNED
    assert d1.time_boot_ms == 2000
    d2 = c.decide(state(2.0), 0.3, ObstacleSet.empty(), feed_lost=False)  # watchdog
    assert d2.reason is Reason.REPEAT
    assert d2.setpoint is d1.setpoint
    assert c.stats.planned == 1


def test_a_planner_exception_brakes_and_the_loop_goes_on(monkeypatch):
    c = loop()

    def boom(*_a, **_k):
        raise RuntimeError("bug")

    monkeypatch.setattr(c.planner, "step", boom)
    d = c.decide(state(3.0), 0.01, ObstacleSet.empty(), feed_lost=False)
    assert d.reason is Reason.PLANNER_ERROR
    assert d.setpoint.mode is SetpointMode.BRAKE_HOLD
    assert c.stats.last_error == "RuntimeError: bug"
    monkeypatch.undo()
    assert (
        c.decide(state(3.02), 0.01, ObstacleSet.empty(), feed_lost=False).reason is Reason.PLANNED
    )


def test_a_planner_exception_mid_path_keeps_the_progress_along_the_path(monkeypatch):
    c = loop()
    t = 0.0
    for _ in range(500):  # 10 s along the path, the vehicle where the reference is
        t += 0.02
        p = np.array(c.planner.path.sample(c.planner.path_time_s)[0])
        c.decide(VehicleState(t, p, np.zeros(3)), 0.01, ObstacleSet.empty(), feed_lost=False)
    tau = c.planner.path_time_s
    assert tau > 5.0

    def boom(*_a, **_k):
        raise RuntimeError("bug")

    monkeypatch.setattr(c.planner, "step", boom)
    c.decide(VehicleState(t + 0.02, p, np.zeros(3)), 0.01, ObstacleSet.empty(), feed_lost=False)
    monkeypatch.undo()
    assert c.planner.path_time_s == tau  # not back to the path's start
    d = c.decide(VehicleState(t + 0.04, p, np.zeros(3)), 0.01, ObstacleSet.empty(), feed_lost=False)
    assert d.reason is Reason.PLANNED
    assert c.planner.path_time_s >= tau
    # it pulls along the path, not back to where the path starts
    start = np.array(c.planner.path.sample(0.0)[0])
    assert float(np.dot(d.setpoint.velocity_ned_mps, start - p)) <= 0.0


def test_feed_lost_caps_the_horizontal_speed():
    c = loop()
    for k in range(100):  # let the velocity setpoint build up along the path
        d = c.decide(state(4.0 + 0.02 * k), 0.01, ObstacleSet.empty(), feed_lost=k >= 99)
    assert d.reason is Reason.FEED_LOST_CAPPED
    v = d.setpoint.velocity_ned_mps
    assert math.hypot(v[0], v[1]) <= 1.0 + 1e-9


@given(
    st.floats(0, 1e4, allow_nan=False),
    st.floats(0, 5, allow_nan=False),
    st.tuples(*(st.floats(-50, 50),) * 3),
    st.booleans(),
)
def test_every_decision_is_finite_and_within_limits(t, age, v, lost):
    c = loop()
    d = c.decide(state(t, v), age, ObstacleSet.empty(), feed_lost=lost)
    vel = tuple(d.setpoint.velocity_ned_mps.tolist())
    acc = tuple(d.setpoint.accel_ned_mps2.tolist())
    assert setpoint_violations(vel, acc, Limits.of(SC.limits)) == []
    if age > FS.position_stale_s:
        assert d.setpoint.mode is SetpointMode.BRAKE_HOLD
