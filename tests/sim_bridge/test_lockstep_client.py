"""The lean lockstep peer: its hand-framed answers are the codec's bytes, and it answers only
valid positions, over real loopback UDP."""

from __future__ import annotations

import socket
import threading

from companion.link.codec import MavlinkCodec, MavMessage, build_message
from sim_bridge.lockstep_client import VELOCITY_ONLY_MASK, LockstepClient, LockstepResult


def _setpoint(stamp: int, vel: tuple[float, float, float], sysid: int, compid: int):
    return build_message(
        "SET_POSITION_TARGET_LOCAL_NED",
        time_boot_ms=stamp,
        target_system=sysid,
        target_component=compid,
        coordinate_frame=1,
        type_mask=VELOCITY_ONLY_MASK,
        x=0.0,
        y=0.0,
        z=0.0,
        vx=vel[0],
        vy=vel[1],
        vz=vel[2],
        afx=0.0,
        afy=0.0,
        afz=0.0,
        yaw=0.0,
        yaw_rate=0.0,
    )


def test_answers_are_byte_for_byte_what_the_codec_sends():
    vel = (1.25, -0.5, 0.0)
    client = LockstepClient(velocity_ned_mps=vel)
    try:
        ref = MavlinkCodec(system_id=1, component_id=191)
        for stamp in (0, 20, 123_456, 2**32 - 1):
            for sysid, compid in ((1, 1), (7, 200)):
                want = ref.send(_setpoint(stamp, vel, sysid, compid))
                got = client._answer(stamp, sysid, compid)
                assert got == want
    finally:
        client.close()


def test_zero_velocity_answers_decode_to_the_stamp():
    client = LockstepClient()
    try:
        frame = client._answer(40, 1, 1)
        (msg,) = MavlinkCodec(system_id=255, component_id=190).receive_datagram(frame)
        assert msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
        assert (msg.time_boot_ms, msg.type_mask, msg.vx) == (40, VELOCITY_ONLY_MASK, 0.0)
    finally:
        client.close()


def test_only_valid_positions_are_answered_and_the_interval_is_asked_once():
    client = LockstepClient(timeout_s=0.5)
    vehicle = MavlinkCodec(system_id=1, component_id=1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(2.0)
    dest = ("127.0.0.1", client.port)
    heartbeat = vehicle.encode(
        "HEARTBEAT",
        type=2,
        autopilot=12,
        base_mode=29,
        custom_mode=0,
        system_status=3,
        mavlink_version=3,
    )

    def position(ms: int) -> bytes:
        return vehicle.encode(
            "LOCAL_POSITION_NED", time_boot_ms=ms, x=1, y=2, z=3, vx=0, vy=0, vz=0
        )

    bad = bytearray(position(20))
    bad[-1] ^= 0xFF  # broken CRC: not a position
    result: dict[str, LockstepResult] = {}
    th = threading.Thread(target=lambda: result.setdefault("r", client.run(60)))
    th.start()
    try:
        sock.sendto(heartbeat + heartbeat, dest)
        sock.sendto(bytes(bad) + position(40) + b"\x00garbage", dest)
        sock.sendto(position(60), dest)
        peer = MavlinkCodec(system_id=255, component_id=190)
        got: list[MavMessage] = []
        while len(got) < 3:
            got.extend(peer.receive_datagram(sock.recvfrom(65535)[0]))
    finally:
        th.join(5)
        sock.close()
        client.close()
    assert [m.get_type() for m in got] == [
        "COMMAND_LONG",
        "SET_POSITION_TARGET_LOCAL_NED",
        "SET_POSITION_TARGET_LOCAL_NED",
    ]
    assert (got[0].command, got[0].param1, got[0].param2) == (511, 32.0, 20000.0)
    assert [m.time_boot_ms for m in got[1:]] == [40, 60]
    assert [m.get_seq() for m in got] == [0, 1, 2]  # one sequence for everything it sends
    assert peer.stats.lost == 0
    res = result["r"]
    assert (res.positions, res.setpoints_sent, res.last_time_boot_ms) == (2, 2, 60)
