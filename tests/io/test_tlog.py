"""tlog writer and reader: round trips, pymavlink compatibility, real logs, damaged files."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.io.tlog import (
    LINK_RECEIVED,
    LINK_SENT,
    TlogRecord,
    TlogStats,
    TlogWriter,
    iter_tlog,
)
from companion.link.codec import LocalProtocolError, MavlinkCodec, build_message, dialect


def _tlog_dir() -> Path:
    here = Path(__file__).resolve().parents[1] / "data" / "tlogs"
    if here.is_dir():
        return here
    return Path("/work/shared/data/tlogs")


TLOGS = _tlog_dir()
T0 = 1_700_000_000_000_000  # us, 2023-11-14
# hypothesis tests below reuse tmp_path across examples; each example writes its own file
TMP_OK = [HealthCheck.function_scoped_fixture]
_names = itertools.count()


def frames(n: int = 50) -> list[bytes]:
    """MAVLink 2 (plain and signed) and MAVLink 1 frames of several types and sizes."""
    plain = MavlinkCodec(system_id=1, component_id=1)
    signed = MavlinkCodec(
        system_id=2, component_id=1, signing_key=bytes(32), timestamp_source=lambda: 10**9
    )
    v1 = dialect.MAVLink(None, 3, 1)
    out = []
    for i in range(n):
        msg = [
            build_message("HEARTBEAT", type=2, autopilot=3, base_mode=0, custom_mode=i,
                          system_status=4, mavlink_version=3),
            build_message("STATUSTEXT", severity=6, text=f"record {i}"),
            build_message("LOCAL_POSITION_NED", time_boot_ms=i, x=i * 0.5, y=1.0, z=-2.0,
                          vx=0.0, vy=0.0, vz=0.0),
        ][i % 3]  # fmt: skip
        kind = i % 4
        if kind == 0:
            out.append(signed.send(msg))
        elif kind == 1:
            out.append(msg.pack(v1, force_mavlink1=True))
        else:
            out.append(plain.send(msg))
    return out


def write_tlog(path: Path, recs: list[tuple[int, bytes]]) -> None:
    with TlogWriter(path=path) as w:
        for ts, frame in recs:
            w.write(ts, frame)


def sample_records(n: int = 50) -> list[tuple[int, bytes]]:
    return [(T0 + i * 20_000, f) for i, f in enumerate(frames(n))]


def read_all(path: Path) -> tuple[list[TlogRecord], TlogStats]:
    stats = TlogStats()
    return list(iter_tlog(path, stats=stats)), stats


# -- writer + reader ----------------------------------------------------------------------


def test_write_then_read_back(tmp_path):
    recs = sample_records()
    path = tmp_path / "flight.tlog"
    write_tlog(path, recs)
    got, stats = read_all(path)
    assert [(r.timestamp_us, r.frame) for r in got] == recs
    assert stats == TlogStats(records=len(recs))
    assert path.stat().st_size == sum(8 + len(f) for _, f in recs)


def test_empty_file_has_no_records(tmp_path):
    path = tmp_path / "empty.tlog"
    path.write_bytes(b"")
    assert read_all(path) == ([], TlogStats())


@pytest.fixture
def mavutil_v2(monkeypatch):
    """pymavlink's mavutil on the v2 ardupilotmega dialect, restored afterwards."""
    from pymavlink import mavutil

    saved = (mavutil.mavlink, mavutil.current_dialect)
    monkeypatch.setenv("MAVLINK20", "1")
    yield mavutil
    mavutil.mavlink, mavutil.current_dialect = saved


def test_pymavlink_reads_what_the_writer_wrote(tmp_path, mavutil_v2):
    recs = sample_records()
    path = tmp_path / "flight.tlog"
    write_tlog(path, recs)
    codec = MavlinkCodec(system_id=9, component_id=9)
    decoded = [codec.receive_frame(f) for _, f in recs]
    ours = [m for m in decoded if m is not None]
    assert len(ours) == len(decoded)  # every frame decoded
    conn = mavutil_v2.mavlink_connection(str(path), dialect="ardupilotmega")
    theirs = []
    try:
        while (msg := conn.recv_match()) is not None:
            theirs.append(msg)
    finally:
        conn.close()
    assert [m.get_type() for m in theirs] == [m.get_type() for m in ours]
    assert [m.to_dict() for m in theirs] == [m.to_dict() for m in ours]
    assert [bytes(m.get_msgbuf()) for m in theirs] == [f for _, f in recs]
    assert [round(m._timestamp * 1e6) for m in theirs] == [ts for ts, _ in recs]


def test_link_bits_follow_mavproxy(tmp_path, mavutil_v2):
    fr = frames(2)
    path = tmp_path / "links.tlog"
    with TlogWriter(path=path) as w:
        w.write(T0 + 1, fr[0], link=LINK_RECEIVED)
        w.write(T0 + 1, fr[1], link=LINK_SENT)
    got, _ = read_all(path)
    assert [r.link for r in got] == [0, 3]
    assert [r.timestamp_us for r in got] == [T0, T0 + 3]
    conn = mavutil_v2.mavlink_connection(str(path), dialect="ardupilotmega")
    links = []
    while (msg := conn.recv_match()) is not None:
        links.append(msg._link)
    conn.close()
    assert links == [0, 3]


