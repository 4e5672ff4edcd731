"""The sans-IO MAVLink codec: encoding, framing, counting bad input, signing, real tlogs."""

from __future__ import annotations

import dataclasses
import math
import random
import struct
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.link.codec import (
    DropReason,
    FieldValue,
    LocalProtocolError,
    MavlinkCodec,
    MavMessage,
    RemoteProtocolError,
    RxStats,
    UnsignedFrame,
    build_message,
    dialect,
    frame_length,
    message_names,
    signing_timestamp_from_unix,
)
from tests.helpers import ConnectionPair

m2 = dialect
KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
T0 = signing_timestamp_from_unix(1_700_000_000.0)


def _tlog_dir() -> Path:
    here = Path(__file__).resolve().parents[1] / "data" / "tlogs"
    if here.is_dir():
        return here
    return Path("/work/shared/data/tlogs")


TLOGS = _tlog_dir()


def codec(**kw) -> MavlinkCodec:
    kw.setdefault("system_id", 255)
    kw.setdefault("component_id", 190)
    return MavlinkCodec(**kw)


class Clock:
    """An injected signing clock the test moves by hand."""

    def __init__(self, t: int = T0) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def sample_messages() -> list[MavMessage]:
    """A spread of the messages this project sends and receives."""
    return [
        build_message("HEARTBEAT", type=6, autopilot=8, base_mode=0, custom_mode=0,
                      system_status=4, mavlink_version=3),
        build_message("SYS_STATUS", onboard_control_sensors_present=1,
                      onboard_control_sensors_enabled=1, onboard_control_sensors_health=1,
                      load=500, voltage_battery=12600, current_battery=-1,
                      battery_remaining=80, drop_rate_comm=0, errors_comm=0, errors_count1=0,
                      errors_count2=0, errors_count3=0, errors_count4=0),
        build_message("ATTITUDE", time_boot_ms=1234, roll=0.1, pitch=-0.2, yaw=3.0,
                      rollspeed=0.01, pitchspeed=0.02, yawspeed=-0.03),
        build_message("LOCAL_POSITION_NED", time_boot_ms=99, x=1.5, y=-2.25, z=-10.0,
                      vx=0.5, vy=0.0, vz=-0.125),
        build_message("GLOBAL_POSITION_INT", time_boot_ms=5, lat=-353632620, lon=1491652374,
                      alt=584000, relative_alt=10000, vx=1, vy=-2, vz=3, hdg=27000),
        build_message("SET_POSITION_TARGET_LOCAL_NED", time_boot_ms=10, target_system=1,
                      target_component=1, coordinate_frame=1, type_mask=0b0000110000000111,
                      x=0.0, y=0.0, z=0.0, vx=1.0, vy=2.0, vz=-0.5, afx=0.1, afy=0.2, afz=0.3,
                      yaw=0.0, yaw_rate=0.0),
        build_message("COMMAND_LONG", target_system=1, target_component=1, command=400,
                      confirmation=0, param1=1.0, param2=0.0, param3=0.0, param4=0.0,
                      param5=0.0, param6=0.0, param7=0.0),
        build_message("COMMAND_ACK", command=400, result=0),
        build_message("STATUSTEXT", severity=6, text="FPID-APFM engaged"),
        build_message("PARAM_SET", target_system=1, target_component=1, param_id="MPC_XY_VEL_MAX",
                      param_value=5.0, param_type=9),
        build_message("OBSTACLE_DISTANCE", time_usec=1, sensor_type=0,
                      distances=[100 + i for i in range(72)], increment=5, min_distance=20,
                      max_distance=4000),
        build_message("OBSTACLE_DISTANCE_3D", time_boot_ms=7, sensor_type=0, frame=1,
                      obstacle_id=3, x=4.0, y=5.0, z=-1.0, min_distance=0.2, max_distance=40.0),
        build_message("WIND", direction=180.0, speed=3.5, speed_z=0.1),
        build_message("WIND_COV", time_usec=10, wind_x=1.0, wind_y=2.0, wind_z=0.0,
                      var_horiz=0.5, var_vert=0.25, wind_alt=30.0, horiz_accuracy=1.0,
                      vert_accuracy=2.0),
        build_message("ADSB_VEHICLE", ICAO_address=0xABCDEF, lat=-353000000, lon=1491000000,
                      altitude_type=0, altitude=100000, heading=9000, hor_velocity=2000,
                      ver_velocity=0, callsign="QFA12", emitter_type=1, tslc=1, flags=3,
                      squawk=7000),
        build_message("TIMESYNC", tc1=0, ts1=123456789012345),
        build_message("ODOMETRY", time_usec=5, frame_id=1, child_frame_id=8, x=1.0, y=2.0,
                      z=3.0, q=[1.0, 0.0, 0.0, 0.0], vx=0.0, vy=0.0, vz=0.0, rollspeed=0.0,
                      pitchspeed=0.0, yawspeed=0.0, pose_covariance=[math.nan] * 21,
                      velocity_covariance=[math.nan] * 21),
    ]  # fmt: skip


