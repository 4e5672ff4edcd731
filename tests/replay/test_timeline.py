"""The replay's reading of real and broken tlogs: counts, sessions, the vehicle."""

from __future__ import annotations

import os
import random
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import tlogread
from companion.io.tlog import TlogStats, TlogWriter, iter_tlog
from companion.planner.build import build_planner
from companion.replay import files as replay_files
from companion.replay.files import NotATlogError, read_timeline
from companion.replay.openloop import ReplaySetup, run_open_loop
from companion.replay.timeline import Timeline, build_timeline
from companion.report import data as report_data
from companion.report.data import read_flight
from companion.settings import load_companion_config
from sim_bridge.scenario import load_scenario

TLOGS = Path(__file__).resolve().parents[1] / "data" / "tlogs"

# (messages, bad frames) as tests/data/tlogs/SOURCES.md reports them (pymavlink BAD_DATA)
SOURCES = {
    "ardupilot_copter_real_flight_2015.tlog": (75_477, 1314),
    "ardupilot_copter_sitl_guided_setpoints.tlog": (38_012, 0),
    "px4_quad_bench_v1_to_v2.tlog": (2_115, 1),
    "ardusub_rov_2023.tlog": (35_912, 4),
    "ardupilot_copter_sitl_mixed_v1_v2.tlog": (7_120, 0),
}


@pytest.fixture(scope="module")
def timelines() -> dict[str, Timeline]:
    return {name: read_timeline(TLOGS / name) for name in SOURCES}


@pytest.fixture(scope="module")
def setup() -> ReplaySetup:
    cfg = load_companion_config(None, environ={})
    sc = load_scenario(cfg.mission.scenario)
    return ReplaySetup.from_config(cfg, sc, build_planner(sc))


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_real_logs_counts_match_sources_md(
    name: str, timelines: dict[str, Timeline], setup: ReplaySetup
) -> None:
    messages, bad = SOURCES[name]
    tl = timelines[name]
    assert tl.stats.messages == messages
    assert tl.stats.bad_records == bad
    assert tl.stats.records == messages + bad  # every bad one is a whole refused frame
    # and each replays without a crash
    result = run_open_loop(tl, setup)
    assert len(result.sessions) == len(tl.sessions)


def test_2015_flight_bad_frames_are_crc_mismatches_and_tail_truncated(
    timelines: dict[str, Timeline],
) -> None:
    st_ = timelines["ardupilot_copter_real_flight_2015.tlog"].stats
    assert st_.rejected_by_reason == {"bad_crc": 1314}
    assert st_.truncated == 1  # a cut last record is not a bad record
    assert st_.mavlink2 == 0
    assert st_.mavlink1 == 75_477


def test_vehicle_is_the_autopilot_not_gcs_radio_or_camera(
    timelines: dict[str, Timeline],
) -> None:
    t2015 = timelines["ardupilot_copter_real_flight_2015.tlog"]
    assert (255, 0) in t2015.sources
    assert (51, 68) in t2015.sources  # the SiK radio
    assert {s.vehicle for s in t2015.sessions} == {(1, 1)}
    sub = timelines["ardusub_rov_2023.tlog"]
    assert (1, 100) in sub.sources  # camera
    assert (1, 194) in sub.sources  # onboard controller
    assert sub.sessions[0].vehicle == (1, 1)
    assert sub.sessions[0].vehicle_type == 12  # MAV_TYPE_SUBMARINE
    px4 = timelines["px4_quad_bench_v1_to_v2.tlog"]
    assert px4.sessions[0].vehicle == (1, 1)
    assert px4.sessions[0].autopilot == 12  # MAV_AUTOPILOT_PX4
    assert px4.stats.mavlink1 == 81
    assert px4.stats.mavlink2 == 2034
    mixed = timelines["ardupilot_copter_sitl_mixed_v1_v2.tlog"]
    assert (mixed.stats.mavlink1, mixed.stats.mavlink2) == (7032, 88)


def test_sessions_split_at_the_gap_and_at_a_reboot(timelines: dict[str, Timeline]) -> None:
    guided = timelines["ardupilot_copter_sitl_guided_setpoints.tlog"]
    assert [s.messages for s in guided.sessions] == [37_136, 876]
    gap = (guided.sessions[1].start_us - guided.sessions[0].end_us) / 1e6
    assert 1432 < gap < 1434
    # the 2015 flight: the vehicle rebooted 254 s in (time_boot_ms went back to 18.9 s)
    real = timelines["ardupilot_copter_real_flight_2015.tlog"]
    assert len(real.sessions) == 2
    assert real.sessions[0].local_positions == 0
    assert real.sessions[1].local_positions == 1161
    # 2833 in the file; the one that shows the reboot opens session 2 before the rebooted
    # vehicle's first HEARTBEAT, so (as in the daemon) it is nobody's position
    assert sum(s.global_positions for s in real.sessions) == 2832


def test_the_report_reads_the_same_messages_sessions_and_vehicle(
    timelines: dict[str, Timeline],
) -> None:
    """One reader (companion.tlogread): on every real log the report sees the replay's
    messages, sessions and vehicle."""
    for name, tl in timelines.items():
        data = read_flight(TLOGS / name)
        assert data.messages == tl.stats.messages
        assert data.dropped == tl.stats.rejected_by_reason
        assert data.sessions == len(tl.sessions)
        assert data.vehicle == next(s.vehicle for s in tl.sessions if s.vehicle is not None)
        assert (data.autopilot, data.vehicle_type) == (
            tl.sessions[0].autopilot,
            tl.sessions[0].vehicle_type,
        )


