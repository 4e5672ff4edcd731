"""sim-bridge starved of the CPU for 0.3 s mid-flight at ``--speed 4`` (1.2 s of simulated
time, over PX4's 1 s offboard-loss timeout): when it runs again it catches up frame by frame
and reads its link between the frames, so the companion's setpoints (queued meanwhile, and
its answers to the positions of the catch-up) reach the autopilot as they would reach PX4's
MAVLink thread, and the vehicle stays in OFFBOARD. Catching up without reading would count
1.2 s without a setpoint and fail over to RTL though the companion never stopped sending.

The two processes talk directly (no relay in this test's process to slow the catch-up);
what the vehicle said is read from the companion's tlog afterwards.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import time

from tests.e2e.harness import (
    PX4_OFFBOARD,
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

STALL_S = 0.3
SPEED = 4.0


async def test_sim_bridge_starved_catches_up_without_an_offboard_loss(tmp_path):
    port = free_udp_port()
    tlog = tmp_path / "flight.tlog"
    cfg = write_companion_toml(
        tmp_path / "companion.toml", endpoint=f"udpin:127.0.0.1:{port}", tlog=tlog
    )
    comp_log = tmp_path / "companion.log"
    comp = start_companion(cfg, comp_log)
    with reaped(comp):
        await wait_until_bound(port, comp)
        sim = start_sim_bridge(
            f"udpout:127.0.0.1:{port}", log=tmp_path / "sim_bridge.log", speed=SPEED
        )
        with reaped(sim):
            await wait_for(
                lambda: "text='engaged'" in comp_log.read_text(), 40, "the companion to engage"
            )
            await asyncio.sleep(1.0)  # flying the path
            t_stall = time.time()
            os.kill(sim.pid, signal.SIGSTOP)
            try:
                await asyncio.sleep(STALL_S)  # the companion goes on sending meanwhile
            finally:
                os.kill(sim.pid, signal.SIGCONT)
            await asyncio.sleep(1.5)
            t_end = time.time()
            stop_process(sim)
        stop_process(comp)
    story = comp_log.read_text()[-3000:]
    records, _, _ = read_tlog(tlog)
    rx = [r for r in records if not r.sent and t_stall <= r.wall_s < t_end]
    heartbeats = [r.msg for r in rx if r.msg.get_type() == "HEARTBEAT"]
    assert len(heartbeats) >= 3, story  # 1.5 s at 4x: about 6
    assert all(h.custom_mode == PX4_OFFBOARD for h in heartbeats), story
    texts = [r.msg.text for r in rx if r.msg.get_type() == "STATUSTEXT"]
    assert not [t for t in texts if "Failsafe" in t], (texts, story)
    # and it flew on along the path after the stall
    later = [r.msg for r in rx if r.msg.get_type() == "LOCAL_POSITION_NED"]
    assert later, story
    assert max(math.hypot(m.vx, m.vy) for m in later) > 1.5, story
    assert "taken over" not in comp_log.read_text(), story