def _f32(x: float) -> float:
    rounded: float = struct.unpack("<f", struct.pack("<f", x))[0]
    return rounded


def fields_equal(a, b) -> bool:
    """Field by field; the sent side's float fields rounded to float32 as on the wire."""
    if a.get_type() != b.get_type():
        return False
    for name, ftype in zip(a.fieldnames, a.fieldtypes, strict=True):
        x, y = getattr(a, name), getattr(b, name)
        xs = x if isinstance(x, list) else [x]
        ys = y if isinstance(y, list) else [y]
        for u0, v in zip(xs, ys, strict=True):
            u = _f32(u0) if ftype == "float" else u0
            if isinstance(u, float) and math.isnan(u):
                if not (isinstance(v, float) and math.isnan(v)):
                    return False
            elif u != v:
                return False
    return True


def mavlink1_frame(msg: MavMessage, *, system: int, component: int, seq: int = 0) -> bytes:
    """A MAVLink 1 frame from another system, packed by a plain pymavlink object."""
    mav = m2.MAVLink(None, system, component)
    mav.seq = seq
    return msg.pack(mav, force_mavlink1=True)


def mixed_stream() -> tuple[bytes, list[bytes]]:
    """v2 frames from us, v1 frames from system 42, v2 from system 1: bytes and frames."""
    a = codec(system_id=1, component_id=1)
    frames: list[bytes] = []
    for i, msg in enumerate(sample_messages()):
        frames.append(a.send(msg))
        if msg.get_msgId() < 256:  # MAVLink 1 has 8-bit message ids
            frames.append(mavlink1_frame(msg, system=42, component=200, seq=i))
    return b"".join(frames), frames


# -- construction -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"system_id": 0}, "system_id"),
        ({"system_id": 256}, "system_id"),
        ({"system_id": True}, "system_id"),
        ({"system_id": "1"}, "system_id"),
        ({"component_id": -1}, "component_id"),
        ({"component_id": 256}, "component_id"),
        ({"signing_link_id": 300}, "signing_link_id"),
        ({"signing_key": b"short", "timestamp_source": lambda: 0}, "32 bytes"),
        ({"signing_key": "x" * 32, "timestamp_source": lambda: 0}, "32 bytes"),
        ({"signing_key": KEY}, "timestamp_source"),
        ({"accept_unsigned": 3}, "accept_unsigned"),
        ({"timestamp_source": 5}, "timestamp_source"),
    ],
)
def test_constructor_validates(kw, needle):
    with pytest.raises(LocalProtocolError, match=needle):
        codec(**kw)


def test_constructor_is_keyword_only():
    with pytest.raises(TypeError):
        MavlinkCodec(1, 1)  # type: ignore[call-arg]  # the misuse under test


# -- encoding -----------------------------------------------------------------------------


def test_round_trip_many_message_types():
    a, b = codec(system_id=1, component_id=1), codec()
    pair = ConnectionPair(a=a, b=b)
    sent = sample_messages()
    got = pair.a_to_b(*sent)
    assert [m.get_type() for m in got] == [m.get_type() for m in sent]
    for s, g in zip(sent, got, strict=True):
        assert fields_equal(s, g), (s, g)
        assert g.get_srcSystem() == 1
        assert g.get_srcComponent() == 1
    assert b.stats.messages == len(sent)
    assert b.stats.dropped_frames == 0
    assert b.stats.garbage_bytes == 0
    assert a.tx_stats.messages == len(sent)


def test_send_stamps_ids_sequence_and_mavlink2():
    a = codec(system_id=7, component_id=191)
    hb = sample_messages()[0]
    frames = [a.send(hb) for _ in range(258)]
    assert all(f[0] == 0xFD for f in frames)
    assert [f[4] for f in frames[:3]] == [0, 1, 2]
    assert frames[256][4] == 0  # wraps after 255
    assert {(f[5], f[6]) for f in frames} == {(7, 191)}
    assert all(frame_length(f) == len(f) for f in frames)


