"""`companion demo`: sim-bridge and the companion as two processes, lockstep over loopback
UDP; the flight record and its metrics come out (a smoke test of the whole loop)."""

from __future__ import annotations

import json

import pytest

from companion.cli import main
from companion.io.tlog import iter_tlog
from tests.helpers import free_tcp_port


@pytest.mark.parametrize(
    "personality",
    [
        "px4",
        # the ArduPilot personality is flown end to end in the default tier by
        # tests/sim_bridge/test_sitl_udp.py and in memory by tests/test_core.py
        pytest.param("ardupilot", marks=pytest.mark.slow),
    ],
)
def test_demo_flies_crossing_in_lockstep_over_mavlink(tmp_path, capsys, personality):
    out = tmp_path / "demo"
    rc = main(
        [
            "demo",
            "--scenario",
            "crossing",
            "--out",
            str(out),
            "--json",
            "--personality",
            personality,
            "--mqtt",
            f"mqtt://127.0.0.1:{free_tcp_port()}",  # no broker: obstacles on MAVLink
        ]
    )
    m = json.loads(capsys.readouterr().out)
    # the whole crossing, without touching a mover (they are timed to meet the vehicle on
    # its path: a companion that engaged late, leaving the vehicle hovering at the start,
    # was hit there)
    assert m["completed"], m
    assert m["collisions"] == 0, m["min_clearance_by_obstacle_m"]
    assert rc == 0
    assert m["obstacle_source"] == "mavlink"
    assert m["personality"] == personality
    assert m["companion_exit_code"] == 0  # SIGTERM: clean stop
    assert m["sim_bridge_exit_code"] == 0
    assert m["sim_bridge"]["lockstep_frames"] > 1000  # it really ran in lockstep
    assert m["setpoints_sent"] > 1000
    assert 40 <= m["setpoint_rate_hz"] <= 60  # one per 50 Hz position, in simulated time
    assert m["limit_violations"] == 0
    assert json.loads((out / "metrics.json").read_text()) == m
    names = set()
    for rec in iter_tlog(out / "flight.tlog"):
        names.add(rec.frame[7] if rec.frame[0] == 0xFD else rec.frame[5])
    assert {0, 32, 84, 251} <= names  # HEARTBEAT, LOCAL_POSITION_NED, setpoints, gains


@pytest.mark.slow  # two 800 s flights: about a minute each on 2 cores
@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_demo_flies_the_paper_scenario_with_movers_over_mqtt(tmp_path, mqtt_broker, personality):
    """The README's main command, end to end: the paper scenario, lockstep, both
    personalities, the movers on a real Mosquitto: completed without a collision."""
    from fpid_harness.demo import run_demo

    m = run_demo(
        scenario="paper",
        out_dir=tmp_path / "demo",
        personality=personality,
        mqtt_url=mqtt_broker.url,
    )
    assert m["obstacle_source"] == "mqtt"
    assert m["companion_exit_code"] == 0
    assert m["sim_bridge_exit_code"] == 0
    assert m["completed"], m
    assert m["collisions"] == 0
    assert m["limit_violations"] == 0
    assert m["min_clearance_m"] > 0
    assert 40 <= m["setpoint_rate_hz"] <= 60
    # every mover was there, and the companion took them from the broker
    assert set(m["min_clearance_by_obstacle_m"]) >= {"tree_1", "tree_2", "bird_1"}
