"""The companion daemon against sim-bridge, real processes over loopback UDP: MAVSDK on the
ground-station link sees OFFBOARD while the companion flies, and an operator takeover
(MAVSDK's hold) stops the companion's commanding: it does not take the vehicle back."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action.action import ActionAsync
from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync
from mavsdk.plugins.telemetry import FlightMode

from tests.helpers import free_udp_port

ROOT = Path(__file__).resolve().parents[1]


async def first(gen, pred, limit_s: float):
    async def scan():
        async for item in gen:
            if pred(item):
                return item
        return None

    return await asyncio.wait_for(scan(), limit_s)


async def test_mavsdk_sees_offboard_and_a_takeover_is_respected(tmp_path):
    comp_port, gcs_port = free_udp_port(), free_udp_port()
    cfg = tmp_path / "companion.toml"
    cfg.write_text(
        f'[link]\nendpoint = "udpin:127.0.0.1:{comp_port}"\n'
        '[mission]\nscenario = "crossing"\n'
        "[engage]\nallow_arm = true\nallow_takeoff = true\n"
        f'[record]\ntlog = "{tmp_path / "flight.tlog"}"\n'
    )
    mavsdk_cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(mavsdk_cfg) as gcs:
        await gcs.add_any_connection(f"udpin://127.0.0.1:{gcs_port}")
        comp = subprocess.Popen(  # noqa: ASYNC220 - started, never waited on in the loop
            [sys.executable, "-m", "companion.cli", "run", "--config", str(cfg)],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        await asyncio.sleep(1.0)  # the companion binds its port (udpin) first
        sim = subprocess.Popen(  # noqa: ASYNC220
            [
                sys.executable,
                "-m",
                "sim_bridge.cli",
                "--scenario",
                "crossing",
                "--speed",
                "2",
                "--endpoint",
                f"udpout:127.0.0.1:{comp_port}",
                "--endpoint",
                f"udpout:127.0.0.1:{gcs_port}",
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            system = await gcs.first_autopilot(timeout_s=15.0)
            assert system is not None
            telemetry, action = TelemetryAsync(system), ActionAsync(system)
            # the companion arms, takes off and engages OFFBOARD by itself
            await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 40)
            # the operator takes over: the companion must let go and stay out
            await action.hold()
            await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 10)
            await asyncio.sleep(3.0)  # 6 s of flight: no OFFBOARD request comes back
            mode = await first(telemetry.subscribe_flight_mode(), lambda _m: True, 5)
            assert mode == FlightMode.HOLD
        finally:
            sim.terminate()
            sim.wait(10)
            comp.terminate()
            _, err = comp.communicate(timeout=15)
        assert comp.returncode == 0, err.decode()[-2000:]
        assert b"held" in err or b"HELD" in err  # the engagement machine saw the takeover
