"""Sans-IO MAVLink codec on pymavlink's generated ``ardupilotmega`` dialect (MAVLink 2).

Theory of operation
-------------------
A :class:`MavlinkCodec` is one end of one MAVLink link. It does no I/O and reads no clock:
bytes go in through :meth:`~MavlinkCodec.receive_data` (a stream: a serial port, fed in
pieces of any size, one byte at a time if need be) or :meth:`~MavlinkCodec.receive_datagram`
(one UDP datagram: whole frames, nothing carried over to the next one), and complete, valid
messages come out. :meth:`~MavlinkCodec.send` turns a message into the bytes of one
MAVLink 2 frame, with this codec's system and component id, its own sequence counter and,
when a key is set, a signature.

Receiving runs in two stages:

1. *Framing* (here). The buffer is scanned for a start byte (0xFE = MAVLink 1, 0xFD =
   MAVLink 2); bytes before it are garbage, counted and skipped. The header gives the frame
   length (v1: ``len + 8``; v2: ``len + 12``, plus 13 when the "signed" incompat flag is
   set). When the whole frame is there it is cut out and decoded; otherwise the partial frame
   waits for more bytes (a stream) or is counted as truncated (the end of a datagram). A
   frame that fails its checks (CRC, unknown id, flags; a datagram's frame cut short) is
   counted once, as the MAVLink C library and pymavlink count it, but unlike them scanning
   resumes one byte after its start byte, not after its claimed end: a stray start byte in
   line noise would otherwise swallow up to 280 bytes of the real frames behind it. Start
   bytes found inside a dropped frame's span are tried quietly: a frame that decodes there
   is delivered, one that does not is not counted again (nor are the span's bytes counted
   as garbage), so a single corrupted frame still counts as exactly one drop. A frame that
   passed its CRC but was refused for its signature is skipped whole. The buffer never
   holds more than one partial frame (at most 280 bytes).
2. *Decoding* (pymavlink's generated ``MAVLink.decode``): CRC with the message's CRC-extra,
   payload unpacking (MAVLink 2 zero-truncation included) and signature checking with
   pymavlink's own signing state (``MAVLink.signing``: secret key, link id, timestamp,
   per-stream replay timestamps, ``allow_unsigned_callback``). Nothing of the SHA-256
   signature is reimplemented here.

Why not ``MAVLink.parse_buffer``/``parse_char``: without ``robust_parsing`` they raise
``MAVError`` on the first bad start byte and then silently swallow the garbage that follows
(``have_prefix_error``), so nothing can be counted; with ``robust_parsing=True`` they return
``BAD_DATA`` objects whose only reason is a free-text string; and they cannot be told where a
datagram ends, so a truncated datagram eats the start of the next one. ``decode`` is the
part of pymavlink that matters (CRC, payload, signing) and it is used as is.

Parser state and peers: pymavlink keeps its partial-frame buffer inside the ``MAVLink``
object, so two byte streams fed through one object corrupt each other. Here the partial frame
lives in the codec, and the rule is **one codec per byte stream** (one per serial port). A
UDP link needs only one codec for all its peers, because :meth:`receive_datagram` starts and
ends every datagram on a frame boundary. The signing state (replay timestamps keyed by link
id, system and component) is shared by all senders on the link, which is what the MAVLink
signing specification asks for.

Every way bad input can fail is counted per reason in :class:`RxStats` and dropped;
:meth:`receive_data` never raises for anything that came from outside. The last drop is kept
as a :class:`RemoteProtocolError` in :attr:`MavlinkCodec.last_error` for the edges to log at a
bounded rate. Misusing the API (bad system id, a key of the wrong length, a message that
cannot be packed) raises :class:`LocalProtocolError`. Anything else is a bug.

Hardening beyond pymavlink: pymavlink records a stream's replay timestamp *before* it checks
the signature, so one forged frame with a far-future timestamp would lock the real sender
out. The codec restores the stream's previous timestamp whenever a signature is rejected.

Note: pymavlink reads ``MAV_IGNORE_CRC`` from the environment when the dialect module is
imported; if it is set, CRC checks are skipped for the whole process. Do not set it.
"""

