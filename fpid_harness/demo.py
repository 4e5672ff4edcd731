"""``companion demo``: sim-bridge and the companion as two processes, MAVLink over loopback
UDP in lockstep, flying a scenario; then the flight's metrics from its tlog alone.

Steps: write a companion configuration into ``DIR`` (link ``udpin`` on a free loopback
port, arming and takeoff allowed, tlog ``DIR/flight.tlog``, MQTT on when a broker answers
at the URL), start ``companion run`` and wait until it listens, start ``sim-bridge
--lockstep --lockstep-depth 2`` (the movers published on MQTT when the broker is there,
with its MAVLink obstacle broadcasts off; on MAVLink otherwise), wait for the
scenario's duration of simulated time, stop the companion with SIGTERM, and compute
``DIR/metrics.json`` from the tlog: the vehicle's positions and attitude as the autopilot
reported them, the setpoints the companion sent, and the scenario's obstacles moved to
each position's time (the same definitions as ``companion sim --json``).
"""

from __future__ import annotations

import contextlib
import json
import math
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from companion.io.tlog import LINK_SENT, iter_tlog
from companion.io.udp import udp_port_bound
from companion.link.codec import MavlinkCodec
from companion.mission.metrics import FlightMetrics
from companion.mission.world import World
from companion.planner.paths import build_path
from companion.planner.types import Setpoint
from fpid_harness.ports import free_udp_port
from sim_bridge.scenario import Scenario, load_scenario, resolve_scenario_path

__all__ = [
    "broker_reachable",
    "metrics_from_tlog",
    "run_demo",
    "write_companion_toml",
]

_PROJECT_ROOT = Path(__file__).resolve().parent.parent
#: the demo's companion polls its sockets this long before sleeping (wall us): in lockstep
#: sim-bridge answers within a frame's work, and a sleeping process costs a wake-up
DEMO_BUSY_POLL_US = 1000.0
#: sim-bridge computes the next frame while the companion plans (sim_bridge.server)
DEMO_LOCKSTEP_DEPTH = 2


def write_companion_toml(
    path: Path,
    *,
    endpoint: str,
    scenario: str | Path,
    tlog: Path,
    mqtt_url: str | None = None,
    mqtt_enabled: bool | None = None,
    mqtt_topic: str | None = None,
    extra: str = "",
    busy_poll_us: float = 0.0,
) -> Path:
    """The demo's companion configuration: it arms and takes off by itself.

    ``mqtt_enabled`` defaults to whether ``mqtt_url`` is given; ``extra`` is appended
    verbatim (more TOML sections). Strings are written as TOML basic strings.
    ``busy_poll_us``: ``link.busy_poll_us`` (:data:`DEMO_BUSY_POLL_US` for lockstep).
    """
    enabled = mqtt_url is not None if mqtt_enabled is None else mqtt_enabled
    lines = [
        "[link]",
        f"endpoint = {json.dumps(endpoint)}",
        f"busy_poll_us = {busy_poll_us:g}",
        "[mission]",
        f"scenario = {json.dumps(str(scenario))}",
        "[engage]",
        "allow_arm = true",
        "allow_takeoff = true",
        "[mqtt]",
        f"enabled = {'true' if enabled else 'false'}",
    ]
    if mqtt_url is not None:
        lines.append(f"url = {json.dumps(mqtt_url)}")
    if mqtt_topic is not None:
        lines.append(f"topic = {json.dumps(mqtt_topic)}")
    lines += ["[record]", f"tlog = {json.dumps(str(tlog))}", ""]
    path.write_text("\n".join(lines) + extra)
    return path


def _mqtt_only_config(out_dir: Path) -> Path:
    """sim-bridge's configuration with the obstacle broadcasts on MAVLink switched off."""
    path = out_dir / "sim_bridge.toml"
    path.write_text(
        "# written by companion demo: the movers go over MQTT only\n"
        + "".join(
            f"[session.broadcast.{kind}]\nenabled = false\n"
            for kind in ("obstacle_distance", "obstacle_distance_3d", "adsb")
        )
    )
    return path


