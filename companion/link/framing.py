"""MAVLink 2 framing: pymavlink's bytes, without its per-call cost (sim-bridge's telemetry,
the companion's codec on unsigned links, the recorder's frames).

Theory of operation
-------------------
pymavlink packs a message in two steps: the generated ``pack`` puts the fields through
the message's ``struct`` format (``unpacker``), then the generic ``MAVLink_message._pack``
builds a header object, a bytearray, a CRC object and the frame. The second step costs
more than the first and more than the simulation of a telemetry message. A
:class:`FrameEncoder` does the same thing directly: the payload with the class's own
``unpacker`` and fields in its own wire order (``ordered_fieldnames``, arrays expanded to
``array_lengths``, ``char`` fields from the raw bytes pymavlink keeps in ``_<name>_raw``),
MAVLink 2's trailing-zero truncation (at least one byte stays), the 10-byte header and the
CRC-16/MCRF4XX over header and payload plus the message's CRC-extra (pymavlink's own
``x25crc``). One encoder is one sender: it numbers its frames ``0, 1, ... 255, 0``.

Unsigned frames only: a signed link keeps pymavlink's packing (the codec), which owns the
signing state. The output is pymavlink's byte for byte; the tests hold every message of the
dialect to that, and a class whose first message does not match is packed by pymavlink for
good (a safety net for a future pymavlink, never expected to trigger).

:meth:`FrameEncoder.payload` is split from :meth:`FrameEncoder.frame` so that a message sent
on several links (the world's broadcasts) is packed once and only framed per link.
"""

from __future__ import annotations

import operator
import struct
from collections.abc import Callable
from typing import Any, Final

from pymavlink.dialects.v20 import ardupilotmega as dialect

__all__ = ["FrameEncoder", "crc16", "decode_unsigned"]

_mcrf4xx: Final[Any] = getattr(dialect, "mcrf4xx", None)  # fastcrc's, when installed