from __future__ import annotations

import contextlib
import re
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from enum import StrEnum
from typing import Any, Final, NamedTuple, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.errors import CompanionError
from companion.link.framing import FrameEncoder, crc16, decode_unsigned

__all__ = [
    "DEFAULT_UNSIGNED_ALLOWED",
    "MAGIC_V1",
    "MAGIC_V2",
    "SIGNING_EPOCH_UNIX_S",
    "DropReason",
    "FieldValue",
    "LinkError",
    "LocalProtocolError",
    "MavMessage",
    "MavlinkCodec",
    "RemoteProtocolError",
    "RxStats",
    "TxStats",
    "UnsignedFrame",
    "build_message",
    "crc16",
    "dialect",
    "frame_length",
    "message_names",
    "signing_timestamp_from_unix",
]

#: The generated pymavlink dialect module (``pymavlink.dialects.v20.ardupilotmega``): message
#: classes (``dialect.MAVLink_heartbeat_message``) and enums (``dialect.MAV_TYPE_GCS``).
dialect: Any = mavlink2

MAGIC_V1: Final = 0xFE
MAGIC_V2: Final = 0xFD
_IFLAG_SIGNED: Final = 0x01
_SIGNATURE_LEN: Final = 13
_V1_OVERHEAD: Final = 8  # header 6 + CRC 2
_V2_OVERHEAD: Final = 12  # header 10 + CRC 2
_MAGIC_RE: Final = re.compile(b"[\xfd\xfe]")
#: A forward sequence jump of this many frames or more is read as a restart, a duplicate or a
#: second stream with the same ids (a router, another channel), not as loss.
_SEQ_GAP_MAX: Final = 128

#: MAVLink signing timestamps count 10 microsecond units since 2015-01-01T00:00:00Z.
SIGNING_EPOCH_UNIX_S: Final = 1_420_070_400
_SIGNING_TS_MAX: Final = (1 << 48) - 1  # six bytes on the wire

#: Message ids accepted unsigned by default when signing is on (as PX4 does): HEARTBEAT, so
#: a ground station can see a vehicle whose key it lacks, and RADIO_STATUS, which telemetry
#: radios inject without a key. (ArduPilot also admits RADIO, id 166, for the same reason.)
DEFAULT_UNSIGNED_ALLOWED: Final = frozenset(
    {mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_RADIO_STATUS}
)

_CLASS_BY_NAME: Final[Mapping[str, Any]] = {
    cls.msgname: cls for cls in mavlink2.mavlink_map.values()
}
_NAME_BY_ID: Final[Mapping[int, str]] = {
    msg_id: cls.msgname for msg_id, cls in mavlink2.mavlink_map.items()
}

#: What a field of a message may be given as (``str`` is accepted for ``char[]`` fields).
FieldValue = int | float | str | bytes | Sequence[int] | Sequence[float]


class MavMessage(Protocol):
    """The part of a pymavlink message object this project relies on.

    pymavlink is untyped here, so its messages are ``Any``; this protocol names the methods
    used and leaves the message fields (``msg.lat``, ``msg.type``...) as ``Any``.
    """

    def get_type(self) -> str: ...
    def get_msgId(self) -> int: ...  # noqa: N802 (pymavlink's name)
    def get_srcSystem(self) -> int: ...  # noqa: N802
    def get_srcComponent(self) -> int: ...  # noqa: N802
    def get_seq(self) -> int: ...
    def get_signed(self) -> bool: ...
    def get_link_id(self) -> int | None: ...
    def get_msgbuf(self) -> bytearray: ...
    def to_dict(self) -> dict[str, Any]: ...
    def pack(self, mav: Any, force_mavlink1: bool = ...) -> bytes: ...
    def __getattr__(self, name: str) -> Any: ...


class LinkError(CompanionError):
    """Base of the errors of the MAVLink link layer."""


class LocalProtocolError(LinkError):
    """This side misused the API (bad id, bad key, a message that cannot be encoded)."""


