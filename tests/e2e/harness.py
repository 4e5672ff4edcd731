"""Shared pieces of the whole-flight failure-injection tests (``tests/e2e``).

Everything is real: sim-bridge runs as its own process (``python -m sim_bridge.cli``), the
companion either as its own process (``python -m companion.cli run``) or as a real asyncio
task of the test (:func:`running_service`: the same :class:`CompanionService` the CLI runs,
so the test can read its counters while it flies), MAVLink goes over loopback UDP (or a
pty), obstacles over a Mosquitto the test starts (``tests/mqtt_broker.py``).

:class:`UdpRelay` sits between sim-bridge and the companion (127.0.0.1 only), forwards both
ways, decodes what passes for the test to look at, and can drop the vehicle->companion
direction on demand (a telemetry outage). It stands in for a wire, so it must not pause:
while it runs, the test process's garbage collector is off (see :class:`UdpRelay`).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

from companion.io.tlog import LINK_SENT, TlogStats, iter_tlog
from companion.link.codec import MavlinkCodec
from companion.service import CompanionService
from companion.settings import load_companion_config
from fpid_harness import demo

# the pure judging helpers live with the in-memory flights (tests/core_flight.py)
from tests.core_flight import PX4_OFFBOARD, hspeed, is_brake

__all__ = [
    "HOST",
    "PX4_OFFBOARD",
    "ROOT",
    "RelayLog",
    "Seen",
    "ServiceRun",
    "TlogRecordMsg",
    "UdpRelay",
    "finish_sim_bridge",
    "flight_story",
    "hspeed",
    "is_brake",
    "log_until",
    "pause_gc",
    "read_tlog",
    "reaped",
    "resume_gc",
    "running_service",
    "start_companion",
    "start_sim_bridge",
    "stop_process",
    "udp_port_bound",
    "wait_for",
    "wait_until_bound",
    "write_companion_toml",
]

ROOT = Path(__file__).resolve().parents[2]
HOST = "127.0.0.1"


def udp_port_bound(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((HOST, port))
        except OSError:
            return True
    return False


def write_companion_toml(
    path: Path, *, endpoint: str, tlog: Path, mqtt_url: str | None = None
) -> Path:
    """The demo's self-arming configuration (fpid_harness.demo), flying the crossing scenario."""
    return demo.write_companion_toml(
        path, endpoint=endpoint, scenario="crossing", tlog=tlog, mqtt_url=mqtt_url
    )


# ---------------------------------------------------------------------------- processes
def start_companion(cfg: Path, log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as fh:
        return subprocess.Popen(
            [sys.executable, "-m", "companion.cli", "run", "--config", str(cfg)],
            cwd=ROOT,
            stdout=fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )


async def wait_until_bound(
    port: int, proc: subprocess.Popen[bytes] | None, limit_s: float = 30
) -> None:
    deadline = time.monotonic() + limit_s
    while not udp_port_bound(port):
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the process exited with {proc.returncode} before binding")
        if time.monotonic() > deadline:
            raise AssertionError(f"nothing bound udp port {port} within {limit_s} s")
        await asyncio.sleep(0.02)


def start_sim_bridge(
    endpoint: str,
    *,
    log: Path,
    scenario: str = "crossing",
    lockstep: bool = False,
    speed: float | None = None,
    duration_s: float | None = None,
    mqtt_url: str | None = None,
    config: Path | None = None,
    extra_endpoints: list[str] | None = None,
) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "sim_bridge.cli", "--scenario", scenario, "--stats"]
    for e in [endpoint, *(extra_endpoints or [])]:
        cmd += ["--endpoint", e]
    if config is not None:
        cmd += ["--config", str(config)]
    if lockstep:
        cmd.append("--lockstep")
    if speed is not None:
        cmd += ["--speed", str(speed)]
    if duration_s is not None:
        cmd += ["--duration", str(duration_s)]
    if mqtt_url is not None:
        cmd += ["--mqtt", mqtt_url]
    with log.open("wb") as fh:
        return subprocess.Popen(
            cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=fh, stdin=subprocess.DEVNULL
        )