def test_encode_by_name():
    a, b = codec(), codec()
    data = a.encode("COMMAND_ACK", command=176, result=4)
    (msg,) = b.receive_data(data)
    assert msg.get_type() == "COMMAND_ACK"
    assert (msg.command, msg.result) == (176, 4)


def test_encode_errors_are_local():
    a = codec()
    with pytest.raises(LocalProtocolError, match="unknown MAVLink message name"):
        a.encode("NO_SUCH_MESSAGE")
    with pytest.raises(LocalProtocolError, match="COMMAND_ACK"):
        a.encode("COMMAND_ACK", command=1)  # missing result
    with pytest.raises(LocalProtocolError, match="COMMAND_ACK"):
        a.encode("COMMAND_ACK", command=1, result=0, bogus=3)
    with pytest.raises(LocalProtocolError, match="cannot encode"):
        a.encode("COMMAND_ACK", command=1, result=300)  # uint8 out of range
    with pytest.raises(LocalProtocolError, match="dialect"):
        a.send(object())  # type: ignore[arg-type]
    with pytest.raises(LocalProtocolError, match="receive_data needs bytes"):
        a.receive_data("text")  # type: ignore[arg-type]
    assert a.tx_stats.messages == 0


def test_dialect_has_the_messages_the_project_needs():
    names = message_names()
    for name in ("OBSTACLE_DISTANCE_3D", "WIND", "ADSB_VEHICLE", "WIND_COV",
                 "SET_POSITION_TARGET_LOCAL_NED", "POSITION_TARGET_LOCAL_NED"):  # fmt: skip
        assert name in names


def _value_strategy(field_type: str, length: int):
    ints = {
        "uint8_t": (0, 2**8 - 1), "int8_t": (-(2**7), 2**7 - 1),
        "uint16_t": (0, 2**16 - 1), "int16_t": (-(2**15), 2**15 - 1),
        "uint32_t": (0, 2**32 - 1), "int32_t": (-(2**31), 2**31 - 1),
        "uint64_t": (0, 2**64 - 1), "int64_t": (-(2**63), 2**63 - 1),
    }  # fmt: skip
    if field_type == "char":
        alphabet = st.characters(min_codepoint=33, max_codepoint=126)
        return st.text(alphabet, max_size=max(length, 1))
    one: st.SearchStrategy[float]  # integers too (int is accepted where float is)
    if field_type in ints:
        lo, hi = ints[field_type]
        one = st.integers(lo, hi)
    elif field_type == "float":
        one = st.floats(width=32, allow_nan=False)
    else:
        one = st.floats(allow_nan=False)
    return st.lists(one, min_size=length, max_size=length) if length else one


@st.composite
def any_message(draw):
    cls = draw(st.sampled_from(sorted(m2.mavlink_map.values(), key=lambda c: c.id)))
    values = {}
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        length = cls.array_lengths[cls.ordered_fieldnames.index(name)]
        values[name] = draw(_value_strategy(ftype, length))
    return cls.msgname, values


@settings(max_examples=300, derandomize=True)
@given(any_message())
def test_every_message_type_round_trips(case):
    name, values = case
    a, b = codec(system_id=3, component_id=4), codec()
    got = b.receive_data(a.encode(name, **values))
    assert len(got) == 1
    assert fields_equal(build_message(name, **values), got[0])
    assert b.stats.dropped_frames == 0


def _extreme_values(cls: Any) -> dict[str, FieldValue]:
    highs = {"uint8_t": 255, "int8_t": -128, "uint16_t": 65535, "int16_t": -32768,
             "uint32_t": 2**32 - 1, "int32_t": -(2**31), "uint64_t": 2**64 - 1,
             "int64_t": -(2**63), "float": -1.5, "double": 1e300}  # fmt: skip
    values: dict[str, FieldValue] = {}
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        length = cls.array_lengths[cls.ordered_fieldnames.index(name)]
        if ftype == "char":
            values[name] = "Z" * max(length, 1)
        else:
            values[name] = [highs[ftype]] * length if length else highs[ftype]
    return values


def test_every_message_class_round_trips_with_extreme_values():
    a, b = codec(system_id=3, component_id=4), codec()
    classes = sorted(m2.mavlink_map.values(), key=lambda c: c.id)
    for cls in classes:
        values = _extreme_values(cls)
        got = b.receive_data(a.encode(cls.msgname, **values))
        assert len(got) == 1, cls.msgname
        assert fields_equal(build_message(cls.msgname, **values), got[0]), cls.msgname
    assert b.stats.messages == len(classes) > 300


# -- framing ------------------------------------------------------------------------------


