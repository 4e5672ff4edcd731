"""MAVSDK (a real, independent MAVLink implementation, the mavsdk 4.x native binding)
flies sim-bridge's PX4 personality over loopback UDP, end to end."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action.action import ActionAsync
from mavsdk.asyncio.plugins.offboard.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode

from tests.helpers import free_udp_port

ROOT = Path(__file__).resolve().parents[2]


async def first(gen, pred=lambda _: True, limit_s: float = 20.0):
    async def scan():
        async for item in gen:
            if pred(item):
                return item
        return None

    return await asyncio.wait_for(scan(), limit_s)


# slow: MAVSDK stays a peer in the default tier in tests/test_companion_e2e.py (it watches
# the companion fly sim-bridge's PX4 personality); here it flies that personality itself
@pytest.mark.slow
async def test_mavsdk_flies_the_px4_personality():
    port = free_udp_port()
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        proc = subprocess.Popen(  # noqa: ASYNC220 - a start, nothing blocks on it
            [
                sys.executable,
                "-m",
                "sim_bridge.cli",
                "--endpoint",
                f"udpout:127.0.0.1:{port}",
                "--speed",
                "2",
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            system = await mavsdk.first_autopilot(timeout_s=15.0)
            assert system is not None
            action, telemetry, offboard = (
                ActionAsync(system),
                TelemetryAsync(system),
                OffboardAsync(system),
            )
            await action.set_takeoff_altitude(5.0)  # PX4's MIS_TAKEOFF_ALT
            assert await action.get_takeoff_altitude() == pytest.approx(5.0)
            # pre-arm checks pass 4 s after boot (2 s of wall at 2x)
            for _ in range(20):
                try:
                    await action.arm()
                    break
                except Exception:  # noqa: BLE001 - ActionError while pre-arm checks fail
                    await asyncio.sleep(0.25)
            assert await first(telemetry.subscribe_armed(), bool)
            await action.takeoff()
            pv = await first(
                telemetry.subscribe_position_velocity_ned(), lambda p: p.position.down_m < -4.6
            )
            assert pv.position.down_m == pytest.approx(-5.0, abs=0.5)

            await offboard.set_velocity_ned(VelocityNedYaw(2.0, -1.0, 0.0, 0.0))
            await offboard.start()
            assert await first(
                telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD
            )
            await asyncio.sleep(3.0)  # 6 s of flight
            pv = await first(telemetry.subscribe_position_velocity_ned())
            assert pv.velocity.north_m_s == pytest.approx(2.0, abs=0.3)
            assert pv.velocity.east_m_s == pytest.approx(-1.0, abs=0.3)
            assert pv.position.north_m > 30.0 + 5.0  # moved north of its start (x = 30)

            await offboard.stop()
            mode = await first(
                telemetry.subscribe_flight_mode(), lambda m: m != FlightMode.OFFBOARD
            )
            assert mode in (FlightMode.HOLD, FlightMode.POSCTL)
            await action.land()
            assert await first(telemetry.subscribe_in_air(), lambda a: not a, limit_s=30.0) is False
            assert await first(telemetry.subscribe_armed(), lambda a: not a, limit_s=15.0) is False
        finally:
            proc.terminate()
            _, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err.decode()
