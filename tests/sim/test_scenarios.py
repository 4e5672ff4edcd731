"""Scenario runs in-process: the paper's claims, flown."""

from __future__ import annotations

import json

import pytest

from companion.cli import main
from sim_bridge.runner import run_scenario
from sim_bridge.scenario import load_scenario

SIM_KEYS = {
    "scenario",
    "planner",
    "duration_s",
    "wall_s",
    "completed",
    "collisions",
    "min_clearance_m",
    "min_clearance_by_obstacle_m",
    "path_length_m",
    "tracking_rms_m",
    "rms_jerk_mps3",
    "max_lateral_accel_mps2",
    "max_tilt_deg",
    "max_speed_mps",
    "limit_violations",
}


@pytest.fixture(scope="module")
def paper_fpid():
    return run_scenario(load_scenario("paper"), planner="fpid", trace=True)


def test_paper_fpid_completes_without_collision(paper_fpid):
    m = paper_fpid.metrics
    assert m["completed"]
    assert m["collisions"] == 0
    assert m["limit_violations"] == 0
    assert m["min_clearance_m"] > 0.5
    assert m["duration_s"] > 700


def test_paper_has_repeated_close_passes_to_every_obstacle(paper_fpid):
    """Figs 9-12: the distance to each obstacle dips again and again."""
    import numpy as np

    from companion.mission.world import World

    sc = load_scenario("paper")
    tr = paper_fpid.trace
    world = World(sc.obstacles, sc.workspace)
    dists: dict[str, list[float]] = {o.id: [] for o in sc.obstacles}
    for t, p in zip(tr.t_s, tr.position, strict=True):
        world.advance_to(t)
        for oid, dist in zip(
            world.snapshot().ids, world.snapshot().surface_distances(*p), strict=True
        ):
            dists[oid].append(dist)
    for oid, samples in dists.items():
        d = np.array(samples)
        close = d < 8.0
        passes = int(np.count_nonzero(close[1:] & ~close[:-1]))
        assert passes >= 3, (oid, passes, float(d.min()))


def test_paper_gains_vary_over_the_flight(paper_fpid):
    """Figs 6-8: the fuzzy system keeps adapting k_a, k_b and zeta."""
    import numpy as np

    g = np.array(paper_fpid.trace.gains)
    assert np.all(np.isfinite(g))
    assert np.all(g.std(axis=0) > 0.01 * (g.max(axis=0) - g.min(axis=0) + 1e-9))
    assert np.all(g.max(axis=0) - g.min(axis=0) > 0)


def test_crossing_fpid_avoids_every_mover():
    m = run_scenario(load_scenario("crossing"), planner="fpid").metrics
    assert m["completed"]
    assert m["collisions"] == 0
    assert m["limit_violations"] == 0


def test_crossing_classic_baseline_collides():
    """The comparison the paper makes: the fixed-gain field without obstacle velocities."""
    m = run_scenario(load_scenario("crossing"), planner="classic").metrics
    assert m["collisions"] > 0


def test_trap_fpid_escapes_and_classic_stays_stuck():
    sc = load_scenario("trap")
    f = run_scenario(sc, planner="fpid").metrics
    c = run_scenario(sc, planner="classic").metrics
    assert f["completed"]
    assert f["collisions"] == 0
    assert f["escape_episodes"] >= 1
    assert not c["completed"]
    assert c["duration_s"] == sc.duration_s  # ran out of time inside the U


def test_forest_fpid_survey_without_collision():
    m = run_scenario(load_scenario("forest"), planner="fpid").metrics
    assert m["completed"]
    assert m["collisions"] == 0


def test_runs_are_deterministic():
    sc = load_scenario("crossing")
    a = run_scenario(sc).metrics
    b = run_scenario(sc).metrics
    for k in ("wall_s", "realtime_factor"):
        a.pop(k)
        b.pop(k)
    assert a == b


def test_cli_sim_json_has_every_key_and_exit_codes(capsys):
    assert main(["sim", "--scenario", "crossing", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert set(m) >= SIM_KEYS
    assert m["planner"] == "fpid"
    # the classic baseline collides in the crossing: exit code 1
    assert main(["sim", "--scenario", "crossing", "--planner", "classic", "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["collisions"] > 0


def test_cli_sim_human_summary(capsys):
    assert main(["sim", "--scenario", "trap"]) == 0
    out = capsys.readouterr().out
    assert "completed" in out
    assert "closest 8 of 37" in out
