"""sim-bridge over real loopback UDP: a pymavlink-style client flies the PX4 personality,
garbage is counted and dropped, lockstep is bit-identical, signing rejects the unsigned,
and the command stops cleanly on SIGTERM."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import suppress
from pathlib import Path
from typing import Any

import pytest

from companion.link.codec import MavlinkCodec, MavMessage, signing_timestamp_from_unix
from sim_bridge.lockstep_client import LockstepClient
from sim_bridge.scenario import load_scenario
from sim_bridge.server import ServerConfig, serve

SCENARIO = load_scenario("paper")
ROOT = Path(__file__).resolve().parents[2]


class Client:
    """A blocking UDP MAVLink peer (udpin on a free loopback port), as a GCS or companion."""

    def __init__(self, codec: MavlinkCodec | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.codec = codec if codec is not None else MavlinkCodec(system_id=255, component_id=190)
        self.peer: tuple[str, int] | None = None
        self.inbox: list[MavMessage] = []

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, self.peer = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            self.inbox.extend(self.codec.receive_datagram(data))

    def wait_for(self, name: str, timeout: float = 5.0, pred=lambda m: True):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for i, m in enumerate(self.inbox):
                if m.get_type() == name and pred(m):
                    del self.inbox[: i + 1]
                    return m
            self.inbox.clear()
            self.pump(0.05)
        raise AssertionError(f"no {name} within {timeout} s")

    def send(self, name: str, **fields) -> None:
        assert self.peer is not None
        self.sock.sendto(self.codec.encode(name, **fields), self.peer)

    def velocity(self, vx: float, vy: float = 0.0, vz: float = 0.0) -> None:
        """A velocity-only SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED, yaw ignored)."""
        self.send(
            "SET_POSITION_TARGET_LOCAL_NED",
            time_boot_ms=0,
            target_system=1,
            target_component=1,
            coordinate_frame=1,
            type_mask=0xDC7,
            x=0.0,
            y=0.0,
            z=0.0,
            vx=vx,
            vy=vy,
            vz=vz,
            afx=0.0,
            afy=0.0,
            afz=0.0,
            yaw=0.0,
            yaw_rate=0.0,
        )

    def command(self, cmd: int, *params: float) -> list[int]:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.send(
            "COMMAND_LONG",
            target_system=1,
            target_component=1,
            command=cmd,
            confirmation=0,
            param1=p[0],
            param2=p[1],
            param3=p[2],
            param4=p[3],
            param5=p[4],
            param6=p[5],
            param7=p[6],
        )
        results = [self.wait_for("COMMAND_ACK", pred=lambda m: m.command == cmd).result]
        with suppress(AssertionError):  # PX4 answers DO_SET_MODE twice
            if cmd == 176:
                results.append(self.wait_for("COMMAND_ACK", 1.0, lambda m: m.command == cmd).result)
        return results


def run_server(cfg: ServerConfig, stop: threading.Event, out: dict[str, Any]) -> threading.Thread:
    async def main() -> None:
        ev = asyncio.Event()

        async def watch() -> None:
            while not stop.is_set():  # noqa: ASYNC110 (bridges a threading.Event)
                await asyncio.sleep(0.02)
            ev.set()

        task = asyncio.create_task(watch())
        out["stats"] = await serve(SCENARIO, cfg, stop=ev, on_ready=lambda a: out.update(addrs=a))
        task.cancel()

    th = threading.Thread(target=asyncio.run, args=(main(),), daemon=True)
    th.start()
    return th


@pytest.fixture
def px4_server():
    client = Client()
    cfg = ServerConfig(endpoints=[f"udpout:127.0.0.1:{client.port}"], speed=5.0)
    stop = threading.Event()
    out: dict[str, Any] = {}
    th = run_server(cfg, stop, out)
    yield client, out
    stop.set()
    th.join(10)
    assert not th.is_alive()


def test_pymavlink_client_flies_the_px4_personality(px4_server):
    c, _out = px4_server
    hb = c.wait_for("HEARTBEAT")
    assert (hb.autopilot, hb.base_mode, hb.custom_mode) == (12, 29, 3 << 16)
    c.send(
        "HEARTBEAT",
        type=6,
        autopilot=8,
        base_mode=0,
        custom_mode=0,
        system_status=0,
        mavlink_version=3,
    )
    assert c.command(511, 32, 20_000) == [0]
    c.wait_for("HEARTBEAT")
    c.pump(1.2)  # 5x real time: past the 4 s pre-arm delay
    assert c.command(400, 1, math.nan) == [0]
    assert c.command(22, *([math.nan] * 7)) == [0]
    c.wait_for("LOCAL_POSITION_NED", 10, lambda m: m.z < -2.2)
    for _ in range(10):
        c.velocity(2.0)
        c.pump(0.01)
    assert c.command(176, 1, 6) == [0, 0]
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        c.velocity(2.0)
        c.pump(0.02)
    c.inbox.clear()
    lp = c.wait_for("LOCAL_POSITION_NED")
    assert lp.vx == pytest.approx(2.0, abs=0.3)
    hb = c.wait_for("HEARTBEAT")
    assert hb.custom_mode == 6 << 16
    assert hb.base_mode == 157


def test_garbage_datagrams_are_counted_and_dropped(px4_server):
    c, _out = px4_server
    c.wait_for("HEARTBEAT")
    rng = __import__("random").Random(1)
    good = c.codec.encode(
        "HEARTBEAT",
        type=6,
        autopilot=8,
        base_mode=0,
        custom_mode=0,
        system_status=0,
        mavlink_version=3,
    )
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    for k in range(300):
        kind = k % 3
        if kind == 0:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
        elif kind == 1:
            data = good[: rng.randrange(1, len(good))]
        else:
            data = bytes(bad_crc)
        c.sock.sendto(data, c.peer)
    c.send(
        "HEARTBEAT",
        type=6,
        autopilot=8,
        base_mode=0,
        custom_mode=0,
        system_status=0,
        mavlink_version=3,
    )
    # the simulation keeps its rate: 1 s of wall at 5x brings about 5 heartbeats
    c.inbox.clear()
    t0 = time.monotonic()
    c.pump(1.0)
    n = sum(1 for m in c.inbox if m.get_type() == "HEARTBEAT")
    assert 4 <= n <= 6, (n, time.monotonic() - t0)


def lockstep_run(
    seconds: float,
    spin_us: float = 1000.0,
    *,
    depth: int = 1,
    velocity_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> tuple[list[bytes], dict[str, Any]]:
    """sim-bridge in lockstep with a LockstepClient: the datagrams it received, the stats."""
    client = LockstepClient(
        rate_hz=50, velocity_ned_mps=velocity_ned_mps, record=True, spin_us=spin_us
    )
    cfg = ServerConfig(
        endpoints=[f"udpout:127.0.0.1:{client.port}"],
        lockstep=True,
        lockstep_depth=depth,
        duration_s=seconds,
        lockstep_spin_us=spin_us,
    )
    stop = threading.Event()
    out: dict[str, Any] = {}
    th = run_server(cfg, stop, out)
    res = client.run(int(seconds * 1000))
    th.join(20)
    client.close()
    return res.received, out


def test_lockstep_gives_bit_identical_telemetry():
    # the second run sleeps in every wait where the first polls (busy waits): how the
    # answer is waited for changes nothing the simulation does
    a, out_a = lockstep_run(6.0)
    b, out_b = lockstep_run(6.0, spin_us=0.0)
    assert out_a["stats"].lockstep_timeouts == 0
    assert 0.0 < out_a["stats"].lockstep_wait_s < out_a["stats"].wall_s
    assert 0.0 < out_b["stats"].lockstep_wait_s < out_b["stats"].wall_s
    # every frame after the first position (which goes out in the first frame) in lockstep
    assert out_a["stats"].lockstep_frames == out_a["stats"].frames - 1 > 0
    assert len(a) >= 290  # one datagram per 20 ms frame, several frames in each
    assert a == b


def test_signing_rejects_unsigned_commands_and_counts_them():
    key = bytes(range(32))
    signed = MavlinkCodec(
        system_id=255,
        component_id=190,
        signing_key=key,
        timestamp_source=lambda: signing_timestamp_from_unix(time.time()),
    )
    c_signed = Client(signed)
    c_plain = Client()
    cfg = ServerConfig(
        endpoints=[f"udpout:127.0.0.1:{c_signed.port}", f"udpout:127.0.0.1:{c_plain.port}"],
        speed=5.0,
        session={"signing_key_hex": key.hex()},
    )
    stop = threading.Event()
    out: dict[str, Any] = {}
    th = run_server(cfg, stop, out)
    try:
        assert c_signed.wait_for("HEARTBEAT").get_signed()
        c_plain.wait_for("HEARTBEAT")
        c_plain.send(
            "COMMAND_LONG",
            target_system=1,
            target_component=1,
            command=511,
            confirmation=0,
            param1=32.0,
            param2=20_000.0,
            param3=0.0,
            param4=0.0,
            param5=0.0,
            param6=0.0,
            param7=0.0,
        )
        with pytest.raises(AssertionError):
            c_plain.wait_for("COMMAND_ACK", 1.0)
        assert c_signed.command(511, 32, 20_000) == [0]
    finally:
        stop.set()
        th.join(10)
    links = out["stats"].session
    assert links["link1"]["rx"]["unsigned_rejected"] >= 1
    assert links["link0"]["rx"]["unsigned_rejected"] == 0


def test_cli_stops_cleanly_on_sigterm(tmp_path):
    c = Client()
    env = dict(os.environ)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_bridge.cli",
            "--endpoint",
            f"udpout:127.0.0.1:{c.port}",
            "--speed",
            "5",
            "--stats",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        cwd=ROOT,
    )
    try:
        c.wait_for("HEARTBEAT", 10)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    stats = json.loads(out)
    assert stats["frames"] > 0
    assert b"Traceback" not in err


def test_cli_bad_endpoint_exit_2():
    proc = subprocess.run(
        [sys.executable, "-m", "sim_bridge.cli", "--endpoint", "udpout:127.0.0.1:99999"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=30,
        check=False,
    )
    assert proc.returncode == 2
    assert "port" in proc.stderr


def test_pymavlink_client_flies_the_ardupilot_personality_and_guid_timeout_brakes():
    c = Client()
    cfg = ServerConfig(
        endpoints=[f"udpout:127.0.0.1:{c.port}"], speed=5.0, session={"personality": "ardupilot"}
    )
    stop = threading.Event()
    out: dict[str, Any] = {}
    th = run_server(cfg, stop, out)
    try:
        hb = c.wait_for("HEARTBEAT")
        assert (hb.autopilot, hb.custom_mode) == (3, 0)  # ARDUPILOTMEGA, STABILIZE
        world = {"OBSTACLE_DISTANCE", "OBSTACLE_DISTANCE_3D", "ADSB_VEHICLE"}  # the scenario's
        # unasked, the autopilot sends only HEARTBEAT (the rest is the world's broadcasts)
        assert all(m.get_type() in {"HEARTBEAT", *world} for m in c.inbox)
        c.send(
            "HEARTBEAT",
            type=6,
            autopilot=8,
            base_mode=0,
            custom_mode=0,
            system_status=0,
            mavlink_version=3,
        )
        c.send(
            "REQUEST_DATA_STREAM",
            target_system=1,
            target_component=1,
            req_stream_id=6,
            req_message_rate=10,
            start_stop=1,
        )  # POSITION at 10 Hz
        c.wait_for("LOCAL_POSITION_NED")
        assert c.command(176, 1, 4) == [0]  # GUIDED needs no setpoint stream
        assert c.wait_for("HEARTBEAT", pred=lambda m: m.custom_mode == 4)
        for _ in range(40):  # until the EKF is ready (4 s of simulated time)
            res = c.command(400, 1, 0)
            if res == [0]:
                break
            assert res == [4]  # MAV_RESULT_FAILED, as ArduPilot refuses
            c.pump(0.1)
        assert res == [0]
        c.pump(0.5)  # ArduCopter holds the motors for 2 s after arming
        assert c.command(22, 0, 0, 0, 0, 0, 0, 5.0) == [0]
        c.wait_for("LOCAL_POSITION_NED", 15, lambda m: m.z < -4.6)
        for _ in range(100):  # 2 s of wall = 10 s of flight at 10 Hz
            c.velocity(2.0)
            c.pump(0.02)
        c.inbox = [m for m in c.inbox if m.get_type() == "LOCAL_POSITION_NED"][-1:]
        last = c.wait_for("LOCAL_POSITION_NED")
        assert last.vx == pytest.approx(2.0, abs=0.3)
        t_last = last.time_boot_ms
        samples = []
        while True:
            m = c.wait_for("LOCAL_POSITION_NED")
            samples.append(m)
            if m.time_boot_ms > t_last + 6000:
                break
        moving = [m for m in samples if m.time_boot_ms < t_last + 2500]
        assert moving
        assert all(m.vx > 1.5 for m in moving)  # still following the last target
        stopped = next(m for m in samples if abs(m.vx) < 0.2)
        assert stopped.time_boot_ms - t_last >= 3000  # GUID_TIMEOUT, then it brakes
        assert abs(samples[-1].vx) < 0.2  # and holds
    finally:
        stop.set()
        th.join(10)


def test_the_shipped_config_file_is_valid_and_bad_keys_are_named(tmp_path):
    from companion.config import config_dir, load_toml_model
    from companion.errors import ConfigError

    cfg = load_toml_model(ServerConfig, config_dir() / "sim_bridge" / "default.toml")
    assert cfg == ServerConfig()  # the file documents the defaults
    bad = tmp_path / "bad.toml"
    bad.write_text('speed = -2.0\n[session]\npersonality = "betaflight"\n')
    with pytest.raises(ConfigError) as exc:
        load_toml_model(ServerConfig, bad)
    assert "speed" in str(exc.value)
    assert "session.personality" in str(exc.value)
