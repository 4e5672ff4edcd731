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

With several pytest-xdist workers, each flight is flown once per test run, not once per
worker: the first worker to need it flies it into a folder the workers share, under a file
lock; the others wait for it and read the same folder (a flight that failed is flown again
by the next worker that needs it, and fails there too).
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Callable
from pathlib import Path

import pytest

from fpid_harness.demo import run_demo
from tests.helpers import free_tcp_port
from tests.mqtt_broker import running_broker


def _flown_once(
    tmp_path_factory: pytest.TempPathFactory, name: str, fly: Callable[[Path], None]
) -> Path:
    """``fly(folder)`` once per test run, shared by the workers (module notes)."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        out = tmp_path_factory.mktemp(name)
        fly(out)
        return out
    shared = tmp_path_factory.getbasetemp().parent  # the run's folder, above the workers'
    with (shared / f"{name}.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        out = shared / name
        done = out / ".flown"
        if not done.exists():
            out.mkdir(exist_ok=True)
            fly(out)
            done.touch()
    return out


@pytest.fixture(scope="session")
def crossing_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _flown_once(tmp_path_factory, "crossing_flight", _fly_crossing)


def _fly_crossing(out: Path) -> None:
    m = run_demo(
        scenario="crossing",
        out_dir=out,
        personality="px4",
        mqtt_url=f"mqtt://127.0.0.1:{free_tcp_port()}",  # no broker: MAVLink obstacles
    )
    if m["companion_exit_code"] != 0 or m["setpoints_sent"] < 100:
        pytest.fail(f"the recorded flight did not fly: {m}; see {out}/companion.log")


@pytest.fixture(scope="session")
def crossing_mqtt_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _flown_once(tmp_path_factory, "crossing_mqtt_flight", _fly_crossing_mqtt)


def _fly_crossing_mqtt(out: Path) -> None:
    workdir = out.parent / f"{out.name}_broker"
    workdir.mkdir(exist_ok=True)
    with running_broker(workdir) as broker:
        m = run_demo(scenario="crossing", out_dir=out, personality="px4", mqtt_url=broker.url)
    if (
        m["companion_exit_code"] != 0
        or m["setpoints_sent"] < 100
        or m["obstacle_source"] != "mqtt"
        or not m.get("sim_bridge", {}).get("mqtt", {}).get("published")
    ):
        pytest.fail(f"the MQTT-fed flight did not fly: {m}; see {out}/companion.log")