def test_byte_at_a_time_matches_whole_buffer():
    data, frames = mixed_stream()
    whole, single = codec(), codec()
    got_whole = whole.receive_data(data)
    got_single = [m for i in range(len(data)) for m in single.receive_data(data[i : i + 1])]
    assert [bytes(m.get_msgbuf()) for m in got_whole] == frames
    assert [bytes(m.get_msgbuf()) for m in got_single] == frames
    assert whole.stats == single.stats
    assert whole.buffered == single.buffered == 0


@settings(max_examples=100, derandomize=True)
@given(st.lists(st.integers(1, 400), min_size=1, max_size=60))
def test_any_split_gives_the_same_messages(cuts):
    data, frames = mixed_stream()
    c = codec()
    got, i, k = [], 0, 0
    while i < len(data):
        step = cuts[k % len(cuts)]
        got.extend(c.receive_data(data[i : i + step]))
        i += step
        k += 1
    assert [bytes(m.get_msgbuf()) for m in got] == frames


def test_mavlink1_from_another_system():
    msg = build_message("ATTITUDE", time_boot_ms=1, roll=0.5, pitch=0.25, yaw=-1.0,
                        rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0)  # fmt: skip
    frame = mavlink1_frame(msg, system=42, component=1, seq=9)
    assert frame[0] == 0xFE
    (got,) = codec().receive_data(frame)
    assert got.get_type() == "ATTITUDE"
    assert (got.get_srcSystem(), got.get_srcComponent(), got.get_seq()) == (42, 1, 9)
    assert got.roll == 0.5


def test_garbage_is_counted_exactly():
    c = codec()
    frame = codec().send(sample_messages()[0])
    got = c.receive_data(b"\x00\x01\x02garbage!" + frame + b"\xaa" * 5)
    assert len(got) == 1
    assert c.stats.garbage_bytes == 11 + 5
    assert c.last_error is not None
    assert c.last_error.reason is DropReason.GARBAGE


def test_datagram_does_not_carry_a_partial_frame_over():
    c = codec()
    src = codec()
    f1, f2, f3 = (src.send(m) for m in sample_messages()[:3])
    first = c.receive_datagram(f1 + f2[:7])
    second = c.receive_datagram(f3)
    assert [m.get_type() for m in first + second] == ["HEARTBEAT", "ATTITUDE"]
    assert c.stats.truncated == 1
    assert c.buffered == 0


def test_stream_keeps_a_partial_frame_until_the_rest_arrives():
    c = codec()
    frame = codec().send(sample_messages()[3])
    assert c.receive_data(frame[:5]) == []
    assert c.buffered == 5
    assert len(c.receive_data(frame[5:])) == 1
    c.receive_data(frame[:9])
    c.reset()
    assert c.buffered == 0


def test_bad_crc_unknown_id_and_flags_are_counted():
    src = codec()
    good = src.send(sample_messages()[2])
    bad_crc = bytearray(src.send(sample_messages()[2]))
    bad_crc[-1] ^= 0xFF
    unknown = bytearray(src.send(sample_messages()[2]))
    unknown[7:10] = (0xFF, 0xFF, 0x00)  # msgid 65535: not in the dialect
    flags = bytearray(src.send(sample_messages()[2]))
    flags[2] = 0x02  # an incompat flag nobody defines
    c = codec()
    got = c.receive_data(bytes(bad_crc) + bytes(unknown) + bytes(flags) + good)
    assert len(got) == 1
    assert (c.stats.bad_crc, c.stats.unknown_id, c.stats.malformed) == (1, 1, 1)
    assert c.stats.dropped_frames == 3


def test_receive_frame_fast_path_and_fallback():
    c = codec()
    frames = [codec().send(m) for m in sample_messages()]
    got = [c.receive_frame(f) for f in frames]
    assert [None if m is None else m.get_type() for m in got] == [
        m.get_type() for m in sample_messages()
    ]
    assert c.receive_frame(frames[0][:-1]) is None  # not a whole frame: via the datagram path
    assert c.stats.truncated == 1
    assert c.receive_frame(b"\x01" + frames[1]) is not None  # leading junk, then a frame
    assert c.stats.garbage_bytes == 1


def test_sequence_gaps_estimate_loss():
    a, b = codec(system_id=1, component_id=1), codec()
    hb = sample_messages()[0]
    frames = [a.send(hb) for _ in range(20)]
    for i, f in enumerate(frames):
        if i not in (3, 4, 10):
            b.receive_datagram(f)
    assert b.stats.lost == 3