# -- writer rules ---------------------------------------------------------------------------


def test_writer_validates(tmp_path):
    with pytest.raises(LocalProtocolError, match="flush_interval_us"):
        TlogWriter(path=tmp_path / "x.tlog", flush_interval_us=0)
    with pytest.raises(LocalProtocolError, match="buffer_size"):
        TlogWriter(path=tmp_path / "x.tlog", buffer_size=1)
    assert not (tmp_path / "x.tlog").exists()  # validation comes before any I/O
    frame = frames(1)[0]
    with TlogWriter(path=tmp_path / "x.tlog") as w:
        with pytest.raises(LocalProtocolError, match="exactly one MAVLink frame"):
            w.write(T0, b"\x00" * 20)
        with pytest.raises(LocalProtocolError, match="exactly one MAVLink frame"):
            w.write(T0, frame + b"\x00")
        with pytest.raises(LocalProtocolError, match="timestamp_us"):
            w.write(-1, frame)
        with pytest.raises(LocalProtocolError, match="timestamp_us"):
            w.write(2**64, frame)
        with pytest.raises(LocalProtocolError, match="link"):
            w.write(T0, frame, link=4)
        with pytest.raises(LocalProtocolError, match="already open"):
            w.open()
    with pytest.raises(LocalProtocolError, match="closed"):
        w.write(T0, frame)
    assert w.records == 0


def test_writer_never_clobbers_and_reopens_to_append(tmp_path):
    path = tmp_path / "x.tlog"
    fr = frames(2)
    w = TlogWriter(path=path)
    with w:
        w.write(T0, fr[0])
    with w:  # reusable: the second session appends
        w.write(T0 + 1000, fr[1])
    assert [r.frame for r in read_all(path)[0]] == fr
    with pytest.raises(FileExistsError):
        TlogWriter(path=path).open()
    with TlogWriter(path=path, append=True) as w2:
        w2.write(T0 + 2000, fr[0])
    assert len(read_all(path)[0]) == 3


def test_flush_policy_follows_the_given_timestamps(tmp_path):
    path = tmp_path / "x.tlog"
    fr = frames(1)[0]
    rec = 8 + len(fr)
    with TlogWriter(path=path, flush_interval_us=1_000_000) as w:
        for i in range(10):  # 0.0 .. 0.9 s: still buffered
            w.write(T0 + i * 100_000, fr)
        assert path.stat().st_size == 0
        w.write(T0 + 1_000_000, fr)  # one second after the first record
        assert path.stat().st_size == 11 * rec
        w.write(T0 + 1_500_000, fr)
        assert not w.maybe_flush(T0 + 1_900_000)
        assert path.stat().st_size == 11 * rec
        assert w.maybe_flush(T0 + 2_000_000)  # a quiet link still gets flushed
        assert path.stat().st_size == 12 * rec
        w.write(T0, fr)  # time stepped back: flush rather than wait for a second
        assert path.stat().st_size == 13 * rec
        w.write(T0 + 10, fr)
    assert path.stat().st_size == 14 * rec  # close flushes


@settings(max_examples=30, derandomize=True, suppress_health_check=TMP_OK)
@given(st.lists(st.integers(1_000, 400_000), min_size=5, max_size=60))
def test_a_kill_loses_at_most_the_last_second(tmp_path, steps):
    path = tmp_path / f"kill-{next(_names)}.tlog"
    fr = frames(1)[0]
    w = TlogWriter(path=path).open()
    ts = T0
    stamps = []
    for step in steps:
        ts += step
        w.write(ts, fr)
        stamps.append(ts)
        # what a reader sees now is what survives a kill -9 at this point
        on_disk = path.stat().st_size // (8 + len(fr))
        lost = stamps[on_disk:]
        assert not lost or lost[0] > ts - 1_000_000
    w.close()
    path.unlink()


def test_fsync_and_sync(tmp_path):
    path = tmp_path / "x.tlog"
    fr = frames(1)[0]
    with TlogWriter(path=path, fsync=True) as w:
        w.write(T0, fr)
        w.write(T0 + 2_000_000, fr)
        w.sync()
        assert w.flushes == 1
    assert len(read_all(path)[0]) == 2


# -- damaged files ----------------------------------------------------------------------------


def test_truncated_last_record_at_every_cut(tmp_path):
    recs = sample_records(6)
    path = tmp_path / "full.tlog"
    write_tlog(path, recs)
    data = path.read_bytes()
    last_start = len(data) - (8 + len(recs[-1][1]))
    cut_path = tmp_path / "cut.tlog"
    for cut in range(last_start + 1, len(data)):
        cut_path.write_bytes(data[:cut])
        got, stats = read_all(cut_path)
        assert [(r.timestamp_us, r.frame) for r in got] == recs[:-1], cut
        assert stats.truncated == 1
        assert stats.truncated_bytes == cut - last_start
        assert stats.bad_records == stats.garbage_bytes == 0


