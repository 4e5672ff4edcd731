"""Recorded flights for tests that read the project's own tlogs (replay, report).

``crossing_flight`` (session scope) flies the ``crossing`` scenario once per test run with
``companion demo`` (sim-bridge PX4 personality and the companion daemon as two processes,
lockstep over loopback UDP, obstacles on MAVLink) and returns the output folder: it holds
``flight.tlog``, ``metrics.json``, the ``companion.toml`` the daemon ran with, and the logs.
Tests must not modify the folder (copy what they change).

``crossing_mqtt_flight`` (session scope) is the same flight with the movers fed over MQTT:
a private Mosquitto on a free loopback port (tests/mqtt_broker.py) for the flight's
duration, so the tlog holds the recorded MQTT feeds (companion.obstacles.feed_record).

Register with ``pytest_plugins = ["tests.flights"]`` (done in ``tests/conftest.py``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from fpid_harness.demo import run_demo
from fpid_harness.mosquitto import free_port
from tests.mqtt_broker import running_broker


@pytest.fixture(scope="session")
def crossing_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("crossing_flight")
    m = run_demo(
        scenario="crossing",
        out_dir=out,
        personality="px4",
        mqtt_url=f"mqtt://127.0.0.1:{free_port()}",  # no broker: MAVLink obstacles
    )
    if m["companion_exit_code"] != 0 or m["setpoints_sent"] < 100:
        pytest.fail(f"the recorded flight did not fly: {m}; see {out}/companion.log")
    return out


@pytest.fixture(scope="session")
def crossing_mqtt_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("crossing_mqtt_flight")
    with running_broker(tmp_path_factory.mktemp("crossing_mqtt_broker")) as broker:
        m = run_demo(scenario="crossing", out_dir=out, personality="px4", mqtt_url=broker.url)
    if (
        m["companion_exit_code"] != 0
        or m["setpoints_sent"] < 100
        or m["obstacle_source"] != "mqtt"
        or not m.get("sim_bridge", {}).get("mqtt", {}).get("published")
    ):
        pytest.fail(f"the MQTT-fed flight did not fly: {m}; see {out}/companion.log")
    return out