# -- fuzzing ------------------------------------------------------------------------------


def _grew(before: RxStats, after: RxStats) -> bool:
    return all(
        getattr(after, f.name) >= getattr(before, f.name) for f in dataclasses.fields(RxStats)
    )


@settings(max_examples=300, derandomize=True)
@given(st.lists(st.binary(max_size=600), max_size=8), st.booleans())
def test_random_bytes_never_raise_and_counters_only_grow(chunks, as_datagrams):
    c = codec()
    signed = codec(signing_key=KEY, timestamp_source=Clock())
    for target in (c, signed):
        before = target.stats.snapshot()
        for chunk in chunks:
            if as_datagrams:
                target.receive_datagram(chunk)
            else:
                target.receive_data(chunk)
            after = target.stats.snapshot()
            assert _grew(before, after)
            before = after
        assert target.stats.bytes_in == sum(map(len, chunks))
        assert target.buffered <= 280


@settings(max_examples=300, derandomize=True)
@given(
    st.lists(
        st.tuples(st.integers(0, 10**6), st.sampled_from(["flip", "drop", "insert", "dup"]),
                  st.integers(0, 255)),
        min_size=1, max_size=6,
    ),
    st.integers(1, 64),
)  # fmt: skip
def test_corrupted_frames_never_raise(edits, chunk):
    data, frames = mixed_stream()
    buf = bytearray(data)
    first_edit = len(buf)
    for pos, kind, value in edits:
        i = pos % len(buf)
        first_edit = min(first_edit, i)
        if kind == "flip":
            buf[i] ^= 1 << (value % 8)
        elif kind == "drop":
            del buf[i]
        elif kind == "insert":
            buf.insert(i, value)
        else:
            buf[i:i] = buf[i : i + value % 40]
    c = codec()
    signed = codec(signing_key=KEY, timestamp_source=Clock())
    got = []
    for i in range(0, len(buf), chunk):
        piece = bytes(buf[i : i + chunk])
        got.extend(c.receive_data(piece))
        signed.receive_data(piece)
    # every frame that ends before the first edit arrives intact and in order
    intact, end = [], 0
    for f in frames:
        end += len(f)
        if end > first_edit:
            break
        intact.append(f)
    assert [bytes(m.get_msgbuf()) for m in got[: len(intact)]] == intact


@settings(max_examples=200, derandomize=True)
@given(st.data())
def test_a_single_bit_error_loses_exactly_that_frame(data):
    _, frames = mixed_stream()
    k = data.draw(st.integers(0, len(frames) - 1))
    frame = bytearray(frames[k])
    framing = {0, 1, 2} if frame[0] == 0xFD else {0, 1}  # start byte, length, flags
    pos = data.draw(st.integers(0, len(frame) - 1).filter(lambda p: p not in framing))
    frame[pos] ^= 1 << data.draw(st.integers(0, 7))
    c = codec()
    got = c.receive_data(b"".join(frames[:k]) + bytes(frame) + b"".join(frames[k + 1 :]))
    assert [bytes(m.get_msgbuf()) for m in got] == frames[:k] + frames[k + 1 :]
    assert c.stats.dropped_frames == 1
    assert c.stats.bad_crc + c.stats.unknown_id == 1


# -- signing ------------------------------------------------------------------------------


@settings(max_examples=200, derandomize=True)
@given(st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 7)), min_size=1, max_size=4))
def test_corrupted_signed_frames_are_never_delivered_as_signed(flips):
    clock = Clock()
    a = codec(system_id=1, component_id=1, signing_key=KEY, timestamp_source=clock)
    b = codec(signing_key=KEY, timestamp_source=clock)
    frames = [a.send(m) for m in sample_messages()]
    buf = bytearray(b"".join(frames))
    for pos, bit in flips:
        buf[pos % len(buf)] ^= 1 << bit  # anywhere, the signature block included
    got = b.receive_data(bytes(buf))
    sent = set(frames)
    for msg in got:
        if msg.get_signed():
            assert bytes(msg.get_msgbuf()) in sent
        else:  # only what the unsigned policy admits
            assert msg.get_type() in {"HEARTBEAT", "RADIO_STATUS"}


def signed_pair(**b_kw) -> tuple[MavlinkCodec, MavlinkCodec, Clock]:
    clock = Clock()
    a = codec(system_id=1, component_id=1, signing_key=KEY, timestamp_source=clock)
    b_kw.setdefault("signing_key", KEY)
    b = codec(timestamp_source=clock, **b_kw)
    return a, b, clock