def _listening(port: int) -> bool:
    """Is the companion's UDP port on 127.0.0.1 bound (from the kernel's tables; where
    they cannot be read, by trying to bind it)?"""
    bound = udp_port_bound("127.0.0.1", port)
    return _port_bound(port) if bound is None else bound


def _port_bound(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def broker_reachable(url: str, timeout_s: float = 1.0) -> bool:
    """Does something accept TCP at the broker URL's host and port?"""
    from companion.io.mqtt_base import parse_broker_url  # noqa: PLC0415

    b = parse_broker_url(url)
    try:
        with socket.create_connection((b.host, b.port), timeout=timeout_s):
            return True
    except OSError:
        return False


class _FlightFromTlog:
    """The metrics' inputs gathered from a tlog's messages, in the order they were logged:
    the setpoints and tracking error the companion sent, the attitude and positions the
    autopilot reported (each position recorded with the latest of the others)."""

    def __init__(self, scenario: Scenario, vehicle_radius_m: float) -> None:
        self.scenario = scenario
        self.world = World(scenario.obstacles, scenario.workspace)
        self.metrics = FlightMetrics(
            tuple(o.id for o in scenario.obstacles),
            scenario.limits,
            scenario.workspace,
            vehicle_radius_m,
        )
        self.end = build_path(scenario.path).end_point
        self.sent = 0
        self.first_sp_us: int | None = None
        self.last_sp_us = 0
        self.tilt = 0.0
        self.last_v: np.ndarray | None = None
        self.last_t = -1.0
        self.last_sp = Setpoint(0.0, np.zeros(3), np.zeros(3))
        self.track_e = 0.0
        self.completed = False
        self.t_end = 0.0
        #: the messages read, by (sent by the companion?, type)
        self.handlers: dict[tuple[bool, str], Callable[[Any], None]] = {
            (True, "SET_POSITION_TARGET_LOCAL_NED"): self._setpoint,
            (True, "NAMED_VALUE_FLOAT"): self._named_float,
            (False, "ATTITUDE"): self._attitude,
            (False, "LOCAL_POSITION_NED"): self._position,
        }

    def _setpoint(self, msg: Any) -> None:
        self.sent += 1
        stamp_us = int(msg.time_boot_ms) * 1000  # the vehicle's (simulated) clock
        self.first_sp_us = stamp_us if self.first_sp_us is None else self.first_sp_us
        self.last_sp_us = stamp_us
        vel = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        acc = np.array([msg.afx, msg.afy, msg.afz], dtype=np.float64)
        acc[~np.isfinite(acc)] = 0.0
        self.last_sp = Setpoint(msg.time_boot_ms / 1000.0, vel, acc)

    def _named_float(self, msg: Any) -> None:
        if msg.name == "FPID_EM":
            self.track_e = float(msg.value)

    def _attitude(self, msg: Any) -> None:
        self.tilt = math.acos(max(-1.0, min(1.0, math.cos(msg.roll) * math.cos(msg.pitch))))

    def _position(self, msg: Any) -> None:
        t = msg.time_boot_ms / 1000.0
        if t <= self.last_t:
            return
        p = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        a = np.zeros(3) if self.last_v is None else (v - self.last_v) / (t - self.last_t)
        self.world.advance_to(t)
        if self.sent:  # the flight: from the first setpoint on
            self.metrics.record(
                t, p, v, a, self.tilt, self.world.snapshot(), self.last_sp, self.track_e
            )
            if math.dist(p.tolist(), self.end) <= self.scenario.goal_tolerance_m:
                self.completed = True
        self.last_v, self.last_t, self.t_end = v, t, t

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "scenario": self.scenario.name,
            "planner": self.scenario.planner.kind,
            "duration_s": round(self.t_end, 3),
            "completed": self.completed,
        }
        out.update(self.metrics.summary())
        first = self.first_sp_us
        span_s = (self.last_sp_us - first) / 1e6 if first is not None else 0.0
        out["setpoints_sent"] = self.sent
        out["setpoint_rate_hz"] = round(self.sent / span_s, 2) if span_s > 0 else 0.0
        return out