def finish_sim_bridge(proc: subprocess.Popen[bytes], limit_s: float = 30) -> dict[str, Any]:
    """Wait for sim-bridge (it stops by itself at --duration), return its --stats JSON."""
    try:
        out, _ = proc.communicate(timeout=limit_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    assert proc.returncode == 0, f"sim-bridge exited with {proc.returncode}"
    stats: dict[str, Any] = json.loads(out.decode() or "{}")
    return stats


def stop_process(proc: subprocess.Popen[Any], limit_s: float = 15) -> int:
    """SIGTERM, wait; SIGKILL if it does not stop (then the test fails on the code)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(limit_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
            return -9
    return proc.returncode


@contextlib.contextmanager
def reaped(*procs: subprocess.Popen[Any]) -> Iterator[None]:
    """Whatever happens in the test, no process it started outlives it."""
    try:
        yield
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)


# ---------------------------------------------------------------------------- in process
@dataclass
class ServiceRun:
    service: CompanionService
    stop: asyncio.Event
    task: asyncio.Task[Any]


_gc_pauses = [0]  # pause_gc() calls not yet resumed (they nest: a relay in a service)
_gc_was_enabled = [True]


def pause_gc() -> None:
    """The test process's garbage collector off (after one collection now), until as many
    :func:`resume_gc` calls. What runs inside the test process stands in for a wire or a
    daemon in its own process: a full collection of pytest's heap takes up to 190 ms on the
    2-core machine, most of PX4's 1 s offboard-loss timeout at ``--speed 4``."""
    if _gc_pauses[0] == 0:
        _gc_was_enabled[0] = gc.isenabled()
        gc.collect()
        gc.disable()
    _gc_pauses[0] += 1


def resume_gc() -> None:
    _gc_pauses[0] -= 1
    if _gc_pauses[0] == 0 and _gc_was_enabled[0]:
        gc.enable()


@contextlib.asynccontextmanager
async def running_service(cfg: Path, port: int | None = None) -> AsyncIterator[ServiceRun]:
    """The daemon as a task of this event loop; stopped (as by SIGTERM) when the block ends.
    The test process's garbage collector is off meanwhile (:func:`pause_gc`)."""
    service = CompanionService(load_companion_config(cfg, environ={}))
    stop = asyncio.Event()
    pause_gc()
    task = asyncio.create_task(service.run(stop), name="companion under test")
    run = ServiceRun(service, stop, task)
    try:
        if port is not None:
            deadline = time.monotonic() + 15
            while not udp_port_bound(port):
                if task.done():
                    task.result()
                assert time.monotonic() < deadline, "the companion did not bind its port"
                await asyncio.sleep(0.02)
        yield run
    finally:
        stop.set()
        try:
            await asyncio.wait_for(task, 15)
        finally:
            resume_gc()


async def wait_for(
    pred: Callable[[], bool], limit_s: float, what: str, step_s: float = 0.02
) -> float:
    """Poll ``pred`` until it holds; return the wall time (time.time()) when it did."""
    deadline = time.monotonic() + limit_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {limit_s} s waiting for {what}")
        await asyncio.sleep(step_s)
    return time.time()


# ---------------------------------------------------------------------------- the relay
@dataclass
class Seen:
    wall_s: float
    msg: Any


@dataclass
class RelayLog:
    setpoints: list[Seen] = field(default_factory=list)  # companion -> vehicle
    positions: list[Seen] = field(default_factory=list)  # vehicle -> companion (all, dropped too)
    heartbeats: list[Seen] = field(default_factory=list)  # the vehicle's
    texts: list[Seen] = field(default_factory=list)  # the vehicle's STATUSTEXT (dropped too)
    dropped_datagrams: int = 0
    forwarded_up: int = 0
    forwarded_down: int = 0


class _Side(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, Any], None]) -> None:
        self._on = on_datagram

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self._on(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP unreachable: keep going
        pass


class UdpRelay:
    """sim-bridge (``udpout`` to :attr:`port`) <-> relay <-> the companion (``udpin`` on
    ``companion_port``). Set :attr:`drop_downlink` to drop vehicle->companion datagrams.

    While it runs, the garbage collector of the test process (where the relay runs) is off
    (:func:`pause_gc`): a wire that stops for a collection of pytest's heap is, against
    sim-bridge at ``--speed 4``, most of PX4's 1 s offboard-loss timeout (CI saw the vehicle
    fail over to RTL that way, mid-test).
    """

    def __init__(self, companion_port: int) -> None:
        self.companion = (HOST, companion_port)
        self.drop_downlink = False
        self.log = RelayLog()
        self._vehicle_addr: Any = None
        self._down_codec = MavlinkCodec(system_id=254, component_id=1)
        self._up_codec = MavlinkCodec(system_id=253, component_id=1)
        self._vehicle_side: asyncio.DatagramTransport | None = None
        self._companion_side: asyncio.DatagramTransport | None = None
        self.port = 0
        self._gc_paused = False

    async def __aenter__(self) -> Self:
        loop = asyncio.get_running_loop()
        pause_gc()
        self._gc_paused = True
        try:
            self._vehicle_side, _ = await loop.create_datagram_endpoint(
                lambda: _Side(self._from_vehicle), local_addr=(HOST, 0)
            )
            self._companion_side, _ = await loop.create_datagram_endpoint(
                lambda: _Side(self._from_companion), local_addr=(HOST, 0)
            )
        except BaseException:
            await self.__aexit__()
            raise
        self.port = int(self._vehicle_side.get_extra_info("sockname")[1])
        return self

    async def __aexit__(self, *exc: object) -> None:
        for t in (self._vehicle_side, self._companion_side):
            if t is not None:
                t.close()
        if self._gc_paused:
            self._gc_paused = False
            resume_gc()

    def _from_vehicle(self, data: bytes, addr: Any) -> None:
        self._vehicle_addr = addr
        now = time.time()
        for msg in self._down_codec.receive_datagram(data):
            name = msg.get_type()
            if name == "LOCAL_POSITION_NED":
                self.log.positions.append(Seen(now, msg))
            elif name == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.log.heartbeats.append(Seen(now, msg))
            elif name == "STATUSTEXT":
                self.log.texts.append(Seen(now, msg))
        if self.drop_downlink:
            self.log.dropped_datagrams += 1
            return
        assert self._companion_side is not None
        self._companion_side.sendto(data, self.companion)
        self.log.forwarded_down += 1

    def _from_companion(self, data: bytes, addr: Any) -> None:
        now = time.time()
        for msg in self._up_codec.receive_datagram(data):
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                self.log.setpoints.append(Seen(now, msg))
        if self._vehicle_addr is not None and self._vehicle_side is not None:
            self._vehicle_side.sendto(data, self._vehicle_addr)
            self.log.forwarded_up += 1


# ---------------------------------------------------------------------------- reading
def log_until(text: str, until_s: float) -> str:
    """The lines of a companion log (``%(asctime)s`` first) stamped before ``until_s``
    (epoch s, this machine's time zone, as the log was written)."""
    out = []
    for line in text.splitlines():
        try:
            local = time.strptime(line[:19], "%Y-%m-%d %H:%M:%S")
            stamp = time.mktime(local) + int(line[20:23]) / 1000.0
        except ValueError:
            continue  # a traceback's continuation line: dropped with its record
        if stamp < until_s:
            out.append(line)
    return "\n".join(out)


def flight_story(companion_log: str, relay: RelayLog, t0: float) -> str:
    """What happened, for a failing assertion's message: the companion's warnings and
    engagement events, the vehicle's STATUSTEXTs and mode changes (as the relay saw them),
    with times relative to ``t0`` where the relay gives them."""
    lines = [
        ln[11:]
        for ln in companion_log.splitlines()
        if " WARNING " in ln or " ERROR " in ln or "engage:" in ln or "cleared" in ln
    ]
    lines += [f"vehicle {s.wall_s - t0:+.3f} s: {s.msg.text}" for s in relay.texts]
    mode = None
    for h in relay.heartbeats:
        if h.msg.custom_mode != mode:
            mode = h.msg.custom_mode
            lines.append(f"vehicle {h.wall_s - t0:+.3f} s: custom_mode {mode}")
    return "\n".join(lines[-60:])


@dataclass
class TlogRecordMsg:
    wall_s: float
    sent: bool
    msg: Any


def read_tlog(path: Path) -> tuple[list[TlogRecordMsg], TlogStats, int]:
    """Every record decoded; the reader's stats; how many frames did not decode."""
    st = TlogStats()
    codec = MavlinkCodec(system_id=250, component_id=250)
    out: list[TlogRecordMsg] = []
    undecoded = 0
    for rec in iter_tlog(path, stats=st):
        msg = codec.receive_frame(rec.frame)
        if msg is None:
            undecoded += 1
            continue
        out.append(TlogRecordMsg(rec.timestamp_us / 1e6, rec.link == LINK_SENT, msg))
    return out, st, undecoded
