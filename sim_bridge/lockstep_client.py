"""A minimal lockstep peer for sim-bridge: answers every position with a stamped setpoint.

Used by the benchmark (``sitl_lockstep_realtime_factor``) and by the determinism tests.
It binds ``udpin`` on loopback *before* sim-bridge starts (so it hears the first
position), asks for LOCAL_POSITION_NED at ``rate_hz``, and answers each one with a
SET_POSITION_TARGET_LOCAL_NED (velocity) stamped with that position's ``time_boot_ms``,
which is sim-bridge's lockstep handshake. Everything it does is a function of what it
received, so two runs against the same scenario and seed see the same bytes.

Blocking socket, no asyncio: it is a tool, kept small; it runs in its own process or
thread beside the server.

Lean on purpose (the benchmark measures the round trip, and this peer's turnaround is part
of it): a datagram is walked frame by frame on its headers; a LOCAL_POSITION_NED is checked
(length, CRC with the dialect's CRC-extra) and only its ``time_boot_ms`` is read; the answer
is one SET_POSITION_TARGET_LOCAL_NED whose payload is packed with pymavlink's own format
for that message and framed here (header, sequence, CRC), byte for byte what
:meth:`~companion.link.codec.MavlinkCodec.send` makes (a test holds it to that). Anything
else it acts on (the first HEARTBEAT) goes through the codec.
"""

from __future__ import annotations

import select
import socket
import struct
from dataclasses import dataclass, field
from typing import Any, Final

from companion.io.busypoll import recv_polling
from companion.link.codec import MavlinkCodec, dialect
from companion.link.framing import crc16

__all__ = ["LockstepClient", "LockstepResult", "position_interval_command"]

MSG_HEARTBEAT = 0
MSG_LOCAL_POSITION_NED = 32
MSG_SET_POSITION_TARGET_LOCAL_NED = 84
FRAME_LOCAL_NED = 1
VELOCITY_ONLY_MASK = 0b0000_1101_1100_0111  # ignore position, acceleration, yaw, yaw rate
_POS_CLS: Final[Any] = dialect.MAVLink_local_position_ned_message
_POS_CRC_EXTRA: Final = bytes((_POS_CLS.crc_extra,))
_POS_LEN: Final = struct.calcsize(_POS_CLS.unpacker.format)
_SP_CLS: Final[Any] = dialect.MAVLink_set_position_target_local_ned_message
_SP_FORMAT: Final[struct.Struct] = struct.Struct(_SP_CLS.unpacker.format)
_SP_CRC_EXTRA: Final = bytes((_SP_CLS.crc_extra,))
_U32: Final = struct.Struct("<I")
_U16: Final = struct.Struct("<H")


def position_interval_command(target_system: int, target_component: int, rate_hz: float) -> Any:
    """COMMAND_LONG SET_MESSAGE_INTERVAL asking for LOCAL_POSITION_NED at ``rate_hz``."""
    return dialect.MAVLink_command_long_message(
        target_system,
        target_component,
        dialect.MAV_CMD_SET_MESSAGE_INTERVAL,
        0,
        float(MSG_LOCAL_POSITION_NED),
        1e6 / rate_hz,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
    )