def command() -> MavMessage:
    return sample_messages()[6]  # COMMAND_LONG


def heartbeat() -> MavMessage:
    return sample_messages()[0]


def test_signed_messages_are_accepted():
    a, b, clock = signed_pair()
    frames = []
    for _ in range(5):
        clock.t += 100
        frames.append(a.send(command()))
    assert all(f[2] & 1 for f in frames)
    assert all(len(f) == frame_length(f) for f in frames)
    got = b.receive_data(b"".join(frames))
    assert len(got) == 5
    assert all(m.get_signed() for m in got)
    assert b.stats.bad_signature == b.stats.unsigned_rejected == 0


def test_wrong_key_is_rejected_but_heartbeat_passes():
    a, b, _ = signed_pair(signing_key=OTHER_KEY)
    assert b.receive_data(a.send(command())) == []
    assert b.stats.bad_signature == 1
    assert isinstance(b.last_error, RemoteProtocolError)
    assert b.last_error.reason is DropReason.BAD_SIGNATURE
    (hb,) = b.receive_data(a.send(heartbeat()))
    assert not hb.get_signed()
    assert b.stats.unsigned_accepted == 1


def test_unsigned_commands_rejected_heartbeat_and_radio_status_pass():
    plain = codec(system_id=1, component_id=1)
    _, b, _ = signed_pair()
    radio = build_message("RADIO_STATUS", rssi=200, remrssi=190, txbuf=90, noise=40,
                          remnoise=42, rxerrors=0, fixed=0)  # fmt: skip
    assert b.receive_data(plain.send(command())) == []
    assert b.stats.unsigned_rejected == 1
    got = b.receive_data(plain.send(heartbeat()) + plain.send(radio))
    assert [m.get_type() for m in got] == ["HEARTBEAT", "RADIO_STATUS"]
    # MAVLink 1 frames cannot be signed: the same policy applies
    assert b.receive_data(mavlink1_frame(command(), system=9, component=1)) == []
    assert b.stats.unsigned_rejected == 2


def test_custom_unsigned_policy_sees_the_frame_header():
    seen: list[UnsignedFrame] = []

    def policy(frame: UnsignedFrame) -> bool:
        seen.append(frame)
        return frame.src_system == 1

    plain = codec(system_id=1, component_id=5)
    _, b, _ = signed_pair(accept_unsigned=policy)
    assert len(b.receive_data(plain.send(command()))) == 1
    assert seen == [UnsignedFrame(76, "COMMAND_LONG", 1, 5, had_signature=False)]
    other = codec(system_id=2, component_id=5)
    assert b.receive_data(other.send(command())) == []


def test_policy_exception_is_a_local_bug_and_propagates():
    def policy(frame: UnsignedFrame) -> bool:
        raise ZeroDivisionError

    plain = codec(system_id=1, component_id=1)
    _, b, _ = signed_pair(accept_unsigned=policy)
    with pytest.raises(ZeroDivisionError):
        b.receive_data(plain.send(command()))
    a2, b2, _ = signed_pair()
    assert len(b2.receive_data(a2.send(command()))) == 1  # other codecs unaffected


def test_replayed_frame_is_rejected():
    a, b, _ = signed_pair()
    frame = a.send(command())
    assert len(b.receive_data(frame)) == 1
    assert b.receive_data(frame) == []
    assert b.stats.bad_signature == 1


def _signature_timestamp(frame: bytes) -> int:
    lo, hi = struct.unpack("<IH", frame[-12:-6])
    stamp: int = lo | hi << 32
    return stamp


def test_forged_future_timestamp_does_not_lock_out_the_sender():
    a, b, clock = signed_pair()
    frame = bytearray(a.send(command()))
    frame[-12:-6] = struct.pack("<IH", 0xFFFFFFFF, 0xFFFF)  # the far future, bad signature
    assert b.receive_data(bytes(frame)) == []
    assert b.stats.bad_signature == 1
    clock.t += 10
    assert len(b.receive_data(a.send(command()))) == 1


def test_signing_timestamps_follow_the_injected_clock_and_stay_monotonic():
    clock = Clock()
    a = codec(system_id=1, component_id=1, signing_key=KEY, timestamp_source=clock,
              signing_link_id=7)  # fmt: skip
    f1 = a.send(heartbeat())
    assert _signature_timestamp(f1) == T0
    assert f1[-13] == 7  # link id
    clock.t = T0 + 500
    assert _signature_timestamp(a.send(heartbeat())) == T0 + 500
    clock.t = T0  # the source steps back: timestamps do not
    assert _signature_timestamp(a.send(heartbeat())) == T0 + 501