def test_one_not_a_tlog_error_for_the_replay_and_the_report(tmp_path: Path) -> None:
    assert NotATlogError is tlogread.NotATlogError
    assert replay_files.NotATlogError is report_data.NotATlogError is NotATlogError
    p = tmp_path / "notes.tlog"
    p.write_text("not a telemetry log\n" * 100)
    with pytest.raises(NotATlogError, match="text file") as from_replay:
        read_timeline(p)
    with pytest.raises(NotATlogError, match="text file") as from_report:
        read_flight(p)
    assert str(from_replay.value) == str(from_report.value)
    assert from_report.value.path == str(p)


def _write(path: Path, records: list[tuple[int, bytes]]) -> Path:
    with TlogWriter(path=path) as w:
        for ts, frame in records:
            w.write(ts, frame)
    return path


def _records(name: str, n: int | None = None) -> list[tuple[int, bytes]]:
    out = []
    for i, r in enumerate(iter_tlog(TLOGS / name)):
        if n is not None and i >= n:
            break
        out.append((r.timestamp_us, r.frame))
    return out


@pytest.mark.parametrize(
    ("content", "expect"),
    [
        (b"", "empty"),
        (b"hello, this is a text file\n" * 200, "text file"),
        (b"\xa3\x95\x80\x80" + bytes(500), "DataFlash"),
    ],
)
def test_not_a_tlog(tmp_path: Path, content: bytes, expect: str) -> None:
    p = tmp_path / "x.tlog"
    p.write_bytes(content)
    with pytest.raises(NotATlogError, match=expect):
        read_timeline(p)


def test_random_bytes_are_not_a_tlog(tmp_path: Path) -> None:
    p = tmp_path / "random.tlog"
    p.write_bytes(random.Random(7).randbytes(200_000))
    with pytest.raises(NotATlogError, match="not a tlog"):
        read_timeline(p)


def test_truncated_and_corrupted_logs_are_counted_and_replayed(
    tmp_path: Path, setup: ReplaySetup
) -> None:
    src = TLOGS / "ardupilot_copter_sitl_mixed_v1_v2.tlog"
    data = bytearray(src.read_bytes())
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(bytes(data[: len(data) // 2 + 7]))
    tl = read_timeline(cut)
    assert tl.stats.truncated == 1
    assert tl.stats.messages > 3000
    run_open_loop(tl, setup)
    # garbage in the middle: one bad region, frames around it survive
    bad = tmp_path / "bad.tlog"
    mid = len(data) // 2
    bad.write_bytes(bytes(data[:mid]) + os.urandom(0) + b"\x00" * 333 + bytes(data[mid:]))
    tl2 = read_timeline(bad)
    assert tl2.stats.framing_bad_regions >= 1
    assert tl2.stats.bad_records >= 1
    assert tl2.stats.messages >= 7120 - 2
    run_open_loop(tl2, setup)


@settings(max_examples=25)
@given(
    cuts=st.lists(st.integers(min_value=0, max_value=30_000), min_size=1, max_size=6),
    flips=st.lists(
        st.tuples(st.integers(min_value=0, max_value=30_000), st.integers(0, 255)), max_size=20
    ),
)
def test_corrupted_input_never_crashes_the_replay(
    cuts: list[int], flips: list[tuple[int, int]], setup: ReplaySetup
) -> None:
    """Any corruption of a real log: counted, skipped, replayed; never an exception."""
    data = bytearray(_SLICE)
    for pos, val in flips:
        data[pos % len(data)] = val
    for c in sorted(cuts, reverse=True):
        del data[c % len(data) : c % len(data) + 5]
    recs: list[tuple[int, bytes]] = []
    stats = TlogStats()
    from companion.io.tlog import _iter_buffer  # the reader on a buffer (no temp file)

    recs = [(r.timestamp_us, r.frame) for r in _iter_buffer(bytes(data), stats)]
    tl = build_timeline(recs, tlog_stats=stats)
    assert tl.stats.messages + tl.stats.rejected_frames == tl.stats.records
    result = run_open_loop(tl, setup)
    for d in result.decisions:
        assert all(abs(float(getattr(d.setpoint, f))) < 1e3 for f in ("vx", "vy", "vz"))


_SLICE = b"".join(ts.to_bytes(8, "big") + fr for ts, fr in _records("ardusub_rov_2023.tlog", 900))


def test_a_corrupted_stamp_beyond_int64_is_held_not_a_crash(setup: ReplaySetup) -> None:
    """Found by the fuzz test above in CI: a flipped high byte made a stamp over 2**63."""
    recs = [(ts, fr) for ts, fr in _records("ardusub_rov_2023.tlog", 300)]
    recs[100] = ((1 << 64) - 1, recs[100][1])  # the largest 8-byte stamp, link bits 3
    tl = build_timeline(recs, tlog_stats=TlogStats())
    assert tl.stats.records == 300
    assert max(tl.record_t_us) < 1 << 63
    run_open_loop(tl, setup)
