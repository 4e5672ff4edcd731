"""Operator takeover and hand-back on PX4: the pilot switches to HOLD, the companion lets go
but keeps brake-and-hold setpoints flowing (PX4 refuses OFFBOARD without fresh ones), so
when the pilot switches back to OFFBOARD, PX4 accepts, the vehicle brakes and holds, and
the companion follows the switch and flies the path again.

sim-bridge (PX4 personality, ``--speed 4``) has two links: the companion's, and a ground
station's, which is the test's own UDP link speaking MAVLink (COMMAND_LONG DO_SET_MODE as
QGroundControl sends it).
"""

from __future__ import annotations

import asyncio
import time

import pytest

from companion.io.udp import UdpLink
from companion.link.codec import MavlinkCodec, build_message
from tests.e2e.harness import (
    PX4_OFFBOARD,
    is_brake,
    read_tlog,
    reaped,
    start_companion,
    start_sim_bridge,
    stop_process,
    wait_for,
    wait_until_bound,
    write_companion_toml,
)
from tests.helpers import free_udp_port

PX4_LOITER = 4 << 16 | 3 << 24  # AUTO.LOITER: what "Hold" is on PX4
DO_SET_MODE = 176


def set_mode(main: int, sub: int = 0):
    return build_message(
        "COMMAND_LONG", target_system=1, target_component=1, command=DO_SET_MODE,
        confirmation=0, param1=1.0, param2=float(main), param3=float(sub),
        param4=0.0, param5=0.0, param6=0.0, param7=0.0,
    )  # fmt: skip


@pytest.mark.slow  # ~12 s; the default e2e set stays near 60 s
async def test_pilot_hold_then_offboard_again_hands_the_vehicle_back(tmp_path):
    port, gcs_port = free_udp_port(), free_udp_port()
    tlog = tmp_path / "flight.tlog"
    log = tmp_path / "companion.log"
    cfg = write_companion_toml(
        tmp_path / "companion.toml", endpoint=f"udpin:127.0.0.1:{port}", tlog=tlog
    )
    comp = start_companion(cfg, log)
    gcs = UdpLink(
        endpoint=f"udpin:127.0.0.1:{gcs_port}",
        codec=MavlinkCodec(system_id=255, component_id=190),
    )
    modes: list[tuple[float, int]] = []
    acks: list[int] = []

    async def watch() -> None:
        async for msg in gcs.messages():
            if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                modes.append((time.time(), int(msg.custom_mode)))
            elif msg.get_type() == "COMMAND_ACK" and msg.command == DO_SET_MODE:
                acks.append(int(msg.result))

    def mode() -> int | None:
        return modes[-1][1] if modes else None

    with reaped(comp):
        await wait_until_bound(port, comp)
        async with gcs:
            watcher = asyncio.create_task(watch())
            sim = start_sim_bridge(
                f"udpout:127.0.0.1:{port}",
                log=tmp_path / "sim_bridge.log",
                speed=4.0,
                extra_endpoints=[f"udpout:127.0.0.1:{gcs_port}"],
            )
            with reaped(sim):
                await wait_for(lambda: mode() == PX4_OFFBOARD, 40, "the companion's OFFBOARD")
                await asyncio.sleep(1.0)
                gcs.send_nowait(set_mode(4, 3))  # the pilot: Hold
                await wait_for(lambda: mode() == PX4_LOITER, 5, "HOLD")
                t_hold = time.time()
                await asyncio.sleep(1.5)  # the companion must not take it back by itself
                assert mode() == PX4_LOITER
                gcs.send_nowait(set_mode(6))  # the pilot hands it back: OFFBOARD
                t_back = await wait_for(lambda: mode() == PX4_OFFBOARD, 5, "OFFBOARD again")
                await asyncio.sleep(2.0)
                t_end = time.time()
                stop_process(sim)
            watcher.cancel()
        code = stop_process(comp)
    text = log.read_text()
    assert code == 0, text[-3000:]
    assert "EngageState.HELD" in text
    assert text.count("text='engaged'") == 1  # it never asked for OFFBOARD again itself
    assert "re-engaged: back in the companion's mode" in text
    assert all(m == PX4_OFFBOARD for t, m in modes if t >= t_back)

    records, _, _ = read_tlog(tlog)
    sps = [
        (r.wall_s, r.msg)
        for r in records
        if r.sent and r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    ]
    held = [m for t, m in sps if t_hold + 0.3 <= t < t_back - 0.1]
    # held: keep-alive brakes, at the control rate (PX4 wants more than 2 Hz)
    assert len(held) > 10
    assert all(is_brake(m) for m in held)
    # handed back: the planner's setpoints again, along the path
    after = [m for t, m in sps if t_back + 0.5 <= t < t_end]
    assert after
    assert not any(is_brake(m) for m in after)
    assert max(m.vx for m in after) > 1.0
    sent_cmds = [
        r.msg
        for r in records
        if r.sent and r.msg.get_type() == "COMMAND_LONG" and r.wall_s >= t_hold
    ]
    assert not [c for c in sent_cmds if c.command == DO_SET_MODE]