def crc16(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX of ``data`` (pymavlink's ``x25crc``; fastcrc's when present)."""
    if _mcrf4xx is not None:
        return int(_mcrf4xx(data, 0xFFFF))
    return int(dialect.x25crc(data).crc)


_HEADER: Final = struct.Struct("<BBBBBBBHB")
_CRC: Final = struct.Struct("<H")
_crc = crc16

Payload = Callable[[Any], bytes]


_CRC_EXTRA: dict[type, bytes] = {}


def _crc_extra(cls: Any) -> bytes:
    extra = _CRC_EXTRA.get(cls)
    if extra is None:
        extra = _CRC_EXTRA[cls] = bytes((cls.crc_extra,))
    return extra


def _payload_packer(cls: Any) -> Payload:
    """``msg -> payload bytes`` for one generated message class (its ``pack``'s arguments)."""
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    names: list[str] = []
    arrays: list[tuple[int, int]] = []  # (position in names, length) of numeric arrays
    for name, length in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True):
        if types[name] == "char":
            names.append(f"_{name}_raw")
        else:
            if length:
                arrays.append((len(names), length))
            names.append(name)
    pack = cls.unpacker.pack
    if len(names) == 1:
        only = operator.attrgetter(names[0])
        if arrays:
            n = arrays[0][1]
            return lambda m: bytes(pack(*only(m)[:n]))
        return lambda m: bytes(pack(only(m)))
    get = operator.attrgetter(*names)
    if not arrays:
        return lambda m: bytes(pack(*get(m)))
    where = dict(arrays)

    def packed(m: Any) -> bytes:
        flat: list[Any] = []
        for i, v in enumerate(get(m)):
            n = where.get(i)
            if n is None:
                flat.append(v)
            else:
                flat.extend(v[:n])
        return bytes(pack(*flat))

    return packed


class FrameEncoder:
    """MAVLink 2 frames (unsigned) from one sender; see the module notes."""

    def __init__(self, *, system_id: int, component_id: int) -> None:
        if not 1 <= system_id <= 255 or not 0 <= component_id <= 255:
            raise ValueError(f"bad ids {system_id}/{component_id}")
        self.system_id = system_id
        self.component_id = component_id
        self.seq = 0
        self._packers: dict[type, Payload | None] = {}  # None: pymavlink packs this class
        self._mav: Any = dialect.MAVLink(None, system_id, component_id)

    def payload(self, msg: Any) -> bytes | None:
        """The truncated payload of ``msg``, or None when pymavlink must pack it."""
        cls = type(msg)
        packers = self._packers
        packer = packers[cls] if cls in packers else self._adopt(cls, msg)
        if packer is None:
            return None
        raw = packer(msg)
        return raw.rstrip(b"\x00") or raw[:1]

    def frame(self, msg: Any, payload: bytes | None) -> bytes:
        """The next frame carrying ``msg`` (``payload`` from :meth:`payload`)."""
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        if payload is None:
            mav = self._mav
            mav.seq = seq
            data: bytes = msg.pack(mav)
            return data
        cls = type(msg)  # not msg.id: BATTERY_STATUS and STATUSTEXT have a field "id"
        mid = cls.id
        head = _HEADER.pack(
            0xFD, len(payload), 0, 0, seq, self.system_id, self.component_id,
            mid & 0xFFFF, mid >> 16,
        )  # fmt: skip
        body = head + payload
        return body + _CRC.pack(_crc(body[1:] + _crc_extra(cls)))

    def encode(self, msg: Any) -> bytes:
        return self.frame(msg, self.payload(msg))

    def _adopt(self, cls: type, msg: Any) -> Payload | None:
        """Build the class's packer and check it once against pymavlink's whole frame."""
        try:
            packer: Payload | None = _payload_packer(cls)
            assert packer is not None
            raw = packer(msg)
        except (AttributeError, KeyError, TypeError, ValueError, struct.error):
            packer = None
        else:
            ref = dialect.MAVLink(None, self.system_id, self.component_id)
            ref.seq = self.seq
            theirs = bytes(msg.pack(ref))
            seq = self.seq
            mine = self.frame(msg, raw.rstrip(b"\x00") or raw[:1])
            self.seq = seq
            if mine != theirs:
                packer = None
        self._packers[cls] = packer
        return packer


# -- decoding --------------------------------------------------------------------------------
#
# pymavlink's ``MAVLink.decode`` spends most of its time around the message, not in it: a
# struct for the header, a CRC object, slicing, and for messages with arrays a loop that
# sums the lengths of the fields before each one. :func:`decode_unsigned` does the same
# steps with what can be computed once per class computed once, and builds the message
# with the class's own constructor, so the object is the one pymavlink would give (every
# attribute, the header, ``_msgbuf``, ``_payload``, ``_crc``): the tests compare them
# attribute by attribute for every message of the dialect. Anything it does not handle
# (a signed frame, an unknown id, a bad CRC, a payload the format refuses) it leaves to
# pymavlink, which then gives its own result or error.


class _Plan:
    """What decoding one message class needs, computed once."""

    __slots__ = ("arrays", "cls", "crc_extra", "order", "size", "strings", "unpack")

    def __init__(self, cls: Any) -> None:
        self.cls = cls
        self.crc_extra = bytes((cls.crc_extra,))
        self.size = cls.unpacker.size
        self.unpack = cls.unpacker.unpack
        lengths = cls.lengths
        # pymavlink: fields in wire order are flattened (arrays expanded, except char
        # arrays, which struct gives as one bytes); the constructor takes them in
        # declaration order (``orders``)
        starts = [sum(lengths[:o]) for o in range(len(lengths))]
        self.order = tuple(cls.orders)
        flat = sum(lengths) == len(lengths)
        # (start, length) for each constructor argument when some field is an array
        self.arrays: tuple[tuple[int, int], ...] | None = (
            None if flat else tuple((starts[o], lengths[o]) for o in cls.orders)
        )
        # the arguments struct gives as bytes (pymavlink strips their trailing NULs)
        probe = cls.unpacker.unpack(bytes(self.size))
        firsts = [starts[o] for o in cls.orders]
        self.strings = tuple(i for i, k in enumerate(firsts) if isinstance(probe[k], bytes))


_PLANS: dict[int, _Plan | None] = {}
_HEADER_CLS: Final[Any] = dialect.MAVLink_header
_MAP: Final[dict[int, Any]] = dialect.mavlink_map


def _plan(msg_id: int) -> _Plan | None:
    plan = _PLANS.get(msg_id)
    if plan is None and msg_id not in _PLANS:
        cls = _MAP.get(msg_id)
        plan = _PLANS[msg_id] = _Plan(cls) if cls is not None else None
    return plan


def decode_unsigned(frame: bytearray) -> Any | None:
    """The message in one complete unsigned MAVLink 1 or 2 ``frame`` (pymavlink's object),
    or None when pymavlink must decode it (see the notes above)."""
    if frame[0] == 0xFD:
        if frame[2]:  # signed (or an incompatibility flag): pymavlink's
            return None
        mlen, seq, src_sys, src_comp = frame[1], frame[4], frame[5], frame[6]
        msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
        compat, head = frame[3], 10
    else:
        mlen, seq, src_sys, src_comp, msg_id = frame[1], frame[2], frame[3], frame[4], frame[5]
        compat, head = 0, 6
    end = head + mlen
    if len(frame) != end + 2:
        return None
    plan = _PLANS[msg_id] if msg_id in _PLANS else _plan(msg_id)
    if plan is None:
        return None
    crc = frame[end] | frame[end + 1] << 8
    if _crc(bytes(frame[1:end]) + plan.crc_extra) != crc:
        return None
    size = plan.size
    payload = bytes(frame[head:end])
    if mlen < size:
        payload += bytes(size - mlen)
    elif mlen > size:
        payload = payload[:size]
    try:
        t = plan.unpack(payload)
    except struct.error:
        return None
    arrays = plan.arrays
    if arrays is None:
        args: list[Any] = [t[o] for o in plan.order]
    else:
        args = []
        for start, n in arrays:
            v = t[start]
            args.append(v if n == 1 or isinstance(v, bytes) else list(t[start : start + n]))
    for i in plan.strings:
        args[i] = args[i].rstrip(b"\x00")
    try:
        m = plan.cls(*args)
    except Exception:  # noqa: BLE001 - pymavlink's decode reports it (as MAVError)
        return None
    m._signed = False  # noqa: SLF001 - the attributes pymavlink's decode sets
    m._msgbuf = frame  # noqa: SLF001
    m._payload = frame[6:end]  # noqa: SLF001 - pymavlink's slice (from 6, also for v2)
    m._crc = crc  # noqa: SLF001
    m._header = _HEADER_CLS(msg_id, 0, compat, mlen, seq, src_sys, src_comp)  # noqa: SLF001
    return m