def metrics_from_tlog(path: Path, scenario: Scenario, vehicle_radius_m: float) -> dict[str, Any]:
    """The flight's metrics from its tlog and scenario (see :mod:`companion.mission.metrics`)."""
    codec = MavlinkCodec(system_id=250, component_id=250)
    flight = _FlightFromTlog(scenario, vehicle_radius_m)
    handlers = flight.handlers
    for rec in iter_tlog(path):
        msg = codec.receive_frame(rec.frame)
        if msg is None:
            continue
        handler = handlers.get((rec.link == LINK_SENT, msg.get_type()))
        if handler is not None:
            handler(msg)
    return flight.summary()


def run_demo(
    *,
    scenario: str,
    out_dir: Path,
    personality: str = "px4",
    mqtt_url: str = "mqtt://127.0.0.1:1883",
    timeout_s: float | None = None,
    duration_s: float | None = None,
) -> dict[str, Any]:
    """Fly ``scenario`` (see the module notes); ``duration_s`` cuts the flight short
    (simulated seconds; the scenario's own duration by default), for quick runs."""
    sc_path = resolve_scenario_path(scenario).resolve()
    sc = load_scenario(sc_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    tlog = out_dir / "flight.tlog"
    tlog.unlink(missing_ok=True)
    port = free_udp_port()
    use_mqtt = broker_reachable(mqtt_url)
    cfg = write_companion_toml(
        out_dir / "companion.toml",
        endpoint=f"udpin:127.0.0.1:{port}",
        scenario=sc_path,
        tlog=tlog,
        mqtt_url=mqtt_url,
        mqtt_enabled=use_mqtt,
        busy_poll_us=DEMO_BUSY_POLL_US,
    )
    t0 = time.perf_counter()
    with (out_dir / "companion.log").open("wb") as clog:
        comp = subprocess.Popen(  # noqa: S603 - our own interpreter and module
            [sys.executable, "-m", "companion.cli", "run", "--config", str(cfg)],
            stdout=clog,
            stderr=subprocess.STDOUT,
            cwd=_PROJECT_ROOT,
        )
        sim: subprocess.Popen[str] | None = None
        try:
            cmd = [
                sys.executable,
                "-m",
                "sim_bridge.cli",
                "--scenario",
                str(sc_path),
                "--personality",
                personality,
                "--lockstep",
                "--lockstep-depth",
                str(DEMO_LOCKSTEP_DEPTH),
                "--duration",
                str(sc.duration_s if duration_s is None else duration_s),
                "--endpoint",
                f"udpout:127.0.0.1:{port}",
                "--stats",
            ]
            if use_mqtt:
                # the movers over MQTT, instead of MAVLink (the static obstacles are in the
                # companion's scenario): one feed, as a companion with a broker would have
                cmd += ["--mqtt", mqtt_url, "--config", str(_mqtt_only_config(out_dir))]
            # at once: sim-bridge's start-up overlaps the companion's, and in lockstep it
            # waits, before its first frame, until the companion listens on the port
            sim = subprocess.Popen(  # noqa: S603
                cmd,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                cwd=_PROJECT_ROOT,
            )
            deadline = time.monotonic() + 30.0
            while not _listening(port):
                if comp.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"the companion did not start: see {out_dir}/companion.log")
                time.sleep(0.01)
            limit = timeout_s if timeout_s is not None else 120.0 + sc.duration_s / 5.0
            sim_out, sim_err = sim.communicate(timeout=limit)
            (out_dir / "sim_bridge.log").write_text(sim_err)
        finally:
            if sim is not None and sim.poll() is None:
                sim.kill()
                sim.communicate()
            comp.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                comp.wait(15)
            if comp.poll() is None:
                comp.kill()
    wall = time.perf_counter() - t0
    metrics = metrics_from_tlog(tlog, sc, sc.planner.vehicle_radius_m)
    metrics["wall_s"] = round(wall, 2)
    metrics["obstacle_source"] = "mqtt" if use_mqtt else "mavlink"
    metrics["personality"] = personality
    metrics["companion_exit_code"] = comp.returncode
    metrics["sim_bridge_exit_code"] = sim.returncode
    with contextlib.suppress(json.JSONDecodeError):
        metrics["sim_bridge"] = json.loads(sim_out or "{}")
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics
