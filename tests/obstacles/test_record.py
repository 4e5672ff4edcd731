"""The obstacle record: what the planner used, as standard messages in the tlog, read back."""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.io.tlog import iter_tlog
from companion.link.codec import MavlinkCodec, MavMessage, build_message, dialect
from companion.link.framing import FrameEncoder
from companion.obstacles.feed_record import (
    DATA_BYTES_PER_FRAME,
    FEED_DATA,
    FEED_MARK,
    TUNNEL_PROTOTYPE,
    FeedProblem,
    FeedRecorder,
    FeedRecordReader,
    is_feed_record,
)
from companion.obstacles.record import ObstacleRecorder, ObstacleRecordReader
from companion.obstacles.schema import MAX_PAYLOAD_BYTES, decode_payload
from companion.planner.types import ObstacleSet


def oset(ids: list[str], xs: list[float] | None = None) -> ObstacleSet:
    n = len(ids)
    c = np.zeros((n, 3))
    c[:, 0] = xs if xs is not None else np.arange(n) * 3.0
    c[:, 2] = -5.0
    v = np.zeros((n, 3))
    v[:, 1] = 1.5
    return ObstacleSet(tuple(ids), c, v, np.full(n, 0.75), np.arange(n, dtype=np.float64) * 0.5)


def over_the_wire(msgs: list[MavMessage]) -> list[MavMessage]:
    """Pack with one codec, parse with another: what a tlog reader would get."""
    tx = MavlinkCodec(system_id=1, component_id=155)
    rx = MavlinkCodec(system_id=255, component_id=190)
    out: list[MavMessage] = []
    for m in msgs:
        out.extend(rx.receive_data(tx.send(m)))
    return out


def test_snapshot_round_trips_through_the_wire() -> None:
    rec = ObstacleRecorder(5.0)
    s = oset(["tree-1", "bird", "pole 7"])
    msgs = rec.maybe_record(s, 12_340)
    kinds = [m.get_type() for m in msgs]
    assert kinds.count("NAMED_VALUE_INT") == 1
    assert kinds.count("STATUSTEXT") == 3  # each id announced once
    assert kinds.count("DEBUG_VECT") == 9
    reader = ObstacleRecordReader()
    snaps = reader.feed_all(over_the_wire(msgs))
    assert len(snaps) == 1
    got = snaps[0]
    assert got.time_boot_ms == 12_340
    assert got.obstacles.ids == s.ids
    for a, b in (
        (got.obstacles.center_ned_m, s.center_ned_m),
        (got.obstacles.velocity_ned_mps, s.velocity_ned_mps),
        (got.obstacles.radius_m, s.radius_m),
        (got.obstacles.half_height_m, s.half_height_m),
    ):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    assert reader.incomplete == 0


@given(
    st.lists(
        st.tuples(
            st.lists(st.sampled_from([f"o{i}" for i in range(12)]), unique=True, max_size=12),
            st.floats(-1e6, 1e6, allow_nan=False),
            st.integers(0, 2**32 - 1),
        ),
        min_size=1,
        max_size=5,
    )
)
def test_frames_are_the_messages_encoded_byte_for_byte(snapshots) -> None:
    """The daemon's path (frames packed directly) writes exactly what encoding the
    recorder's messages writes: same bytes, same sequence numbers, same indices."""
    by_msgs, by_frames = ObstacleRecorder(5.0), ObstacleRecorder(5.0)
    enc_a = FrameEncoder(system_id=1, component_id=155)
    enc_b = FrameEncoder(system_id=1, component_id=155)
    for ids, x, t_ms in snapshots:
        s = oset(ids, [x + i for i in range(len(ids))])
        expected = [enc_a.encode(m) for m in by_msgs.encode(s, t_ms)]
        assert by_frames.frames(s, t_ms, enc_b) == expected
    # and the decision is the same as maybe_record's
    a, b = ObstacleRecorder(2.0), ObstacleRecorder(2.0)
    for ids, x, t_ms in snapshots:
        s = oset(ids, [x] * len(ids))
        assert bool(a.maybe_record(s, t_ms)) == bool(b.maybe_record_frames(s, t_ms, enc_b))


def test_rate_limit_and_id_changes() -> None:
    rec = ObstacleRecorder(2.0)  # at most every 0.5 s while the ids stay the same
    a = oset(["a", "b"])
    assert rec.maybe_record(a, 0)
    assert rec.maybe_record(a, 20) == []  # the same object: nothing new
    moved = oset(["a", "b"], [1.0, 2.0])
    assert rec.maybe_record(moved, 100) == []  # moved, but too soon
    assert rec.maybe_record(oset(["a", "b"], [1.5, 2.5]), 600)  # period passed
    grown = oset(["a", "b", "c"])
    msgs = rec.maybe_record(grown, 620)  # a new id: at once
    assert msgs
    # only the new id is announced; the known ones keep their index
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
    assert texts == ["FPID obstacle 2: c"]
    # known ids coming and going (a range sensor's sectors) wait for the period
    assert rec.maybe_record(oset(["a", "c"]), 640) == []
    assert rec.maybe_record(oset(["b"]), 700) == []
    assert rec.maybe_record(oset(["b"]), 1200)
    # the vehicle's clock went back (a reboot): that counts as time passed
    assert rec.maybe_record(oset(["b"], [7.0]), 300)
    assert rec.snapshots == 5


def test_zero_rate_records_nothing_and_bad_rates_are_refused() -> None:
    assert ObstacleRecorder(0.0).maybe_record(oset(["a"]), 0) == []
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="rate"):
            ObstacleRecorder(bad)


def test_empty_set_is_a_snapshot_of_nothing() -> None:
    rec = ObstacleRecorder(5.0)
    snaps = ObstacleRecordReader().feed_all(over_the_wire(rec.maybe_record(oset([]), 5)))
    assert len(snaps) == 1
    assert snaps[0].obstacles.count == 0


def test_incomplete_snapshots_are_counted_not_guessed() -> None:
    rec = ObstacleRecorder(5.0)
    first = over_the_wire(rec.maybe_record(oset(["a", "b"]), 0))
    second = over_the_wire(rec.maybe_record(oset(["a", "b"], [9.0, 8.0]), 1000))
    reader = ObstacleRecordReader()
    # the first snapshot loses its last vector (a lost frame), the second is whole
    snaps = reader.feed_all([*first[:-1], *second])
    assert reader.incomplete == 1
    assert [s.time_boot_ms for s in snaps] == [1000]
    np.testing.assert_allclose(snaps[0].obstacles.center_ned_m[:, 0], [9.0, 8.0])
    # and a log cut in the middle of one
    reader2 = ObstacleRecordReader()
    assert reader2.feed_all(second[:4]) == []
    assert reader2.incomplete == 1


def test_other_traffic_in_between_is_ignored() -> None:
    rec = ObstacleRecorder(5.0)
    msgs = over_the_wire(rec.maybe_record(oset(["a"]), 40))
    noise = over_the_wire(
        [
            build_message("NAMED_VALUE_FLOAT", time_boot_ms=40, name="FPID_KA", value=1.0),
            build_message("DEBUG_VECT", name="OTHER", time_usec=40_000, x=1.0, y=2.0, z=3.0),
            build_message("NAMED_VALUE_INT", time_boot_ms=40, name="SOMETHING", value=3),
        ]
    )
    snaps = ObstacleRecordReader().feed_all([msgs[0], *noise, *msgs[1:]])
    assert len(snaps) == 1
    assert snaps[0].obstacles.ids == ("a",)


@given(
    st.lists(
        st.tuples(
            st.floats(-1e4, 1e4, allow_nan=False, allow_subnormal=False),
            st.floats(0.01, 100.0),
        ),
        max_size=30,
    )
)
def test_any_set_round_trips_within_float32(rows: list[tuple[float, float]]) -> None:
    ids = [f"id-{i}" for i in range(len(rows))]
    s = oset(ids, [x for x, _ in rows])
    s.radius_m.flags.writeable = True
    s.radius_m[:] = [r for _, r in rows]
    snaps = ObstacleRecordReader().feed_all(over_the_wire(ObstacleRecorder(1.0).encode(s, 7)))
    assert len(snaps) == 1
    np.testing.assert_allclose(
        snaps[0].obstacles.center_ned_m, s.center_ned_m, rtol=1e-6, atol=1e-6
    )
    np.testing.assert_allclose(snaps[0].obstacles.radius_m, s.radius_m, rtol=1e-6)


def test_the_daemon_records_the_obstacles_it_used(crossing_flight) -> None:
    """The recorded flight's tlog holds snapshots: from component 155, never on the link."""
    reader = ObstacleRecordReader()
    rx = MavlinkCodec(system_id=254, component_id=1)
    sources = set()
    for rec in iter_tlog(crossing_flight / "flight.tlog"):
        m = rx.receive_frame(rec.frame)
        if m is None:
            continue
        if m.get_type() in ("DEBUG_VECT", "NAMED_VALUE_INT"):
            sources.add((m.get_srcComponent(), rec.link))
        reader.feed(m)
    reader.finish()
    assert sources == {(155, 3)}  # the recorder's component, written as "sent" (link 3)
    assert len(reader.snapshots) > 10
    assert reader.incomplete == 0
    # the crossing scenario's movers arrive over MAVLink: a mover seen in two snapshots
    # a second or more apart has moved
    ids_seen = {i for s in reader.snapshots for i in s.obstacles.ids}
    assert ids_seen
    first: dict[str, tuple[int, np.ndarray]] = {}
    moved = 0
    for s in reader.snapshots:
        for i, oid in enumerate(s.obstacles.ids):
            c = s.obstacles.center_ned_m[i]
            if oid not in first:
                first[oid] = (s.time_boot_ms, c.copy())
            elif s.time_boot_ms - first[oid][0] >= 1000 and np.linalg.norm(c - first[oid][1]) > 1.0:
                moved += 1
    assert moved > 0
    times = [s.time_boot_ms for s in reader.snapshots]
    assert times == sorted(times)


def test_the_tlog_names_the_mission_first(crossing_flight) -> None:
    """A report or replay can find the scenario flown from the tlog alone."""
    rx = MavlinkCodec(system_id=254, component_id=1)
    first = next(iter_tlog(crossing_flight / "flight.tlog"))
    m = rx.receive_frame(first.frame)
    assert m is not None
    assert m.get_type() == "STATUSTEXT"
    assert m.get_srcComponent() == 155
    assert m.text == "FPID mission: crossing"


# ---------------------------------------------------------------- the MQTT feed record


def feed_frames(raws: list[bytes], now_s: float = 12.5, taken_in: int = 7) -> list[bytes]:
    """Each payload's marker and then its data, framed as the daemon frames them."""
    enc = FrameEncoder(system_id=1, component_id=155)
    rec = FeedRecorder()
    out: list[bytes] = []
    for raw in raws:
        n, mark, keep = rec.mark(len(raw), now_s, taken_in)
        out.append(enc.frame(TUNNEL_PROTOTYPE, mark))
        if keep:
            out.extend(enc.frame(TUNNEL_PROTOTYPE, p) for p in rec.data(n, raw))
    return out


def read_feeds(frames: list[bytes]) -> FeedRecordReader:
    rx = MavlinkCodec(system_id=255, component_id=190)
    reader = FeedRecordReader()
    for i, f in enumerate(frames):
        m = rx.receive_frame(f)
        if m is not None:
            assert is_feed_record(m)
            reader.feed(m, i, i * 1000)
    return reader


def test_feed_record_round_trips_exactly() -> None:
    payload = b'{"schema":"fpid-apfm/obstacles","obstacles":[]}' * 40 + b"\x00\x00"
    raws = [payload, b"", b"\x00" * 1000, bytes(range(256)) * 3]
    frames = feed_frames(raws, now_s=1234.000123456789, taken_in=2**40 + 3)
    # standard MAVLink 2 TUNNEL frames: pymavlink's own parser takes every one
    mav = dialect.MAVLink(None)
    mav.robust_parsing = True
    msgs = [mav.parse_char(f) for f in frames]
    assert all(m is not None and m.get_type() == "TUNNEL" for m in msgs)
    assert {m.payload_type for m in msgs} == {FEED_MARK, FEED_DATA}
    assert all(m.payload_type > 32767 for m in msgs)  # the local range of common.xml
    reader = read_feeds(frames)
    assert reader.problems == {}
    feeds = list(reader.feeds.values())
    assert [f.payload() for f in feeds] == raws
    assert [f.number for f in feeds] == [0, 1, 2, 3]
    assert all(f.now_s == 1234.000123456789 for f in feeds)  # the daemon's clock, exact
    assert all(f.taken_in == 2**40 + 3 for f in feeds)
    assert feeds[0].record == 0
    # data frames are full but the last; the JSON compresses
    assert len(frames) - 4 < len(payload) // DATA_BYTES_PER_FRAME


@given(st.lists(st.binary(max_size=3000), min_size=1, max_size=4))
def test_any_payloads_round_trip(raws: list[bytes]) -> None:
    reader = read_feeds(feed_frames(raws))
    assert [f.payload() for f in reader.feeds.values()] == raws
    assert reader.problems == {}


def test_lost_or_corrupted_data_is_reported_never_raised() -> None:
    raw = os.urandom(2000)  # incompressible: 17 data frames a feed
    frames = feed_frames([raw, raw, raw])
    per = len(frames) // 3
    assert per > 10
    f0, f1, f2 = frames[:per], frames[per : 2 * per], frames[2 * per :]
    # feed 0: one data frame lost (as a CRC failure drops it)
    del f0[3]
    # feed 1: a data frame's bytes changed, with a valid CRC (framed again)
    m = MavlinkCodec(system_id=255, component_id=190).receive_frame(f1[2])
    assert m is not None
    data = bytearray(m.payload)
    data[40] ^= 0xFF
    body = struct.pack("<HBBB", FEED_DATA, 0, 0, m.payload_length) + bytes(data)
    f1[2] = FrameEncoder(system_id=1, component_id=155).frame(
        TUNNEL_PROTOTYPE, body.rstrip(b"\x00")
    )
    # feed 2: the log ends in the middle of its data
    reader = read_feeds(f0 + f1 + f2[:-5])
    got = [f.payload() for f in reader.feeds.values()]
    assert got == [FeedProblem.MISSING_DATA, FeedProblem.CORRUPT_DATA, FeedProblem.MISSING_DATA]