def test_bad_timestamp_source_value_is_local():
    a = codec(signing_key=KEY, timestamp_source=lambda: -1)
    with pytest.raises(LocalProtocolError, match="timestamp_source"):
        a.send(heartbeat())


def test_unsigned_codec_accepts_signed_frames():
    a, _, _ = signed_pair()
    (got,) = codec().receive_data(a.send(command()))
    assert got.get_type() == "COMMAND_LONG"


def test_signing_timestamp_from_unix():
    assert signing_timestamp_from_unix(1_420_070_400.0) == 0
    assert signing_timestamp_from_unix(1_420_070_401.0) == 100_000
    with pytest.raises(LocalProtocolError):
        signing_timestamp_from_unix(0.0)


# -- connection pair ----------------------------------------------------------------------


def test_connection_pair_both_ways_with_corruption_and_chunks():
    flips = {"n": 0}

    def wire(data: bytes) -> bytes:
        flips["n"] += 1
        if flips["n"] == 2:  # corrupt the second transmission
            return data[:-1] + bytes([data[-1] ^ 0x01])
        return data

    a, b = codec(system_id=1, component_id=1), codec(system_id=2, component_id=1)
    pair = ConnectionPair(a=a, b=b, wire=wire, chunk=1)
    assert len(pair.a_to_b(heartbeat())) == 1
    assert pair.b_to_a(heartbeat()) == []
    assert a.stats.bad_crc == 1
    assert pair.b_to_a(command())[0].get_srcSystem() == 2
    with pytest.raises(LocalProtocolError):
        ConnectionPair(a=a, b=b, chunk=0)


# -- real tlogs ---------------------------------------------------------------------------


def tlog_frames(path: Path) -> list[bytes]:
    """Strip the 8-byte timestamps: every record of these files is well formed."""
    data = path.read_bytes()
    frames, p = [], 0
    while len(data) - p >= 8 + 3:
        length = frame_length(data[p + 8 : p + 11])
        assert length is not None
        if p + 8 + length > len(data):
            break  # the truncated last record of the 2015 file
        frames.append(data[p + 8 : p + 8 + length])
        p += 8 + length
    return frames


# file: (messages, bad_crc, unknown_id, msgids of the bad-CRC frames)
TLOG_EXPECTED = {
    "ardupilot_copter_real_flight_2015.tlog": (75_477, 1314, 0, {142}),
    "ardupilot_copter_sitl_guided_setpoints.tlog": (38_012, 0, 0, set()),
    "px4_quad_bench_v1_to_v2.tlog": (2_115, 0, 1, set()),
    "ardusub_rov_2023.tlog": (35_912, 4, 0, {259, 260, 262, 269}),
    "ardupilot_copter_sitl_mixed_v1_v2.tlog": (7_120, 0, 0, set()),
}


def _msgid(frame: bytes) -> int:
    return frame[5] if frame[0] == 0xFE else frame[7] | frame[8] << 8 | frame[9] << 16


@pytest.mark.parametrize("name", sorted(TLOG_EXPECTED))
def test_real_tlog_counts(name):
    path = TLOGS / name
    if not path.exists():
        pytest.skip(f"{path} not available")
    messages, bad_crc, unknown, bad_ids = TLOG_EXPECTED[name]
    frames = tlog_frames(path)
    c = codec()
    got_ids = set()
    for f in frames:
        if c.receive_frame(f) is None:
            assert c.last_error is not None  # every dropped frame leaves its reason there
            if c.last_error.reason is DropReason.BAD_CRC:
                got_ids.add(_msgid(f))
    s = c.stats
    assert (s.messages, s.bad_crc, s.unknown_id) == (messages, bad_crc, unknown)
    assert s.garbage_bytes == s.malformed == s.truncated == 0
    assert got_ids == bad_ids
    # The same frames as one stream, as a serial port would deliver them.
    if name != "ardupilot_copter_real_flight_2015.tlog":  # the biggest: once is enough
        stream = codec()
        stream.receive_data(b"".join(frames))
        assert stream.stats.messages == messages
        assert stream.stats.bad_crc == bad_crc


