"""sim-bridge starved of the CPU for 0.3 s mid-flight at ``--speed 4`` (1.2 s of simulated
time, over PX4's 1 s offboard-loss timeout): when it runs again it catches up frame by frame
and reads its link between the frames, so the companion's setpoints (queued meanwhile, and
its answers to the positions of the catch-up) reach the autopilot as they would reach PX4's
MAVLink thread, and the vehicle stays in OFFBOARD. Catching up without reading would count
1.2 s without a setpoint and fail over to RTL though the companion never stopped sending.
"""

from __future__ import annotations

import asyncio
import os
import signal
import time

from companion.demo import free_udp_port
from tests.e2e.harness import (
    PX4_OFFBOARD,
    UdpRelay,
    flight_story,
    hspeed,
    reaped,
    start_companion,
    start_sim_bridge,
    stop_process,
    wait_for,
    wait_until_bound,
    write_companion_toml,
)

STALL_S = 0.3
SPEED = 4.0


async def test_sim_bridge_starved_catches_up_without_an_offboard_loss(tmp_path):
    port = free_udp_port()
    cfg = write_companion_toml(
        tmp_path / "companion.toml",
        endpoint=f"udpin:127.0.0.1:{port}",
        tlog=tmp_path / "flight.tlog",
    )
    comp = start_companion(cfg, tmp_path / "companion.log")
    with reaped(comp):
        await wait_until_bound(port, comp)
        async with UdpRelay(port) as relay:
            sim = start_sim_bridge(
                f"udpout:127.0.0.1:{relay.port}", log=tmp_path / "sim_bridge.log", speed=SPEED
            )
            with reaped(sim):
                log = relay.log

                def flying() -> bool:
                    return (
                        bool(log.heartbeats)
                        and log.heartbeats[-1].msg.custom_mode == PX4_OFFBOARD
                        and bool(log.positions)
                        and hspeed(log.positions[-1].msg) > 1.5
                    )

                await wait_for(flying, 40, "the companion to fly the path in OFFBOARD")
                t_stall = time.time()
                os.kill(sim.pid, signal.SIGSTOP)
                try:
                    # the relay goes on forwarding: the kernel queues the setpoints for it
                    await asyncio.sleep(STALL_S)
                finally:
                    os.kill(sim.pid, signal.SIGCONT)
                await asyncio.sleep(1.5)
                stop_process(sim)
            stop_process(comp)
    story = flight_story((tmp_path / "companion.log").read_text(), log, t_stall)
    after = [h for h in log.heartbeats if h.wall_s >= t_stall]
    assert len(after) >= 3, story  # 1.5 s at 4x: about 6 HEARTBEATs
    assert all(h.msg.custom_mode == PX4_OFFBOARD for h in after), story
    assert not [s for s in log.texts if "Failsafe" in s.msg.text], story
    # and it flew on: positions after the stall, still moving along the path
    moving = [p for p in log.positions if p.wall_s >= t_stall + 0.5]
    assert moving, story
    assert max(hspeed(p.msg) for p in moving) > 1.5, story