def test_oversized_payloads_are_marked_not_kept_and_strays_counted() -> None:
    rec = FeedRecorder()
    n, mark, keep = rec.mark(MAX_PAYLOAD_BYTES + 1, 1.0, 0)
    assert (n, keep) == (0, False)
    enc = FrameEncoder(system_id=1, component_id=155)
    stray = enc.frame(TUNNEL_PROTOTYPE, FeedRecorder().data(9, b"x" * 10)[0])
    bad_version = enc.frame(
        TUNNEL_PROTOTYPE,
        struct.pack("<HBBB", FEED_MARK, 0, 0, 26) + struct.pack("<BBIdQI", 9, 1, 0, 0.0, 0, 0),
    )
    reader = read_feeds([enc.frame(TUNNEL_PROTOTYPE, mark), stray, bad_version])
    assert [f.payload() for f in reader.feeds.values()] == [FeedProblem.NOT_RECORDED]
    assert reader.problems == {FeedProblem.STRAY_DATA: 1, FeedProblem.BAD_MARKER: 1}


def test_the_daemon_records_its_mqtt_feeds_in_the_tlog_only(crossing_mqtt_flight) -> None:
    """Every payload the MQTT subscriber took is in the tlog, whole, from component 155,
    on link 3, and none of it went out on the link (the link's frame count is the tlog's
    sent records from the companion's own component)."""
    rx = MavlinkCodec(system_id=255, component_id=190)
    reader = FeedRecordReader()
    sent_by_link = 0
    tunnels = 0
    for i, r in enumerate(iter_tlog(crossing_mqtt_flight / "flight.tlog")):
        m = rx.receive_frame(r.frame)
        assert m is not None
        src = (m.get_srcSystem(), m.get_srcComponent())
        if m.get_type() == "TUNNEL":
            tunnels += 1
            assert src == (1, 155)
            assert r.link == 3
            reader.feed(m, i, r.timestamp_us)
        elif r.link == 3 and src == (1, 191):
            sent_by_link += 1
    counters = _counters(crossing_mqtt_flight / "companion.log")
    assert counters["link"]["tx_frames"] == sent_by_link
    assert reader.problems == {}
    feeds = list(reader.feeds.values())
    assert len(feeds) == counters["mqtt"]["messages"] > 100
    assert tunnels > len(feeds)
    payloads = [f.payload() for f in feeds]
    assert all(isinstance(p, bytes) for p in payloads)
    decoded = [decode_payload(p) for p in payloads if isinstance(p, bytes)]
    # every one, in order: consecutive from the first the subscriber took (the publisher may
    # have sent one or two before the companion's subscription began: QoS 0, a race of the
    # two processes' start-up, not of the record), and the subscriber saw no gap either
    seqs = [d.seq for d in decoded]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert counters["mqtt"]["seq_gaps"] == 0
    clocks = [f.now_s for f in feeds]
    assert clocks == sorted(clocks)  # the daemon's monotonic clock
    taken = [f.taken_in for f in feeds]
    assert taken == sorted(taken)
    assert 0 < taken[-1] <= counters["service"]["messages_in"]


def _counters(log: Path) -> dict[str, Any]:
    for line in log.read_text().splitlines():
        if "counters: " in line:
            out: dict[str, Any] = json.loads(line.split("counters: ", 1)[1])
            return out
    raise AssertionError(f"no counters line in {log}")


def test_the_record_messages_are_what_build_message_makes():
    """encode builds DEBUG_VECT with the class itself (no checks): the same objects, and so
    the same frames, as build_message gives."""
    obs = ObstacleSet(
        ("tree", "bird"),
        np.array([[1.0, 2.0, -3.0], [4.5, -6.0, -7.25]]),
        np.array([[0.0, 0.0, 0.0], [1.5, -0.5, 0.0]]),
        np.array([0.5, 1.25]),
        np.array([10.0, 0.0]),
    )
    msgs = ObstacleRecorder(10.0).encode(obs, 12_345)
    vects = [m for m in msgs if m.get_type() == "DEBUG_VECT"]
    assert len(vects) == 6
    for m in vects:
        ref = build_message("DEBUG_VECT", name=m.name, time_usec=12_345_000, x=m.x, y=m.y, z=m.z)
        mine = {k: v for k, v in vars(m).items() if k != "_header"}
        assert mine == {k: v for k, v in vars(ref).items() if k != "_header"}
        assert vars(m._header) == vars(ref._header)
        enc = FrameEncoder(system_id=1, component_id=155)
        assert enc.encode(m) == FrameEncoder(system_id=1, component_id=155).encode(ref)