@settings(max_examples=150, derandomize=True, suppress_health_check=TMP_OK)
@given(st.data())
def test_garbage_between_records_is_skipped(tmp_path, data):
    recs = sample_records(12)
    k = data.draw(st.integers(0, len(recs)))
    garbage = data.draw(st.binary(min_size=1, max_size=300))
    blob = b"".join(ts.to_bytes(8, "big") + f for ts, f in recs[:k]) + garbage
    blob += b"".join(ts.to_bytes(8, "big") + f for ts, f in recs[k:])
    path = tmp_path / "garbage.tlog"
    path.write_bytes(blob)
    got, stats = read_all(path)
    assert [(r.timestamp_us, r.frame) for r in got] == recs
    if k < len(recs):
        assert stats.bad_records == 1
        assert stats.garbage_bytes == len(garbage)
    else:  # garbage at the very end: a bad region or a truncated record
        assert stats.garbage_bytes + stats.truncated_bytes == len(garbage)


@settings(max_examples=100, derandomize=True, suppress_health_check=TMP_OK)
@given(st.binary(max_size=3000))
def test_random_bytes_never_crash_and_every_byte_is_accounted_for(tmp_path, blob):
    path = tmp_path / "random.tlog"
    path.write_bytes(blob)
    got, stats = read_all(path)
    used = sum(8 + len(r.frame) for r in got)
    assert used + stats.garbage_bytes + stats.truncated_bytes == len(blob)
    assert stats.records == len(got)


def test_sim_time_timestamps_from_zero(tmp_path):
    recs = [(i * 10_000, f) for i, f in enumerate(frames(20))]
    path = tmp_path / "sim.tlog"
    write_tlog(path, recs)
    got, stats = read_all(path)
    assert [(r.timestamp_us, r.frame) for r in got] == recs
    assert stats.bad_records == 0


def test_appended_sessions_days_apart(tmp_path):
    fr = frames(4)
    recs = [(T0, fr[0]), (T0 + 1, fr[1]), (T0 + 10 * 86_400_000_000, fr[2]), (T0 + 10**13, fr[3])]
    path = tmp_path / "sessions.tlog"
    write_tlog(path, recs)
    got, stats = read_all(path)
    assert [(r.timestamp_us, r.frame) for r in got] == recs
    assert stats.bad_records == 0


# -- the real logs ----------------------------------------------------------------------------

# file: (records, truncated bytes at the end, duration in s from SOURCES.md)
REAL = {
    "ardupilot_copter_real_flight_2015.tlog": (75_477 + 1_314, 19, 1377.0),
    "ardupilot_copter_sitl_guided_setpoints.tlog": (38_012, 0, 1779.5),
    "px4_quad_bench_v1_to_v2.tlog": (2_116, 0, 93.0),
    "ardusub_rov_2023.tlog": (35_912 + 4, 0, 263.4),
    "ardupilot_copter_sitl_mixed_v1_v2.tlog": (7_120, 0, 51.1),
}


@pytest.mark.parametrize("name", sorted(REAL))
def test_real_tlogs(name):
    path = TLOGS / name
    if not path.exists():
        pytest.skip(f"{path} not available")
    records, truncated_bytes, duration_s = REAL[name]
    got, stats = read_all(path)
    assert stats.records == len(got) == records
    assert stats.bad_records == stats.garbage_bytes == 0
    assert stats.truncated_bytes == truncated_bytes
    assert stats.truncated == (1 if truncated_bytes else 0)
    assert round((got[-1].timestamp_us - got[0].timestamp_us) / 1e6, 1) == duration_s
    used = sum(8 + len(r.frame) for r in got)
    assert used + truncated_bytes == path.stat().st_size


def test_write_valid_writes_what_write_writes(tmp_path):
    """The daemon's unchecked path: the same records, counters and flushing as write()."""
    from companion.io.tlog import TlogWriter
    from companion.link.codec import MavlinkCodec

    codec = MavlinkCodec(system_id=1, component_id=191)
    frames = [
        codec.encode("NAMED_VALUE_FLOAT", time_boot_ms=k, name=b"FPID_KA", value=0.5 * k)
        for k in range(20)
    ]
    paths = []
    for name, method in (("checked", "write"), ("valid", "write_valid")):
        path = tmp_path / f"{name}.tlog"
        with TlogWriter(path=path, flush_interval_us=1000) as w:
            for k, f in enumerate(frames):
                getattr(w, method)(1_000_000 + 400 * k, f, link=k % 4)
            assert (w.records, w.bytes_written) == (20, sum(8 + len(f) for f in frames))
        paths.append(path)
    assert paths[0].read_bytes() == paths[1].read_bytes()
