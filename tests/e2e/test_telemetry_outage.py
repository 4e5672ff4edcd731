"""Telemetry stops for 2 s mid-flight: the companion brakes and holds, then flies on.

sim-bridge (PX4 personality) and the companion run as two processes; a UDP relay of the
test's own sits between them and, mid-flight, drops everything the vehicle sends for 2 s
of wall time while the companion's setpoints still reach the vehicle.

Pacing: sim-bridge runs at ``--speed 4``, not in lockstep. In lockstep simulated time
waits for the companion's answers, so with the telemetry cut the vehicle would freeze
instead of flying (nothing to brake from), and sim-bridge gives up on lockstep after 2 s.
At 4x the outage is real: 2 s of wall time (the companion's stale timeout is on its own
clock) is 8 s of the vehicle's, long enough to see it brake to a standstill and hold,
and the whole test stays near 15 s of wall time. The companion's watchdog (10 Hz wall)
still sends a brake every 0.4 s of vehicle time, inside PX4's 1 s offboard-loss timeout.
"""

from __future__ import annotations

import asyncio
import itertools
import time

import pytest

from companion.settings import FailsafeConfig
from tests.e2e.harness import (
    PX4_OFFBOARD,
    UdpRelay,
    flight_story,
    hspeed,
    is_brake,
    log_until,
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

OUTAGE_S = 2.0
STALE_S = FailsafeConfig().position_stale_s  # 0.5 s by default
WATCHDOG_S = 1.0 / FailsafeConfig().min_rate_hz  # 0.1 s
SPEED = 4.0
SLACK_S = 0.35  # scheduling on a loaded 2-core machine


@pytest.mark.slow  # the same rules, in memory, in the default tier: tests/test_core.py
async def test_telemetry_outage_brakes_holds_and_resumes(tmp_path):
    port = free_udp_port()
    tlog = tmp_path / "flight.tlog"
    cfg = write_companion_toml(
        tmp_path / "companion.toml", endpoint=f"udpin:127.0.0.1:{port}", tlog=tlog
    )
    comp = start_companion(cfg, tmp_path / "companion.log")
    with reaped(comp):
        await wait_until_bound(port, comp)
        async with UdpRelay(port) as relay:
            sim = start_sim_bridge(
                f"udpout:127.0.0.1:{relay.port}",
                log=tmp_path / "sim_bridge.log",
                speed=SPEED,
            )
            with reaped(sim):
                log = relay.log

                def flying() -> bool:
                    # OFFBOARD and the planner's setpoints moving the vehicle along the path
                    return (
                        bool(log.heartbeats)
                        and log.heartbeats[-1].msg.custom_mode == PX4_OFFBOARD
                        and bool(log.positions)
                        and hspeed(log.positions[-1].msg) > 1.5
                    )

                await wait_for(flying, 40, "the companion to fly the path in OFFBOARD")
                await asyncio.sleep(1.0)
                relay.drop_downlink = True
                t_cut = time.time()
                await asyncio.sleep(OUTAGE_S)
                relay.drop_downlink = False
                t_back = time.time()
                await asyncio.sleep(3.0)
                t_end = time.time()  # after this the telemetry stops for good
                stop_process(sim)
            code = stop_process(comp)
    assert code == 0, (tmp_path / "companion.log").read_text()[-3000:]
    companion_log = (tmp_path / "companion.log").read_text()
    story = flight_story(companion_log, log, t_cut)
    # the link is judged by anything from the autopilot: 2 s of silence is under its 3 s
    # timeout, though the HEARTBEAT gap (1 Hz) may be over it (tests/link/test_engage.py)
    assert "link lost" not in companion_log, story
    # the failsafe is logged once when it starts and once when it ends (until the vehicle
    # stops for good: the companion may see that too before it is stopped itself)
    flight_log = log_until(companion_log, t_end)
    assert flight_log.count("position telemetry stale") == 1, story
    assert flight_log.count("stale_position cleared: planning again") == 1, story

    sps = log.setpoints
    during = [s for s in sps if t_cut <= s.wall_s < t_back]
    braked_by = t_cut + STALE_S + WATCHDOG_S + SLACK_S
    late = [s for s in during if s.wall_s >= braked_by]
    assert late, "no setpoints while the telemetry was cut"
    # brake and hold, from within the stale timeout on: zero velocity, zero acceleration
    assert all(is_brake(s.msg) for s in late), [s.msg for s in late if not is_brake(s.msg)]
    first_brake = next(s.wall_s for s in during if is_brake(s.msg))
    assert first_brake - t_cut <= STALE_S + WATCHDOG_S + SLACK_S
    assert first_brake - t_cut >= STALE_S - 0.05  # not before the position went stale
    print(f"outage: first brake {first_brake - t_cut:.3f} s after the cut, {len(during)} setpoints")
    # the watchdog keeps them flowing at its minimum rate (PX4 must not time offboard out)
    span = t_back - braked_by
    assert len(late) >= 0.6 * span / WATCHDOG_S, story

    # the vehicle (positions the relay saw and dropped) came to a standstill and held
    cut = [p for p in log.positions if t_cut <= p.wall_s < t_back]
    assert cut
    assert hspeed(cut[0].msg) > 1.0  # it was flying when the telemetry stopped
    hold = [p.msg for p in cut if p.wall_s >= t_back - 0.5]
    assert max(hspeed(m) for m in hold) < 0.3, story
    assert max(abs(m.vz) for m in hold) < 0.3, story
    drift = max(abs(hold[-1].x - m.x) + abs(hold[-1].y - m.y) for m in hold)
    assert drift < 0.5, story

    # telemetry back: the planner's setpoints again, along the path (+x), and progress
    after = [s for s in sps if t_back + 0.5 <= s.wall_s < t_end]
    assert after
    assert not [s.wall_s - t_back for s in after if is_brake(s.msg)], story
    assert max(s.msg.vx for s in after) > 1.5, story
    x_hold = hold[-1].x
    later = [p.msg for p in log.positions if t_back <= p.wall_s < t_end]
    assert later[-1].x > x_hold + 3.0, story
    assert max(hspeed(m) for m in later) > 1.5
    # still engaged: OFFBOARD to the end (no takeover, no offboard-loss failsafe)
    assert all(h.msg.custom_mode == PX4_OFFBOARD for h in log.heartbeats if h.wall_s >= t_cut), (
        story
    )

    # the companion's own record shows the same: a 2 s gap in positions, brakes in it
    records, st, undecoded = read_tlog(tlog)
    assert st.bad_records == 0
    assert undecoded == 0
    rx_pos = [r.wall_s for r in records if not r.sent and r.msg.get_type() == "LOCAL_POSITION_NED"]
    gaps = [b - a for a, b in itertools.pairwise(rx_pos)]
    assert OUTAGE_S - 0.3 <= max(gaps) <= OUTAGE_S + 0.3
    tx = [
        r
        for r in records
        if r.sent and r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and t_cut <= r.wall_s
    ]
    assert any(is_brake(r.msg) for r in tx if r.wall_s < t_back)
