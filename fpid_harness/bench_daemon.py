"""The daemon's own benchmarks: latency and CPU of ``companion run`` in real time.

:func:`bench_daemon_realtime` flies the paper scenario in real time: sim-bridge (PX4
personality, its own process) on loopback UDP, ``companion run`` (its own process) with
telemetry at 50 Hz, and 100 moving obstacles published on a private Mosquitto broker at
10 Hz by this process, all of which the planner uses every tick. Once the daemon streams
setpoints (booted, pre-arm checks passed, engaged; at most ``warmup_s``) and a second
more, it measures over a fixed window:

* ``e2e_latency_ms`` (p50, p99, max): for every setpoint the daemon sent, the time from
  receiving the LOCAL_POSITION_NED it was planned from (the setpoint carries that
  position's ``time_boot_ms``) to handing the setpoint to the OS. Both instants are the
  daemon's own tlog timestamps (taken as the frame is received and sent, microseconds;
  the tlog's link bits blur them by at most 3 us), so the figure is the daemon's
  reaction time, without the loopback's or sim-bridge's share;
* ``daemon_cpu_percent``: the daemon's user + system CPU time over the window, as a
  percentage of one core (from ``/proc/PID/stat``; start-up excluded);
* ``e2e_obstacles_used``: the largest obstacle set the daemon recorded using (proof the
  100 MQTT obstacles were in the plan, from the tlog's obstacle record).

Everything stays on 127.0.0.1. Needs a ``mosquitto`` binary (the broker is private, on a
free port); without one the result says so instead of measuring something else.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Self

import numpy as np

from companion.io.tlog import LINK_RECEIVED, LINK_SENT, iter_tlog
from companion.link.codec import MavlinkCodec
from companion.obstacles.record import ObstacleRecordReader
from companion.obstacles.schema import ObstacleFeed, encode_payload
from companion.planner.types import ObstacleSet
from fpid_harness.demo import write_companion_toml
from fpid_harness.mosquitto import MosquittoBroker, find_mosquitto
from fpid_harness.ports import free_udp_port

__all__ = ["bench_daemon_realtime", "latency_from_tlog", "moving_obstacles"]

_PROJECT_ROOT = Path(__file__).resolve().parent.parent
_TOPIC = "fpid-apfm/bench"
_MSG_LPN = 32
_MSG_SETPOINT = 84


def moving_obstacles(n: int, t_s: float, seed: int = 3) -> ObstacleSet:
    """``n`` small movers over the paper workspace at ``t_s``, high above the path.

    They are inside the workspace and within reach of the field's computation (the planner
    evaluates every obstacle every tick), but 40 m or more above the helix, so the flight
    itself is the same as without them.
    """
    rng = np.random.default_rng(seed)
    c0 = np.column_stack(
        (rng.uniform(-40, 40, n), rng.uniform(-40, 40, n), rng.uniform(-100, -70, n))
    )
    v = rng.normal(0.0, 1.0, (n, 3))
    v[:, 2] = 0.0
    c = c0 + v * t_s
    c[:, :2] = (c[:, :2] + 45.0) % 90.0 - 45.0  # wrap, staying over the workspace
    return ObstacleSet(tuple(f"mover-{i}" for i in range(n)), c, v, np.full(n, 0.5), np.zeros(n))


class _Publisher:
    """100 obstacles at 10 Hz on the broker, from a thread with its own event loop."""

    def __init__(self, port: int, n: int, rate_hz: float) -> None:
        self.port, self.n, self.rate_hz = port, n, rate_hz
        self.published = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name="bench mqtt", daemon=True)

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(10)

    def _main(self) -> None:
        try:
            asyncio.run(self._run())
        except Exception as exc:  # noqa: BLE001 - reported in the result, not raised in a thread
            self.error = exc

    async def _run(self) -> None:
        import aiomqtt  # noqa: PLC0415

        t0 = time.monotonic()
        period = 1.0 / self.rate_hz
        async with aiomqtt.Client("127.0.0.1", self.port, identifier="fpid-bench") as client:
            k = 0
            while not self._stop.is_set():
                t = k * period
                feed = ObstacleFeed.from_obstacle_set(
                    moving_obstacles(self.n, t), seq=k, t_s=t, ttl_s=1.0, source="bench"
                )
                await client.publish(_TOPIC, encode_payload(feed), qos=0)
                self.published += 1
                k += 1
                await asyncio.sleep(max(0.0, t0 + k * period - time.monotonic()))


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a live process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def latency_from_tlog(
    path: Path, *, from_us: int = 0, to_us: int | None = None, component_id: int = 191
) -> dict[str, Any]:
    """Receive -> send latency of each setpoint in a daemon's tlog (see the module notes)."""
    codec = MavlinkCodec(system_id=254, component_id=250)
    received: dict[int, int] = {}
    lat_us: list[int] = []
    obstacles = ObstacleRecordReader()
    for rec in iter_tlog(path):
        msg = codec.receive_frame(rec.frame)
        if msg is None:
            continue
        obstacles.feed(msg)
        mid = msg.get_msgId()
        ts = rec.timestamp_us & ~3
        if mid == _MSG_LPN and rec.link == LINK_RECEIVED:
            received.setdefault(int(msg.time_boot_ms), ts)
        elif (
            mid == _MSG_SETPOINT
            and rec.link == LINK_SENT
            and msg.get_srcComponent() == component_id
            and ts >= from_us
            and (to_us is None or ts <= to_us)
        ):
            t_rx = received.get(int(msg.time_boot_ms))
            if t_rx is not None:
                lat_us.append(ts - t_rx)
    obstacles.finish()
    used = max((s.obstacles.count for s in obstacles.snapshots), default=0)
    if not lat_us:
        return {"p50": None, "p99": None, "max": None, "samples": 0, "obstacles_used": used}
    ms = np.asarray(lat_us, dtype=np.float64) / 1000.0
    return {
        "p50": round(float(np.percentile(ms, 50)), 3),
        "p99": round(float(np.percentile(ms, 99)), 3),
        "max": round(float(ms.max()), 3),
        "samples": len(lat_us),
        "obstacles_used": used,
    }


