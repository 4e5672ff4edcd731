"""SIGTERM mid-flight: the daemon brakes, stops streaming, flushes its tlog and exits 0.

sim-bridge in lockstep and the companion as two processes, with the test's UDP relay
between them to see what reached the vehicle. Mid-flight (engaged, at speed) the companion
gets SIGTERM. Then: exit code 0 within seconds; the last setpoints it sent (and the vehicle
got) are brake-and-hold and nothing follows them; the tlog is complete (every record whole,
no garbage, no truncated tail, the brakes in it) and pymavlink's mavutil reads the same
messages from it as the project's reader.
"""

from __future__ import annotations

import asyncio
import signal
import subprocess
import time

import pytest

from tests.e2e.harness import (
    PX4_OFFBOARD,
    UdpRelay,
    hspeed,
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


@pytest.fixture
def mavutil_v2(monkeypatch):
    """pymavlink's mavutil on the v2 ardupilotmega dialect, restored afterwards."""
    from pymavlink import mavutil

    saved = (mavutil.mavlink, mavutil.current_dialect)
    monkeypatch.setenv("MAVLINK20", "1")
    yield mavutil
    mavutil.mavlink, mavutil.current_dialect = saved


async def test_sigterm_mid_flight_brakes_flushes_and_exits_0(tmp_path, mavutil_v2):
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
                f"udpout:127.0.0.1:{relay.port}", log=tmp_path / "sim_bridge.log", lockstep=True
            )
            with reaped(sim):
                log = relay.log

                def flying() -> bool:
                    return (
                        bool(log.heartbeats)
                        and log.heartbeats[-1].msg.custom_mode == PX4_OFFBOARD
                        and bool(log.positions)
                        and hspeed(log.positions[-1].msg) > 2.0
                    )

                await wait_for(flying, 40, "the companion to fly the path in OFFBOARD")
                t_term = time.time()
                comp.send_signal(signal.SIGTERM)
                try:
                    code = await asyncio.to_thread(comp.wait, 10)
                except subprocess.TimeoutExpired:
                    code = None
                t_exit = time.time()
                await asyncio.sleep(0.3)  # anything still in flight reaches the relay
                stop_process(sim)
    out = (tmp_path / "companion.log").read_text()
    assert code == 0, out[-3000:]
    assert t_exit - t_term < 5.0
    assert "Traceback" not in out

    # what reached the vehicle: planner setpoints until the signal, then brakes, then nothing
    sps = log.setpoints
    assert sum(not is_brake(s.msg) for s in sps) > 100
    tail = [s for s in sps if s.wall_s >= t_term]
    assert tail, "no setpoint after SIGTERM: it did not brake"
    assert is_brake(tail[-1].msg)
    brakes = [i for i, s in enumerate(sps) if is_brake(s.msg)]
    first_final_brake = brakes[-1]
    while first_final_brake - 1 in brakes:
        first_final_brake -= 1
    assert all(is_brake(s.msg) for s in sps[first_final_brake:])
    assert len(sps) - first_final_brake >= 3
    assert sps[-1].wall_s <= t_exit + 0.2  # nothing streamed after the exit

    # the tlog: whole, every frame decodes, the brakes (written last) are in it
    records, st, undecoded = read_tlog(tlog)
    assert st.records == len(records) > 1000
    assert (st.bad_records, st.garbage_bytes, st.truncated, st.truncated_bytes) == (0, 0, 0, 0)
    assert undecoded == 0
    sent_sps = [
        r for r in records if r.sent and r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    ]
    assert len(sent_sps) == len(sps)  # every setpoint sent is recorded, the last ones too
    assert [bytes(r.msg.get_msgbuf()) for r in sent_sps] == [bytes(s.msg.get_msgbuf()) for s in sps]
    assert all(is_brake(r.msg) for r in sent_sps[first_final_brake:])
    assert records[-1].wall_s >= t_term

    # pymavlink reads the same messages
    conn = mavutil_v2.mavlink_connection(str(tlog), dialect="ardupilotmega")
    theirs = []
    try:
        while (msg := conn.recv_match()) is not None:
            theirs.append(msg)
    finally:
        conn.close()
    assert [m.get_type() for m in theirs] == [r.msg.get_type() for r in records]
    assert "BAD_DATA" not in {m.get_type() for m in theirs}
