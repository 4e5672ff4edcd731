"""A minimal lockstep peer for sim-bridge: answers every position with a stamped setpoint.

Used by the benchmark (``sitl_lockstep_realtime_factor``) and by the determinism tests.
It binds ``udpin`` on loopback *before* sim-bridge starts (so it hears the first
position), asks for LOCAL_POSITION_NED at ``rate_hz``, and answers each one with a
SET_POSITION_TARGET_LOCAL_NED (velocity) stamped with that position's ``time_boot_ms``,
which is sim-bridge's lockstep handshake. Everything it does is a function of what it
received, so two runs against the same scenario and seed see the same bytes.

Blocking socket, no asyncio: it is a tool, kept small; it runs in its own process or
thread beside the server.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass, field
from typing import Any

from companion.link.codec import MavlinkCodec, build_message, frame_length

__all__ = ["LockstepClient", "LockstepResult"]

MSG_HEARTBEAT = 0
MSG_LOCAL_POSITION_NED = 32
VELOCITY_ONLY_MASK = 0b0000_1101_1100_0111  # ignore position, acceleration, yaw, yaw rate


@dataclass(slots=True)
class LockstepResult:
    positions: int = 0
    setpoints_sent: int = 0
    last_time_boot_ms: int = -1
    received: list[bytes] = field(default_factory=list)  # raw frames, when recorded


class LockstepClient:
    def __init__(
        self,
        *,
        port: int = 0,
        rate_hz: float = 50.0,
        velocity_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0),
        record: bool = False,
        timeout_s: float = 5.0,
    ) -> None:
        if not 0 < rate_hz <= 1000:
            raise ValueError("rate_hz must be in (0, 1000]")
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", port))
        self._sock.settimeout(timeout_s)
        self.port: int = self._sock.getsockname()[1]
        self._codec = MavlinkCodec(system_id=1, component_id=191)
        self._rate = rate_hz
        self._vel = velocity_ned_mps
        self._record = record
        self._raw: list[bytes] = []

    def close(self) -> None:
        self._sock.close()

    def _wanted(self, data: bytes) -> list[Any]:
        """Decode only the frames this peer acts on (HEARTBEAT, LOCAL_POSITION_NED): the
        rest of each datagram (attitude, obstacles, ...) is skipped by its msgid."""
        out: list[Any] = []
        i, n = 0, len(data)
        while i < n:
            length = frame_length(data[i : i + 10])
            if length is None or i + length > n:
                break
            magic = data[i]
            if magic == 0xFD:
                mid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            else:
                mid = data[i + 5]
            if mid in (MSG_HEARTBEAT, MSG_LOCAL_POSITION_NED):
                msg = self._codec.receive_frame(data[i : i + length])
                if msg is not None:
                    out.append(msg)
            i += length
        return out

    def run(self, until_time_boot_ms: int) -> LockstepResult:
        """Serve until a position at or past ``until_time_boot_ms``, or the server is gone."""
        res = LockstepResult(received=self._raw)
        peer: tuple[str, int] | None = None
        asked = False
        codec = self._codec
        vx, vy, vz = self._vel
        answer: Any = build_message(  # fields are set on it below: Any at the boundary
            "SET_POSITION_TARGET_LOCAL_NED",
            time_boot_ms=0,
            target_system=1,
            target_component=1,
            coordinate_frame=1,
            type_mask=VELOCITY_ONLY_MASK,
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
        while True:
            try:
                data, addr = self._sock.recvfrom(65535)
            except TimeoutError:
                break
            peer = addr
            if self._record:
                self._raw.append(data)
            for msg in self._wanted(data):
                mid = msg.get_msgId()
                if mid == MSG_HEARTBEAT and not asked:
                    asked = True
                    out = codec.encode(
                        "COMMAND_LONG",
                        target_system=msg.get_srcSystem(),
                        target_component=msg.get_srcComponent(),
                        command=511,
                        confirmation=0,
                        param1=float(MSG_LOCAL_POSITION_NED),
                        param2=1e6 / self._rate,
                        param3=0.0,
                        param4=0.0,
                        param5=0.0,
                        param6=0.0,
                        param7=0.0,
                    )
                    self._sock.sendto(out, peer)
                elif mid == MSG_LOCAL_POSITION_NED:
                    stamp = int(msg.time_boot_ms)
                    res.positions += 1
                    res.last_time_boot_ms = stamp
                    answer.time_boot_ms = stamp  # one message object, re-stamped
                    answer.target_system = msg.get_srcSystem()
                    answer.target_component = msg.get_srcComponent()
                    self._sock.sendto(codec.send(answer), peer)
                    res.setpoints_sent += 1
                    if stamp >= until_time_boot_ms:
                        return res
        return res
