"""Lockstep depth (sim_bridge.session, sim_bridge.server): with depth 2 sim-bridge computes
the next frame while the peer plans, waiting only for the answer to the position before
the last one; the peer's messages are taken in up to that answer, so a flight is still a
function of what the peer sent, not of when it arrived."""

from __future__ import annotations

import threading
from typing import Any

import pytest
from pydantic import ValidationError

from companion.link.codec import MavlinkCodec, build_message
from sim_bridge.lockstep_client import LockstepClient, position_interval_command
from sim_bridge.scenario import load_scenario
from sim_bridge.server import ServerConfig
from sim_bridge.session import SessionConfig, SitlSession
from tests.sim_bridge.test_sitl_udp import lockstep_run, run_server

PAPER = load_scenario("paper")


def _session(depth: int) -> SitlSession:
    s = SitlSession(PAPER, SessionConfig(), n_links=1, lockstep_link=0, lockstep_depth=depth)
    peer = MavlinkCodec(system_id=255, component_id=190)
    ask = position_interval_command(1, 1, 50.0)
    s.receive(0, peer.send(ask))  # LOCAL_POSITION_NED at 50 Hz
    s.engage_lockstep()
    return s


def _positions(s: SitlSession) -> list[int]:
    return [int(m.time_boot_ms) for _, m in s.outgoing_messages() if m.get_msgId() == 32]


def _answer(stamp: int) -> object:
    return build_message("NAMED_VALUE_FLOAT", time_boot_ms=stamp, name=b"T", value=0.0)


@pytest.mark.parametrize("depth", [1, 2, 3])
def test_the_frame_waits_for_the_answer_depth_minus_one_positions_back(depth):
    s = _session(depth)
    sent: list[int] = []
    for _ in range(depth + 3):
        s.advance(s.t_s + 0.02)
        sent += _positions(s)
        if len(sent) < depth:
            assert s.lockstep_answered  # nothing is awaited yet
            continue
        required = sent[-depth]
        assert not s.lockstep_answered
        if depth > 1:  # an answer to a later position does not count before its time...
            s.receive_message(0, _answer(sent[-1] + 20))  # ...nor one from the future
            assert not s.lockstep_answered
        s.receive_message(0, _answer(required - 1))
        assert not s.lockstep_answered
        s.receive_message(0, _answer(required))
        assert s.lockstep_answered
    assert s.lockstep_depth == depth


def test_bad_depths_are_refused():
    with pytest.raises(ValueError, match="lockstep_depth"):
        SitlSession(PAPER, SessionConfig(), n_links=1, lockstep_link=0, lockstep_depth=0)
    with pytest.raises(ValidationError, match="lockstep_depth"):
        ServerConfig(lockstep_depth=5)


def test_depth_two_over_udp_is_bit_identical_from_run_to_run():
    a, out_a = lockstep_run(4.0, depth=2, velocity_ned_mps=(0.5, 0.0, 0.0))
    b, out_b = lockstep_run(4.0, depth=2, velocity_ned_mps=(0.5, 0.0, 0.0))
    for out in (out_a, out_b):
        st = out["stats"]
        assert st.lockstep_timeouts == 0
        assert st.lockstep_frames == st.frames - 1 > 0
    assert len(a) >= 190
    assert a == b


def test_lockstep_waits_for_a_loopback_peer_that_is_not_listening_yet():
    """Started before its peer binds, sim-bridge waits (before its first frame) until the
    peer's port is bound, so the first position is heard and answered: no start timeout."""
    import socket
    import time

    from tests.helpers import free_udp_port

    port = free_udp_port()
    cfg = ServerConfig(endpoints=[f"udpout:127.0.0.1:{port}"], lockstep=True, duration_s=1.0)
    stop = threading.Event()
    out: dict[str, Any] = {}
    th = run_server(cfg, stop, out)
    time.sleep(0.4)  # sim-bridge is up and waiting; nothing is bound at the port yet
    assert th.is_alive()
    client = LockstepClient(port=port, rate_hz=50)
    try:
        res = client.run(1000)
    finally:
        th.join(20)
        client.close()
    st = out["stats"]
    assert st.lockstep_timeouts == 0
    assert st.lockstep_frames == st.frames - 1 == 49
    assert res.last_time_boot_ms >= 980
    # and the probe never bound the port itself: it is free again once the client closed
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
