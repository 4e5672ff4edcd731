"""Scenario files: the shipped ones load; bad ones fail naming the field and the rule."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.cli import main
from companion.errors import ConfigError
from sim_bridge.scenario import load_scenario

SHIPPED = ["paper", "trap", "crossing", "forest"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_load(name, configs):
    sc = load_scenario(configs / "scenarios" / f"{name}.toml")
    assert sc.name == name
    assert load_scenario(name) == sc  # by name, too


def test_paper_scenario_is_the_papers_setting():
    sc = load_scenario("paper")
    assert sc.duration_s == 800.0
    assert sc.path.kind == "helix"
    static = [o for o in sc.obstacles if o.motion is None]
    moving = [o for o in sc.obstacles if o.motion is not None]
    assert (len(static), len(moving)) == (2, 2)
    mean = sc.wind.mean_ned_mps
    assert (mean[0] ** 2 + mean[1] ** 2 + mean[2] ** 2) ** 0.5 == pytest.approx(10.0)
    assert all(s > 0 for s in sc.wind.variation_std_ned_mps)


def write(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(body)
    return p


BASE = """
name = "t"
duration_s = 10.0
[path]
kind = "waypoints"
points_ned_m = [[0.0, 0.0, -10.0], [10.0, 0.0, -10.0]]
speed_mps = 2.0
"""


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        ("colour = 'red'\n", "colour"),  # unknown key
        ("[[obstacles]]\nid='a'\ncenter_ned_m=[1.0,1.0,-5.0]\nradius_m=-1.0\n", "radius_m"),
        ("[limits]\nmax_tilt_deg = 95.0\n", "limits.max_tilt_deg"),
        ("[workspace]\nradius_m = 5.0\n", "path leaves the workspace"),
        (
            (
                "[[obstacles]]\nid='a'\ncenter_ned_m=[1.0,1.0,-5.0]\nradius_m=1.0\n"
                "[[obstacles]]\nid='a'\ncenter_ned_m=[3.0,1.0,-5.0]\nradius_m=1.0\n"
            ),
            "unique",
        ),
        (
            (
                "[[obstacles]]\nid='a'\ncenter_ned_m=[1.0,1.0,-5.0]\nradius_m=1.0\n"
                "[obstacles.motion]\nkind='teleport'\n"
            ),
            "obstacles.0.motion",
        ),
        ("[planner]\nkind = 'magic'\n", "planner.kind"),
        ("[wind]\ncorrelation_time_s = nan\n", "wind.correlation_time_s"),
    ],
)
def test_bad_scenarios_name_field_and_rule(tmp_path, extra, needle):
    path = write(tmp_path, BASE + extra)
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    assert needle in str(exc.value)


def test_sim_exit_code_2_for_a_bad_file(tmp_path, capsys):
    p = write(tmp_path, BASE.replace("duration_s = 10.0", "duration_s = -1.0"))
    assert main(["sim", "--scenario", str(p)]) == 2
    err = capsys.readouterr().err
    assert "duration_s" in err
    assert "greater than 0" in err


def test_sim_exit_code_2_for_a_missing_or_broken_file(tmp_path, capsys):
    assert main(["sim", "--scenario", str(tmp_path / "nope.toml")]) == 2
    assert "file not found" in capsys.readouterr().err
    p = write(tmp_path, "name = [unclosed")
    assert main(["sim", "--scenario", str(p)]) == 2
    assert "TOML syntax error" in capsys.readouterr().err
