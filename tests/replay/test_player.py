"""Playback of recorded telemetry over real loopback UDP, and the replay benchmark."""

from __future__ import annotations

import asyncio
import itertools
import json
import socket
import threading
import time
from pathlib import Path

import pytest

from companion.cli import main
from companion.io.tlog import TlogWriter, iter_tlog
from companion.replay.files import read_timeline
from companion.replay.player import play, playback_frames
from fpid_harness.replay_bench import bench_replay

TLOGS = Path(__file__).resolve().parents[1] / "data" / "tlogs"
MIXED = TLOGS / "ardupilot_copter_sitl_mixed_v1_v2.tlog"


def _src(frame: bytes) -> tuple[int, int]:
    return (frame[3], frame[4]) if frame[0] == 0xFE else (frame[5], frame[6])


@pytest.fixture
def slice_5s(tmp_path: Path) -> Path:
    """The first 5 s of the mixed log: the vehicle (v1) and the GCS (v2) interleaved."""
    out = tmp_path / "slice.tlog"
    t0 = None
    with TlogWriter(path=out) as w:
        for r in iter_tlog(MIXED):
            t0 = r.timestamp_us if t0 is None else t0
            if r.timestamp_us - t0 > 5_000_000:
                break
            w.write(r.timestamp_us, r.frame)
    return out


def test_playback_sends_the_vehicle_frames_in_order_at_pace(
    slice_5s: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recs = [(r.timestamp_us, r.frame) for r in iter_tlog(slice_5s)]
    vehicle = [f for _, f in recs if _src(f)[0] == 1]
    assert any(_src(f)[0] == 255 for _, f in recs)  # the GCS is in the log...
    vts = [ts for ts, f in recs if _src(f)[0] == 1]
    # the vehicle's recorded span, silences over 2 s shortened to 2 s (as documented)
    span_s = sum(min(b - a, 2_000_000) for a, b in itertools.pairwise(vts)) / 1e6
    assert span_s > 1.0
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    port = rx.getsockname()[1]
    got: list[tuple[float, bytes]] = []
    done = threading.Event()

    def receive() -> None:
        idle_since = None
        while not done.is_set() or idle_since is None or time.monotonic() - idle_since < 0.5:
            try:
                data = rx.recv(4096)
            except TimeoutError:
                idle_since = idle_since or time.monotonic()
                if done.is_set():
                    break
                continue
            idle_since = None
            got.append((time.monotonic(), data))

    th = threading.Thread(target=receive)
    th.start()
    speed = 5.0
    try:
        code = main(["replay", str(slice_5s), "--speed", str(speed), "--json",
                     "--to", f"udpout:127.0.0.1:{port}"])  # fmt: skip
    finally:
        done.set()
        th.join(10)
        rx.close()
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["mode"] == "play"
    assert summary["frames_sent"] == len(vehicle)
    frames = [d for _, d in got]
    assert frames == vehicle  # ...but only the vehicle's frames go, byte for byte, in order
    elapsed = got[-1][0] - got[0][0]
    expected = span_s / speed
    assert 0.8 * expected <= elapsed <= expected + 2.0  # paced (generous: a loaded CI box)


def test_play_schedule_with_an_injected_clock() -> None:
    tl = read_timeline(MIXED)
    frames = playback_frames(((r.timestamp_us, r.frame) for r in iter_tlog(MIXED)), tl)
    assert all(_src(f)[0] == 1 for _, f in frames)
    offsets = [o for o, _ in frames]
    assert offsets == sorted(offsets)
    now = [0.0]
    sleeps: list[float] = []

    async def sleep(dt: float) -> None:
        sleeps.append(dt)
        now[0] += dt

    sent: list[bytes] = []
    st = asyncio.run(play(frames, send=sent.append, speed=4.0, clock=lambda: now[0], sleep=sleep))
    assert sent == [f for _, f in frames]
    assert st.late_frames == 0
    assert now[0] == pytest.approx(offsets[-1] / 4.0)
    with pytest.raises(ValueError, match="speed"):
        asyncio.run(play(frames, send=sent.append, speed=0.0, clock=lambda: 0.0))


def test_playback_compresses_session_gaps() -> None:
    log = TLOGS / "ardupilot_copter_sitl_guided_setpoints.tlog"
    tl = read_timeline(log)
    frames = playback_frames(((r.timestamp_us, r.frame) for r in iter_tlog(log)), tl)
    assert frames[-1][0] < 400  # 1779 s recorded, the 1433 s gap shortened to 2 s
    assert all(_src(f)[0] == 1 for _, f in frames)


def test_bad_playback_arguments_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(MIXED), "--speed", "-1"]) == 2
    assert main(["replay", str(MIXED), "--realtime", "--to", "serial:/dev/ttyS0:57600"]) == 2
    assert main(["replay", str(MIXED), "--realtime", "--to", "nonsense"]) == 2
    err = capsys.readouterr().err
    assert "--speed" in err
    assert "udpout" in err


def test_bench_replay_reports_throughput_and_ratio() -> None:
    r = bench_replay(MIXED, quick=True)
    assert r["replay_messages"] == 7120
    assert r["replay_msgs_per_s"] > 0
    assert r["replay_vs_pymavlink"] > 0
    assert r["replay_planned_steps"] > 0


def test_playback_of_our_own_flight_sends_the_vehicle_and_its_sensors_only(
    crossing_flight: Path,
) -> None:
    """A daemon's tlog: the autopilot's and the world's sensor frames go; the companion's
    frames (component 191) and its recorder's record-only frames (155: obstacle record,
    MQTT feeds, FPID_KB..FPID_EM) do not, though they carry the vehicle's system id."""
    path = crossing_flight / "flight.tlog"
    recs = [(r.timestamp_us, r.frame) for r in iter_tlog(path)]
    frames = playback_frames(iter(recs), read_timeline(path))
    sent = {_src(f) for _, f in frames}
    recorded = {_src(f) for _, f in recs}
    assert {(1, 155), (1, 191)} <= recorded
    assert (1, 1) in sent
    assert not sent & {(1, 155), (1, 191)}
    assert len(frames) == sum(1 for _, f in recs if _src(f)[1] not in (155, 191))