class DropReason(StrEnum):
    """Why a piece of received input was dropped (one counter of :class:`RxStats` each)."""

    GARBAGE = "garbage"
    BAD_CRC = "bad_crc"
    BAD_SIGNATURE = "bad_signature"
    UNSIGNED_REJECTED = "unsigned_rejected"
    UNKNOWN_ID = "unknown_id"
    MALFORMED = "malformed"
    TRUNCATED = "truncated"


#: drops of frames whose framing was proven by their CRC: skipped whole, not resynced into
_SKIP_WHOLE: Final = frozenset({DropReason.BAD_SIGNATURE, DropReason.UNSIGNED_REJECTED})


class RemoteProtocolError(LinkError):
    """The peer sent something invalid. Never raised by the codec: kept as ``last_error``."""

    def __init__(self, reason: DropReason, detail: str, frame: bytes = b"") -> None:
        self.reason = reason
        self.detail = detail
        self.frame = frame
        super().__init__(f"{reason}: {detail}")


@dataclass(slots=True)
class RxStats:
    """Receive counters of one codec. They only ever grow (until the codec is replaced).

    ``garbage_bytes`` counts bytes skipped while looking for a start byte; every other drop
    counter counts frames. ``lost`` estimates frames missing from sequence-number gaps per
    (system, component), like pymavlink's ``mav_loss``, except that a jump of 128 or more is
    taken for a restart, a duplicate or a second stream with the same ids and not counted.
    """

    bytes_in: int = 0
    messages: int = 0
    garbage_bytes: int = 0
    bad_crc: int = 0
    bad_signature: int = 0
    unsigned_rejected: int = 0
    unsigned_accepted: int = 0
    unknown_id: int = 0
    malformed: int = 0
    truncated: int = 0
    lost: int = 0

    @property
    def dropped_frames(self) -> int:
        """Frames received but not delivered, all reasons together."""
        return (
            self.bad_crc
            + self.bad_signature
            + self.unsigned_rejected
            + self.unknown_id
            + self.malformed
            + self.truncated
        )

    def snapshot(self) -> RxStats:
        """A copy that will not change as the codec keeps counting."""
        return replace(self)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(slots=True)
class TxStats:
    """Send counters of one codec."""

    messages: int = 0
    bytes_out: int = 0

    def snapshot(self) -> TxStats:
        return replace(self)


class UnsignedFrame(NamedTuple):
    """What the unsigned-message policy is shown (the payload is not unpacked yet).

    ``had_signature`` is true for a signed frame whose signature failed (wrong key, replayed
    or stale timestamp): like the C library and pymavlink, such a frame is then judged as an
    unsigned one.
    """

    msg_id: int
    msg_name: str | None
    src_system: int
    src_component: int
    had_signature: bool


def signing_timestamp_from_unix(unix_time_s: float) -> int:
    """Convert UNIX time (s) to a MAVLink signing timestamp (10 us units since 2015)."""
    ts = int((unix_time_s - SIGNING_EPOCH_UNIX_S) * 100_000)
    if not 0 <= ts <= _SIGNING_TS_MAX:
        raise LocalProtocolError(f"unix time {unix_time_s!r} s is outside the signing epoch")
    return ts


def frame_length(header: bytes | bytearray | memoryview) -> int | None:
    """Total length of the frame starting at ``header[0]``, or None if it is not a start byte.

    Needs the first 3 bytes (2 for MAVLink 1).
    """
    magic = header[0]
    if magic == MAGIC_V1:
        return header[1] + _V1_OVERHEAD
    if magic == MAGIC_V2:
        extra = _SIGNATURE_LEN if header[2] & _IFLAG_SIGNED else 0
        return header[1] + _V2_OVERHEAD + extra
    return None


def message_names() -> frozenset[str]:
    """Every message name the dialect knows (``"HEARTBEAT"``, ``"OBSTACLE_DISTANCE_3D"``...)."""
    return frozenset(_CLASS_BY_NAME)


