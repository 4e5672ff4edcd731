"""FrameEncoder: pymavlink's frames byte for byte, for every message of the dialect."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.link import framing as wire
from companion.link.codec import MavlinkCodec, dialect
from companion.link.framing import FrameEncoder

_INT_RANGE = {
    "int8_t": (-128, 127),
    "uint8_t": (0, 255),
    "int16_t": (-32768, 32767),
    "uint16_t": (0, 65535),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}
CLASSES = sorted(dialect.mavlink_map.values(), key=lambda c: c.id)


def _value(ftype: str, length: int, draw_int, draw_float):
    if ftype == "char":
        return bytes(draw_int(0x20, 0x7E) for _ in range(draw_int(0, length or 1)))
    if ftype in ("float", "double"):
        one = draw_float
    else:
        lo, hi = _INT_RANGE[ftype]

        def one():
            return draw_int(lo, hi)

    if length:
        return [one() for _ in range(length)]
    return one()


def _message(cls, draw_int, draw_float):
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    args = [
        _value(t, lengths[n], draw_int, draw_float)
        for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)
    ]
    return cls(*args)


def _reference(msg, seq: int, sysid: int = 1, compid: int = 1) -> bytes:
    mav = dialect.MAVLink(None, sysid, compid)
    mav.seq = seq
    return bytes(msg.pack(mav))


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.msgname)
def test_every_message_of_the_dialect_frames_as_pymavlink_does(cls):
    enc = FrameEncoder(system_id=1, component_id=1)
    zeros = _message(cls, lambda lo, hi: max(lo, 0) if lo <= 0 <= hi else lo, lambda: 0.0)
    ones = _message(cls, lambda lo, hi: min(hi, 1), lambda: 1.5)
    for seq, msg in enumerate((zeros, ones, zeros)):
        assert enc.encode(msg) == _reference(msg, seq)
    assert enc._packers[cls] is not None  # the fast path, not the fallback


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_random_field_values_frame_as_pymavlink_does(data):
    cls = data.draw(st.sampled_from(CLASSES))
    msg = _message(
        cls,
        lambda lo, hi: data.draw(st.integers(lo, hi)),
        lambda: data.draw(st.floats(width=32, allow_nan=False)),
    )
    seq = data.draw(st.integers(0, 255))
    enc = FrameEncoder(system_id=data.draw(st.integers(1, 255)), component_id=158)
    enc.seq = seq
    assert enc.encode(msg) == _reference(msg, seq, enc.system_id, 158)
    assert enc.seq == (seq + 1) & 0xFF


def test_frames_decode_and_sequence_wraps():
    enc = FrameEncoder(system_id=3, component_id=7)
    rx = MavlinkCodec(system_id=255, component_id=190)
    hb = dialect.MAVLink_heartbeat_message(2, 12, 29, 0, 3, 3)
    frames = [enc.encode(hb) for _ in range(300)]
    msgs = rx.receive_datagram(b"".join(frames))
    assert len(msgs) == 300
    assert rx.stats.lost == 0
    assert [m.get_seq() for m in msgs[254:258]] == [254, 255, 0, 1]
    assert (msgs[0].get_srcSystem(), msgs[0].get_srcComponent()) == (3, 7)


def test_a_class_that_does_not_match_is_packed_by_pymavlink(monkeypatch):
    monkeypatch.setattr(wire, "_payload_packer", lambda cls: lambda m: b"\x01\x02")
    enc = FrameEncoder(system_id=1, component_id=1)
    msg = dialect.MAVLink_system_time_message(123, 456)
    assert enc.encode(msg) == _reference(msg, 0)
    assert enc._packers[type(msg)] is None
    assert enc.encode(msg) == _reference(msg, 1)


def test_bad_ids_are_refused():
    with pytest.raises(ValueError, match="bad ids"):
        FrameEncoder(system_id=0, component_id=1)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_the_unsigned_codec_sends_pymavlinks_bytes(data):
    """MavlinkCodec.send on an unsigned link: the fast encoder, numbered by the codec's own
    sequence, pymavlink's bytes (signed links keep pymavlink's packing: test_codec)."""
    cls = data.draw(st.sampled_from(CLASSES))
    msgs = [
        _message(
            cls,
            lambda lo, hi: data.draw(st.integers(lo, hi)),
            lambda: data.draw(st.floats(width=32, allow_nan=False)),
        )
        for _ in range(2)
    ]
    codec = MavlinkCodec(system_id=7, component_id=191)
    start = data.draw(st.integers(0, 255))
    codec._mav.seq = start
    for k, msg in enumerate(msgs):
        assert codec.send(msg) == _reference(msg, (start + k) & 0xFF, 7, 191)
    assert codec._mav.seq == (start + 2) & 0xFF


def test_a_value_out_of_range_is_refused_by_the_codec_as_before():
    from companion.link.codec import LocalProtocolError, build_message

    codec = MavlinkCodec(system_id=1, component_id=191)
    good = build_message("NAMED_VALUE_FLOAT", time_boot_ms=1, name=b"FPID_KA", value=1.0)
    bad = build_message("NAMED_VALUE_FLOAT", time_boot_ms=-1, name=b"FPID_KA", value=1.0)
    first = codec.send(good)
    with pytest.raises(LocalProtocolError, match="cannot encode NAMED_VALUE_FLOAT"):
        codec.send(bad)
    # the refusal numbered nothing, and the class keeps the fast path
    assert codec.send(good) == _reference(good, 1, 1, 191)
    assert first == _reference(good, 0, 1, 191)
    assert codec._enc._packers[type(good)] is not None


def _same_message(a, b) -> None:
    assert type(a) is type(b)
    va = {k: v for k, v in vars(a).items() if k != "_header"}
    vb = {k: v for k, v in vars(b).items() if k != "_header"}
    assert va == vb
    assert vars(a._header) == vars(b._header)


@settings(max_examples=400, deadline=None)
@given(st.data())
def test_the_fast_decoder_gives_pymavlinks_object(data):
    """decode_unsigned: the message pymavlink's decode gives, attribute by attribute (the
    header, _msgbuf, _payload, _crc included), for MAVLink 2 frames (trailing zeros cut)
    and MAVLink 1 frames of every message that has a MAVLink 1 form."""
    cls = data.draw(st.sampled_from(CLASSES))
    msg = _message(
        cls,
        lambda lo, hi: data.draw(st.integers(lo, hi)),
        lambda: data.draw(st.floats(width=32, allow_nan=False)),
    )
    sender = dialect.MAVLink(None, data.draw(st.integers(1, 255)), data.draw(st.integers(0, 255)))
    sender.seq = data.draw(st.integers(0, 255))
    v1 = cls.id < 256 and data.draw(st.booleans())
    frame = bytearray(msg.pack(sender, force_mavlink1=v1))
    got = wire.decode_unsigned(bytearray(frame))
    assert got is not None
    _same_message(got, dialect.MAVLink(None, 255, 0).decode(bytearray(frame)))


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.msgname)
def test_the_fast_decoder_takes_every_message_of_the_dialect(cls):
    zeros = _message(cls, lambda lo, hi: max(lo, 0) if lo <= 0 <= hi else lo, lambda: 0.0)
    frame = bytearray(FrameEncoder(system_id=1, component_id=1).encode(zeros))
    got = wire.decode_unsigned(bytearray(frame))
    assert got is not None
    _same_message(got, dialect.MAVLink(None, 255, 0).decode(bytearray(frame)))


def test_the_fast_decoder_leaves_to_pymavlink_what_it_does_not_handle():
    enc = FrameEncoder(system_id=1, component_id=1)
    good = bytearray(enc.encode(dialect.MAVLink_named_value_float_message(5, b"FPID_KA", 1.5)))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    signed = bytearray(good)
    signed[2] = 0x01  # the signed flag (no signature follows: pymavlink's to refuse)
    short = good[:-1]
    unknown = bytearray(good)
    unknown[7:10] = (0xFF, 0xFF, 0x00)  # a message id the dialect does not have
    for frame in (bad_crc, signed, short, unknown):
        assert wire.decode_unsigned(frame) is None
    # and the codec still reports those as pymavlink's decode did
    codec = MavlinkCodec(system_id=255, component_id=0)
    assert codec.receive_datagram(bytes(bad_crc)) == []
    assert codec.stats.bad_crc == 1
    (msg,) = codec.receive_datagram(bytes(good))
    assert (msg.name, msg.value, msg.time_boot_ms) == ("FPID_KA", 1.5, 5)