def _crc_ok(frame: bytes, end: int, crc_extra: bytes) -> bool:
    """CRC of an unsigned-or-signed MAVLink 2 frame (header after the magic + payload)."""
    return crc16(frame[1:end] + crc_extra) == frame[end] | frame[end + 1] << 8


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
        spin_us: float = 1000.0,
    ) -> None:
        if not 0 < rate_hz <= 1000:
            raise ValueError("rate_hz must be in (0, 1000]")
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", port))
        if timeout_s <= 0 or spin_us < 0:
            raise ValueError("timeout_s must be > 0 and spin_us >= 0")
        # non-blocking: :meth:`_recv` polls it for ``spin_us``, then sleeps in select
        self._sock.setblocking(False)
        self._timeout_s = timeout_s
        self._spin_s = spin_us * 1e-6
        self.port: int = self._sock.getsockname()[1]
        self._codec = MavlinkCodec(system_id=1, component_id=191)
        # what it sends is numbered here (one sequence for the command and the answers)
        self._mav: Any = dialect.MAVLink(None, 1, 191)
        self._seq = 0
        self._rate = rate_hz
        self._vel = velocity_ned_mps
        vx, vy, vz = velocity_ned_mps
        full = _SP_FORMAT.pack(
            0, 0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, 0.0, VELOCITY_ONLY_MASK, 0, 0,
            FRAME_LOCAL_NED,
        )  # fmt: skip
        self._middle = full[4:-3]  # x .. type_mask
        # the header after the magic: length, flags, then seq, then ids and message id
        self._head_ids = bytes((len(full), 0, 0))
        ids = (self._codec.system_id, self._codec.component_id)
        self._head_tail = bytes((*ids, MSG_SET_POSITION_TARGET_LOCAL_NED, 0, 0))
        self._record = record
        self._raw: list[bytes] = []
        self._asked = False  # the position interval was asked for (once per run)

    def close(self) -> None:
        self._sock.close()

    def _interval_command(self, heartbeat: Any) -> bytes:
        """SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED at ``rate_hz``, to the heartbeat's sender."""
        cmd = position_interval_command(
            heartbeat.get_srcSystem(), heartbeat.get_srcComponent(), self._rate
        )
        mav = self._mav
        mav.seq = self._seq
        self._seq = (self._seq + 1) & 0xFF
        out: bytes = cmd.pack(mav)
        return out

    def _answer(self, stamp: int, target_system: int, target_component: int) -> bytes:
        """The velocity setpoint stamped ``stamp``, framed as the codec frames it.

        Only the stamp, the target ids and the sequence change from one answer to the next:
        the rest of the payload is packed once (its last byte, the frame, is 1, so MAVLink 2's
        trailing-zero truncation never shortens it).
        """
        seq = self._seq
        self._seq = (seq + 1) & 0xFF
        body = (
            self._head_ids
            + bytes((seq,))
            + self._head_tail
            + _U32.pack(stamp)
            + self._middle
            + bytes((target_system, target_component, FRAME_LOCAL_NED))
        )
        return b"\xfd" + body + _U16.pack(crc16(body + _SP_CRC_EXTRA))

    def _recv(self) -> tuple[bytes, Any] | None:
        """The next datagram: polled for the spin time (no wake-up of a sleeping process,
        which costs more than this peer's whole turnaround), then waited for in select
        until the timeout; None on timeout."""
        sock = self._sock
        got = recv_polling(sock, self._spin_s)
        if got is not None:
            return got
        if not select.select((sock,), (), (), self._timeout_s)[0]:
            return None
        return sock.recvfrom(65535)

    def run(self, until_time_boot_ms: int) -> LockstepResult:
        """Serve until a position at or past ``until_time_boot_ms``, or the server is gone."""
        res = LockstepResult(received=self._raw)
        self._asked = False
        record = self._record
        while True:
            got = self._recv()
            if got is None:
                break
            data, peer = got
            if record:
                self._raw.append(data)
            if self._serve_datagram(data, peer, res, until_time_boot_ms):
                return res
        return res

    def _serve_datagram(self, data: bytes, peer: Any, res: LockstepResult, until_ms: int) -> bool:
        """Walk one datagram frame by frame on the headers: answer each position, ask for
        positions on the first heartbeat. True once a position at or past ``until_ms`` has
        been answered (the rest of the datagram is not read)."""
        i, n = 0, len(data)
        while i + 10 <= n:
            magic = data[i]
            if magic == 0xFD:  # MAVLink 2: header 10, CRC 2, signature 13 if flagged
                length = data[i + 1] + (25 if data[i + 2] & 1 else 12)
            elif magic == 0xFE:  # MAVLink 1: never a position from sim-bridge
                i += data[i + 1] + 8
                continue
            else:
                break
            if i + length > n:
                break
            mid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            if mid == MSG_LOCAL_POSITION_NED:
                if self._answer_position(data[i : i + length], peer, res, until_ms):
                    return True
            elif mid == MSG_HEARTBEAT and not self._asked:
                msg = self._codec.receive_frame(data[i : i + length])
                if msg is not None:
                    self._asked = True
                    self._sock.sendto(self._interval_command(msg), peer)
            i += length
        return False

    def _answer_position(self, frame: bytes, peer: Any, res: LockstepResult, until_ms: int) -> bool:
        """Answer one LOCAL_POSITION_NED frame (dropped unless its length and CRC check);
        True when it was answered and is at or past ``until_ms``."""
        plen = frame[1]
        if not (4 <= plen <= _POS_LEN and _crc_ok(frame, 10 + plen, _POS_CRC_EXTRA)):
            return False
        (stamp,) = _U32.unpack_from(frame, 10)
        res.positions += 1
        res.last_time_boot_ms = stamp
        self._sock.sendto(self._answer(stamp, frame[5], frame[6]), peer)
        res.setpoints_sent += 1
        return bool(stamp >= until_ms)