def test_px4_tlog_differs_from_pymavlink_by_one_frame_exactly():
    """pymavlink: 2,115 messages + 1 BAD_DATA "Bad prefix"; here 2,115 + 1 unknown id.

    The file has 2,116 well-formed records. One is PROTOCOL_VERSION (msgid 300), which this
    dialect lacks: pymavlink returns it as UNKNOWN_300 (and counts it among its 2,115), the
    codec counts it as unknown_id. Right after it comes an 11-byte MAVLink 1 COMMAND_ACK;
    pymavlink's tlog reader asks for 12 bytes after a v2 frame, takes the first byte of the
    next timestamp with it, and loses the following AUTOPILOT_VERSION frame in a misaligned
    read (its BAD_DATA). The codec gets that AUTOPILOT_VERSION.
    """
    path = TLOGS / "px4_quad_bench_v1_to_v2.tlog"
    if not path.exists():
        pytest.skip(f"{path} not available")
    frames = tlog_frames(path)
    assert len(frames) == 2_116
    c = codec()
    types = [m.get_type() for f in frames if (m := c.receive_frame(f)) is not None]
    assert types.count("AUTOPILOT_VERSION") >= 1
    i = next(k for k, f in enumerate(frames) if f[0] == 0xFD and _msgid(f) == 300)
    assert frames[i + 1][0] == 0xFE
    assert len(frames[i + 1]) == 11


def test_pymavlink_uses_the_fast_crc() -> None:
    """fastcrc is a dependency so that pymavlink's CRC is native, not pure Python."""
    from pymavlink.dialects.v20 import ardupilotmega

    assert ardupilotmega.x25crc is ardupilotmega._x25crc_fast
    # and it computes CRC-16/MCRF4XX: the standard check value of "123456789"
    assert ardupilotmega.x25crc(b"123456789").crc == 0x6F91
    from companion.link.codec import crc16

    assert crc16(b"123456789") == 0x6F91


# -- resynchronisation after a false start byte -------------------------------------------


def _noise(rng: random.Random, start: int) -> bytes:
    """A burst of line noise holding one stray start byte (and no other)."""
    pre = bytes(rng.choice([b for b in range(256) if b not in (0xFD, 0xFE)]) for _ in range(3))
    post = bytes(rng.choice([b for b in range(256) if b not in (0xFD, 0xFE)]) for _ in range(6))
    return pre + bytes([start]) + post


@settings(max_examples=60, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.sampled_from([0xFD, 0xFE]), st.integers(1, 64))
def test_a_stray_start_byte_in_noise_loses_no_real_frame(seed, start, chunk):
    """The MAVLink C library skips the length a false header claims (up to 280 bytes of the
    real frames behind it); this codec resyncs one byte after the false start."""
    rng = random.Random(seed)
    _, frames = mixed_stream()
    frames = frames * 3
    data = b"".join(_noise(rng, start) + f for f in frames)
    c = codec()
    got = []
    for k in range(0, len(data), chunk):
        got.extend(c.receive_data(data[k : k + chunk]))
    got.extend(c.receive_data(_noise(rng, 0x00)[:1] * 300))  # the last false start's tail
    assert [bytes(m.get_msgbuf()) for m in got] == frames
    # each false start is one dropped frame at most; the noise is garbage, nothing else
    assert c.stats.dropped_frames <= len(frames)


def test_a_datagram_with_a_false_start_keeps_its_real_frames():
    _, frames = mixed_stream()
    c = codec()
    # a stray 0xFD claiming a 255-byte payload, then real frames: the claim runs past the
    # datagram's end, so it is a truncated frame, and scanning resumes right after it
    got = c.receive_datagram(b"\xfd\xff\x00" + b"".join(frames[:4]))
    assert [bytes(m.get_msgbuf()) for m in got] == frames[:4]
    assert c.stats.truncated == 1
    assert c.stats.dropped_frames == 1
    # a datagram that really ends in a cut frame still counts it, once
    got = c.receive_datagram(frames[0] + frames[1][:-3])
    assert [bytes(m.get_msgbuf()) for m in got] == frames[:1]
    assert c.stats.truncated == 2
    assert c.stats.dropped_frames == 2


def test_a_false_start_does_not_hold_up_a_complete_frame_behind_it():
    """In lockstep nothing more arrives until we answer: the real frame behind a false
    header must come out now, not when 255 more bytes have arrived."""
    _, frames = mixed_stream()
    c = codec()
    got = c.receive_data(b"\x11\xfd\xff\x00\x22" + frames[0])
    assert [bytes(m.get_msgbuf()) for m in got] == frames[:1]
    assert c.buffered == 0
    # a real partial frame still waits for its rest
    got = c.receive_data(frames[1][:-4])
    assert got == []
    assert c.buffered == len(frames[1]) - 4
    got = c.receive_data(frames[1][-4:])
    assert [bytes(m.get_msgbuf()) for m in got] == frames[1:2]