def _wait_streaming(tlog: Path, timeout_s: float, alive: Callable[[], bool]) -> bool:
    """Wait until the daemon's tlog shows it streaming setpoints (it flushes every 1 s)."""
    deadline = time.monotonic() + timeout_s
    codec = MavlinkCodec(system_id=254, component_id=250)
    while time.monotonic() < deadline and alive():
        time.sleep(0.5)
        if not tlog.exists():
            continue
        for rec in iter_tlog(tlog):
            m = codec.receive_frame(rec.frame) if rec.link == LINK_SENT else None
            if m is not None and m.get_msgId() == _MSG_SETPOINT:
                return True
    return False


def bench_daemon_realtime(
    *, warmup_s: float = 60.0, window_s: float = 20.0, n_obstacles: int = 100
) -> dict[str, Any]:
    """Run the measurement described in the module notes; returns the figures."""
    binary = find_mosquitto()
    if binary is None:
        return {"error": "no mosquitto binary (apt-get install mosquitto)"}
    from sim_bridge.scenario import resolve_scenario_path  # noqa: PLC0415

    scenario = resolve_scenario_path("paper").resolve()
    with tempfile.TemporaryDirectory(prefix="fpid-bench-daemon-") as tmp:
        d = Path(tmp)
        broker = MosquittoBroker(binary=binary, workdir=d)
        broker.start()
        try:
            return _measure(d, broker.port, scenario, warmup_s, window_s, n_obstacles)
        finally:
            broker.stop()


def _measure(
    d: Path, mqtt_port: int, scenario: Path, warmup_s: float, window_s: float, n: int
) -> dict[str, Any]:
    port = free_udp_port()
    tlog = d / "flight.tlog"
    cfg = write_companion_toml(
        d / "companion.toml",
        endpoint=f"udpin:127.0.0.1:{port}",
        scenario=scenario,
        tlog=tlog,
        mqtt_url=f"mqtt://127.0.0.1:{mqtt_port}",
        mqtt_topic=_TOPIC,
        extra='[obstacles]\nmax_obstacles = 256\n[log]\nlevel = "warning"\n',
    )
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with (
        _Publisher(mqtt_port, n, 10.0) as pub,
        (d / "companion.log").open("wb") as clog,
        (d / "sim_bridge.log").open("wb") as slog,
    ):
        comp = subprocess.Popen(  # noqa: S603 - our own interpreter and module
            [sys.executable, "-m", "companion.cli", "run", "--config", str(cfg)],
            stdout=clog,
            stderr=subprocess.STDOUT,
            cwd=_PROJECT_ROOT,
            env=env,
        )
        sim = subprocess.Popen(  # noqa: S603
            [
                sys.executable,
                "-m",
                "sim_bridge.cli",
                "--scenario",
                str(scenario),
                "--duration",
                str(warmup_s + window_s + 30.0),
                "--endpoint",
                f"udpout:127.0.0.1:{port}",
            ],
            stdout=slog,
            stderr=subprocess.STDOUT,
            cwd=_PROJECT_ROOT,
            env=env,
        )
        try:
            engaged = _wait_streaming(tlog, warmup_s, lambda: comp.poll() is None)
            time.sleep(1.0)  # past the engagement's transient
            alive = engaged and comp.poll() is None and sim.poll() is None
            cpu0, w0, t0_us = _cpu_s(comp.pid), time.monotonic(), int(time.time() * 1e6)
            time.sleep(window_s)
            cpu1, w1, t1_us = _cpu_s(comp.pid), time.monotonic(), int(time.time() * 1e6)
            alive = alive and comp.poll() is None
        finally:
            for p in (comp, sim):
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in (comp, sim):
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(15)
                if p.poll() is None:
                    p.kill()
    lat = latency_from_tlog(tlog, from_us=t0_us, to_us=t1_us)
    rate = lat["samples"] / window_s
    out: dict[str, Any] = {
        "e2e_latency_ms": {k: lat[k] for k in ("p50", "p99", "max")},
        "daemon_cpu_percent": round(100.0 * (cpu1 - cpu0) / (w1 - w0), 1),
        "e2e_setpoint_rate_hz": round(rate, 1),
        "e2e_obstacles_used": lat["obstacles_used"],
        "e2e_mqtt_published": pub.published,
    }
    problems = []
    if not alive:
        problems.append("not streaming within the warm-up, or a process exited")
    if pub.error is not None:
        problems.append(f"publisher: {pub.error!r}")
    if not math.isclose(rate, 50.0, rel_tol=0.2):
        problems.append(f"setpoints at {rate:.1f} Hz, not 50 Hz: not engaged for the whole window")
    if lat["obstacles_used"] < n:
        problems.append(f"the planner used at most {lat['obstacles_used']} of {n} obstacles")
    if problems:
        out["e2e_problems"] = problems
    return out