def build_message(name: str, /, **fields_: FieldValue) -> MavMessage:
    """Build a message of the dialect by name: ``build_message("HEARTBEAT", type=6, ...)``.

    Field names and defaults are those of the generated pymavlink class; ``str`` values of
    ``char[]`` fields are encoded as UTF-8. Raises :class:`LocalProtocolError` for an unknown
    message name or missing/unknown fields (out-of-range values are caught on encoding).
    """
    cls = _CLASS_BY_NAME.get(name)
    if cls is None:
        raise LocalProtocolError(f"unknown MAVLink message name {name!r}")
    kwargs: dict[str, Any] = dict(fields_)
    for field_name, field_type in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        value = kwargs.get(field_name)
        if field_type == "char" and isinstance(value, str):
            kwargs[field_name] = value.encode()
    try:
        msg: MavMessage = cls(**kwargs)
    except TypeError as exc:
        raise LocalProtocolError(f"{name}: {exc} (fields: {', '.join(cls.fieldnames)})") from None
    return msg


def _default_accept_unsigned(frame: UnsignedFrame) -> bool:
    return frame.msg_id in DEFAULT_UNSIGNED_ALLOWED


def _check_u8(name: str, value: object, lowest: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lowest <= value <= 255:
        raise LocalProtocolError(f"{name} = {value!r}: must be an int in {lowest}..255")
    return value


def _first_good_frame(buf: bytearray, start: int, n: int) -> int | None:
    """The first position in ``buf[start:n]`` where a complete frame of a known message
    with a good CRC begins (checked here, without decoding: no side effects), or None."""
    search = _MAGIC_RE.search
    k = start
    while (found := search(buf, k, n)) is not None:
        k = found.start()
        if n - k >= 3:  # start byte, length, flags or sequence
            v2 = buf[k] == MAGIC_V2
            hdr = 10 if v2 else 6
            end = k + hdr + buf[k + 1]
            if end + 2 <= n:
                msg_id = buf[k + 7] | buf[k + 8] << 8 | buf[k + 9] << 16 if v2 else buf[k + 5]
                cls = mavlink2.mavlink_map.get(msg_id)
                if cls is not None:
                    crc = crc16(bytes(buf[k + 1 : end]) + bytes((cls.crc_extra,)))
                    if crc == buf[end] | buf[end + 1] << 8:
                        return k
        k += 1
    return None


class MavlinkCodec:
    """One end of a MAVLink link, sans-IO: bytes in, messages out; messages in, bytes out.

    Parameters (keyword-only, validated before anything else):

    ``system_id`` (1..255) and ``component_id`` (0..255)
        Stamped on every frame sent.
    ``signing_key``
        32-byte secret. When set, every frame sent is signed and received frames must carry a
        valid signature unless ``accept_unsigned`` admits them.
    ``signing_link_id``
        The link id (0..255) written in outgoing signatures.
    ``accept_unsigned``
        Policy for unsigned (or badly signed) frames while a key is set; shown an
        :class:`UnsignedFrame`. Default: HEARTBEAT and RADIO_STATUS only.
    ``timestamp_source``
        Required with a key: returns the current signing timestamp in 10 us units since
        2015-01-01 (see :func:`signing_timestamp_from_unix`). The codec never reads a clock;
        it takes ``max(source(), last timestamp used or seen)`` before each send and receive,
        so timestamps stay monotonic even if the source steps back.
    """

    def __init__(
        self,
        *,
        system_id: int,
        component_id: int,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        accept_unsigned: Callable[[UnsignedFrame], bool] | None = None,
        timestamp_source: Callable[[], int] | None = None,
    ) -> None:
        self.system_id = _check_u8("system_id", system_id, 1)
        self.component_id = _check_u8("component_id", component_id, 0)
        _check_u8("signing_link_id", signing_link_id, 0)
        if signing_key is not None:
            if not isinstance(signing_key, bytes) or len(signing_key) != 32:
                raise LocalProtocolError("signing_key: must be exactly 32 bytes")
            if timestamp_source is None:
                raise LocalProtocolError(
                    "timestamp_source: required with signing_key (signing needs a clock)"
                )
        if accept_unsigned is not None and not callable(accept_unsigned):
            raise LocalProtocolError("accept_unsigned: must be callable or None")
        if timestamp_source is not None and not callable(timestamp_source):
            raise LocalProtocolError("timestamp_source: must be callable or None")

        self._timestamp_source = timestamp_source
        self._accept_unsigned = accept_unsigned or _default_accept_unsigned
        self._mav: Any = mavlink2.MAVLink(None, system_id, component_id)
        self._signing = signing_key is not None
        # unsigned frames: pymavlink's bytes from the fast encoder (the signing state is
        # pymavlink's own, so signed ones keep its packing)
        self._enc = FrameEncoder(system_id=system_id, component_id=component_id)
        if signing_key is not None:
            signing = self._mav.signing
            signing.secret_key = signing_key
            signing.link_id = signing_link_id
            signing.sign_outgoing = True
            signing.allow_unsigned_callback = self._allow_unsigned
        self._buf = bytearray()
        self._shadow = 0  # self._buf[:_shadow] is inside a frame already counted as dropped
        self._final = False  # parsing a datagram's bytes: nothing more will follow them
        self._last_seq: dict[int, int] = {}
        self._policy_frame: bytearray | None = None
        self._policy_error: Exception | None = None
        self.stats = RxStats()
        self.tx_stats = TxStats()
        self.last_error: RemoteProtocolError | None = None

    @property
    def signing(self) -> bool:
        """True when a signing key is set."""
        return self._signing

    @property
    def buffered(self) -> int:
        """Bytes of a partial frame waiting for the rest of it."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial frame (e.g. after reopening a serial port). Counters stay."""
        self._buf.clear()
        self._shadow = 0

    # -- receiving ------------------------------------------------------------------------

    def receive_data(self, data: bytes | bytearray | memoryview) -> list[MavMessage]:
        """Feed stream bytes (any amount); return the messages completed by them."""
        if not isinstance(data, bytes | bytearray | memoryview):
            raise LocalProtocolError(f"receive_data needs bytes, got {type(data).__name__}")
        self.stats.bytes_in += len(data)
        self._buf += data
        out: list[MavMessage] = []
        if self._signing:
            self._refresh_signing_time()
        self._parse(out)
        return out

    def receive_datagram(self, data: bytes | bytearray | memoryview) -> list[MavMessage]:
        """Feed one datagram: whole frames; a partial frame at its end counts as truncated."""
        if self._buf:
            self._drop_partial()
        self._final = True  # no more bytes will come: a frame cut short is resynced past
        try:
            out = self.receive_data(data)
        finally:
            self._final = False
        if self._buf:
            self._drop_partial()
        return out

    def receive_frame(self, frame: bytes | bytearray | memoryview) -> MavMessage | None:
        """Decode exactly one complete frame (e.g. a tlog record); None if it was dropped.

        The fast path for replay. Anything that is not exactly one frame is fed through
        :meth:`receive_datagram` and the first message it yields, if any, is returned.
        """
        n = len(frame)
        if n >= _V1_OVERHEAD and not self._buf and frame_length(frame) == n:
            self.stats.bytes_in += n
            if self._signing:
                self._refresh_signing_time()
            out: list[MavMessage] = []
            self._decode(bytearray(frame), out)
            return out[0] if out else None
        msgs = self.receive_datagram(frame)
        return msgs[0] if msgs else None

    def _drop_partial(self) -> None:
        if self._shadow < len(self._buf):
            self._count_drop(DropReason.TRUNCATED, f"{len(self._buf)} bytes", bytes(self._buf))
        self._buf.clear()
        self._shadow = 0

    def _parse(self, out: list[MavMessage]) -> None:
        buf = self._buf
        n = len(buf)
        i = 0
        shadow = self._shadow  # buf[:shadow] lies inside a frame already counted as dropped
        search = _MAGIC_RE.search
        while i < n:
            magic = buf[i]
            if magic != MAGIC_V2 and magic != MAGIC_V1:  # noqa: PLR1714 (hot path)
                found = search(buf, i)
                j = n if found is None else found.start()
                skipped = j - max(i, shadow)
                if skipped > 0:
                    self.stats.garbage_bytes += skipped
                    self.last_error = RemoteProtocolError(
                        DropReason.GARBAGE,
                        f"{skipped} bytes before a start byte",
                        bytes(buf[i : min(j, i + 64)]),
                    )
                i = j
                continue
            if n - i < 3:
                if not self._final:
                    break
                flen = n - i + 1  # a datagram ends inside this header: cut short
            elif magic == MAGIC_V1:
                flen = buf[i + 1] + _V1_OVERHEAD
            else:
                flen = buf[i + 1] + _V2_OVERHEAD
                if buf[i + 2] & _IFLAG_SIGNED:
                    flen += _SIGNATURE_LEN
            if n - i < flen:
                if not self._final:
                    # wait for the rest, unless a whole frame with a good CRC starts inside
                    # the claimed span: then this start byte was false (line noise), and
                    # waiting on it would hold up real frames (in lockstep, forever)
                    resume = _first_good_frame(buf, i + 1, n)
                    if resume is None:
                        break
                    if i >= shadow:
                        self.stats.garbage_bytes += resume - i
                    i = resume
                    continue
                # the datagram ends inside this frame: cut short, or a false start byte
                if i >= shadow:
                    self._count_drop(DropReason.TRUNCATED, f"{n - i} bytes", bytes(buf[i:]))
                    shadow = n
                i += 1
                continue
            reason = self._decode(buf[i : i + flen], out, count=i >= shadow)
            if reason is None or reason in _SKIP_WHOLE:
                i += flen
            else:
                if i >= shadow:
                    shadow = i + flen
                i += 1
        if i:
            del buf[:i]
        self._shadow = max(0, shadow - i)

    def _decode(
        self, frame: bytearray, out: list[MavMessage], *, count: bool = True
    ) -> DropReason | None:
        """Decode one frame into ``out``; the reason it was dropped, or None.

        ``count`` False: a drop is not counted (a candidate inside a dropped frame's span).
        """
        v2 = frame[0] == MAGIC_V2
        if v2 and frame[2] & ~_IFLAG_SIGNED:
            return self._drop(
                DropReason.MALFORMED, f"unsupported incompat_flags 0x{frame[2]:02x}", frame, count
            )
        mav = self._mav
        signing = mav.signing
        restore: tuple[tuple[int, int, int], int | None] | None = None
        rejects = 0
        if self._signing:
            rejects = signing.reject_count
            if v2 and frame[2] & _IFLAG_SIGNED:
                key = (frame[-13], frame[5], frame[6])
                restore = (key, signing.stream_timestamps.get(key))
            self._policy_frame = frame
        try:
            # unsigned frames on an unsigned link: the fast decoder (pymavlink's object), or
            # pymavlink's own decode for whatever it leaves (and for every error)
            fast = None if self._signing else decode_unsigned(frame)
            msg: MavMessage = fast if fast is not None else mav.decode(frame)
        except mavlink2.MAVError as exc:
            self._policy_frame = None
            if self._policy_error is not None:
                err, self._policy_error = self._policy_error, None
                raise err from None
            detail = str(exc)
            if self._signing and signing.reject_count != rejects:
                if restore is not None:
                    self._restore_stream(*restore)
                    reason = DropReason.BAD_SIGNATURE
                else:
                    reason = DropReason.UNSIGNED_REJECTED
            elif detail.startswith("invalid MAVLink CRC"):
                reason = DropReason.BAD_CRC
            else:
                reason = DropReason.MALFORMED
            return self._drop(reason, detail, frame, count)
        except (struct.error, ValueError, TypeError, IndexError, KeyError, OverflowError) as exc:
            # pymavlink wraps its own failures in MAVError; this is defence in depth so that
            # a decoder bug triggered by outside data cannot stop the control loop.
            self._policy_frame = None
            return self._drop(DropReason.MALFORMED, f"decoder failed: {exc!r}", frame, count)
        self._policy_frame = None
        if msg.get_msgId() < 0:  # MAVLink_unknown: the CRC cannot be checked without the XML
            msg_id = frame[5] if not v2 else frame[7] | frame[8] << 8 | frame[9] << 16
            return self._drop(DropReason.UNKNOWN_ID, f"msgid {msg_id}", frame, count)
        if restore is not None and not msg.get_signed():
            # a bad signature let in by the unsigned policy: keep the stream's timestamp
            self._restore_stream(*restore)
        stats = self.stats
        stats.messages += 1
        if v2:
            seq, key_id = frame[4], frame[5] << 8 | frame[6]
        else:
            seq, key_id = frame[2], frame[3] << 8 | frame[4]
        last = self._last_seq.get(key_id)
        if last is not None:
            gap = (seq - last - 1) & 0xFF
            if gap < _SEQ_GAP_MAX:
                stats.lost += gap
        self._last_seq[key_id] = seq
        out.append(msg)
        return None

    def _drop(
        self, reason: DropReason, detail: str, frame: bytes | bytearray, count: bool
    ) -> DropReason:
        if count:
            self._count_drop(reason, detail, frame)
        return reason

    def _restore_stream(self, key: tuple[int, int, int], previous: int | None) -> None:
        stamps = self._mav.signing.stream_timestamps
        if previous is None:
            stamps.pop(key, None)
        else:
            stamps[key] = previous

    def _count_drop(self, reason: DropReason, detail: str, frame: bytes | bytearray) -> None:
        stats = self.stats
        setattr(stats, reason.value, getattr(stats, reason.value) + 1)
        self.last_error = RemoteProtocolError(reason, detail, bytes(frame))

    def _allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        """pymavlink's ``allow_unsigned_callback``: apply the policy to the frame in hand."""
        frame = self._policy_frame
        if frame is None:  # pragma: no cover - pymavlink only calls this from decode()
            return False
        v2 = frame[0] == MAGIC_V2
        info = UnsignedFrame(
            msg_id=msg_id,
            msg_name=_NAME_BY_ID.get(msg_id),
            src_system=frame[5] if v2 else frame[3],
            src_component=frame[6] if v2 else frame[4],
            had_signature=v2 and bool(frame[2] & _IFLAG_SIGNED),
        )
        try:
            accepted = bool(self._accept_unsigned(info))
        except Exception as exc:  # noqa: BLE001 (re-raised by _decode: a bug in the policy)
            self._policy_error = exc
            return False
        if accepted:
            self.stats.unsigned_accepted += 1
        return accepted

    # -- sending --------------------------------------------------------------------------

    def send(self, msg: MavMessage) -> bytes:
        """Encode one message as a MAVLink 2 frame (signed if a key is set)."""
        if not isinstance(msg, mavlink2.MAVLink_message):
            raise LocalProtocolError(
                f"send needs a message of pymavlink's v20 ardupilotmega dialect, "
                f"got {type(msg).__name__}"
            )
        if msg.get_msgId() < 0:
            raise LocalProtocolError(f"cannot send a {msg.get_type()} pseudo-message")
        mav = self._mav
        data: bytes | None = None
        if self._signing:
            self._refresh_signing_time()
        else:
            enc = self._enc
            enc.seq = mav.seq
            # a value the message's format refuses is left to pymavlink, for its error
            with contextlib.suppress(struct.error, TypeError, ValueError, AttributeError):
                data = enc.frame(msg, enc.payload(msg))
        if data is None:
            try:
                data = msg.pack(mav)
            except (struct.error, TypeError, ValueError, AttributeError) as exc:
                raise LocalProtocolError(f"cannot encode {msg.get_type()}: {exc}") from None
        mav.seq = (mav.seq + 1) & 0xFF
        self.tx_stats.messages += 1
        self.tx_stats.bytes_out += len(data)
        return data

    def encode(self, name: str, /, **fields_: FieldValue) -> bytes:
        """Build and encode in one step: ``codec.encode("HEARTBEAT", type=6, ...)``."""
        return self.send(build_message(name, **fields_))

    def _refresh_signing_time(self) -> None:
        source = self._timestamp_source
        assert source is not None
        now = source()
        if isinstance(now, bool) or not isinstance(now, int) or not 0 <= now <= _SIGNING_TS_MAX:
            raise LocalProtocolError(
                f"timestamp_source returned {now!r}: must be an int in 0..2**48-1 "
                "(10 us units since 2015-01-01)"
            )
        signing = self._mav.signing
        signing.timestamp = max(signing.timestamp, now)
