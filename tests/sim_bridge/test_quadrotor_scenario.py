"""The paper scenario flown in-process by the full 6-DOF quadrotor and its PX4-style cascade."""

from __future__ import annotations

from sim_bridge.runner import run_scenario
from sim_bridge.scenario import load_scenario


def test_the_quadrotor_flies_the_paper_scenario_without_collisions():
    m = run_scenario(load_scenario("paper"), planner="fpid", plant="quadrotor").metrics
    assert m["plant"] == "quadrotor"
    assert m["completed"]
    assert m["collisions"] == 0
    assert m["geofence_violations"] == 0
    assert m["tracking_rms_m"] < 3.0
