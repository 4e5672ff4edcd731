"""``companion replay`` on a flight whose movers came over MQTT (a real Mosquitto): the
recorded feeds are applied where the daemon applied them, every setpoint is reproduced
bit for bit; without them it is not; damaged feed records are counted, never fatal."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Any

import pytest

from companion.cli import main
from companion.io.tlog import TlogWriter, iter_tlog
from companion.link.codec import MavlinkCodec
from companion.obstacles.feed_record import FEED_DATA, FEED_MARK


def _replay(tlog: Path, config: Path, out: Path) -> dict[str, Any]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["replay", str(tlog), "--config", str(config), "--out", str(out), "--json"])
    assert code == 0
    assert buf.getvalue().count("\n") == 1  # one JSON object
    summary: dict[str, Any] = json.loads(buf.getvalue())
    return summary


def _counters(log: Path) -> dict[str, Any]:
    for line in log.read_text().splitlines():
        if "counters: " in line:
            out: dict[str, Any] = json.loads(line.split("counters: ", 1)[1])
            return out
    raise AssertionError(f"no counters line in {log}")


@pytest.fixture(scope="module")
def mqtt_replay(
    crossing_mqtt_flight: Path, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    """The MQTT-fed flight replayed once with the configuration it flew with."""
    return _replay(
        crossing_mqtt_flight / "flight.tlog",
        crossing_mqtt_flight / "companion.toml",
        tmp_path_factory.mktemp("mqtt_same"),
    )


def _rewrite(src: Path, dest: Path, keep: Any) -> None:
    """Copy ``src`` to ``dest`` record by record, through ``keep(msg, frame) -> frame|None``."""
    codec = MavlinkCodec(system_id=250, component_id=250)
    with TlogWriter(path=dest) as w:
        for r in iter_tlog(src):
            m = codec.receive_frame(r.frame)
            frame = keep(m, r.frame) if m is not None else r.frame
            if frame is not None:
                w.write(r.timestamp_us, frame)


def _is_feed(m: Any, kind: int) -> bool:
    return bool(m.get_type() == "TUNNEL" and m.payload_type == kind)


def test_mqtt_flight_reproduces_every_setpoint_exactly(
    mqtt_replay: dict[str, Any], crossing_mqtt_flight: Path
) -> None:
    s = mqtt_replay
    counters = _counters(crossing_mqtt_flight / "companion.log")
    assert s["bad_records"] == 0
    assert s["lost_frames"] == 0  # the record-only frames share one sequence
    assert s["sessions"][0]["timing"] == "recorded_decisions"
    # every payload the daemon's subscriber handled was applied again, with its outcome
    assert s["mqtt_feeds"] == counters["mqtt"]["messages"] > 100
    assert s["mqtt_feeds_valid"] == counters["mqtt"]["valid"]
    assert s["mqtt_obstacles"] == counters["obstacles"]["mqtt"]["obstacles"] > 100
    assert s["mqtt_feed_records_bad"] == 0
    # every setpoint sent, bit for bit (float32 fields, type mask, stamp), and every gain
    assert s["recorded_setpoints"] > 1000
    assert s["compared_setpoints"] == s["recorded_setpoints"]
    assert s["exact_setpoints"] == s["recorded_setpoints"]
    assert s["max_abs_diff_mps"] == 0.0
    assert s["compared_gains"] > 1000
    assert s["exact_gains"] == s["compared_gains"]


def test_without_the_feed_records_the_replay_differs(
    crossing_mqtt_flight: Path, tmp_path: Path
) -> None:
    """The feeds are what the daemon knew: drop them and the movers are missing."""
    stripped = tmp_path / "no_feeds.tlog"
    _rewrite(
        crossing_mqtt_flight / "flight.tlog",
        stripped,
        lambda m, f: None if m.get_type() == "TUNNEL" else f,
    )
    s = _replay(stripped, crossing_mqtt_flight / "companion.toml", tmp_path / "out")
    assert s["mqtt_feeds"] == 0
    assert s["compared_setpoints"] == s["recorded_setpoints"]
    assert s["exact_setpoints"] < s["recorded_setpoints"]
    assert s["max_abs_diff_mps"] > 0.01


def test_damaged_feed_records_are_counted_and_replay_goes_on(
    crossing_mqtt_flight: Path, tmp_path: Path
) -> None:
    """One data frame with a bad CRC (feed 10), one lost (feed 20), one whose bytes changed
    under a valid frame (feed 30, framed again), a marker of an unknown version, and the
    log cut in the middle of a record: counted, skipped, the rest replayed."""
    from companion.link.framing import FrameEncoder

    enc = FrameEncoder(system_id=1, component_id=155)
    marks: dict[int, int] = {}  # feed number -> marker count seen
    done: set[str] = set()

    def damage(m: Any, frame: bytes) -> bytes | None:
        if _is_feed(m, FEED_MARK):
            n = int.from_bytes(bytes(m.payload[2:6]), "little")
            marks[n] = marks.get(n, 0) + 1
            if n == 40:
                data = bytes(m.payload[: m.payload_length])
                body = (
                    bytes((m.payload_type & 0xFF, m.payload_type >> 8, 0, 0, 26))
                    + bytes((99,))
                    + data[1:]
                )
                return enc.frame(m, body.rstrip(b"\x00"))
        if _is_feed(m, FEED_DATA):
            n = int.from_bytes(bytes(m.payload[:4]), "little")
            if n == 10 and "crc" not in done:
                done.add("crc")
                return frame[:-2] + bytes((frame[-2] ^ 0xFF, frame[-1]))
            if n == 20 and "lost" not in done:
                done.add("lost")
                return None
            if n == 30 and "bytes" not in done:
                done.add("bytes")
                changed = bytearray(m.payload[: m.payload_length])
                changed[20] ^= 0x55
                head = bytes((m.payload_type & 0xFF, m.payload_type >> 8, 0, 0, len(changed)))
                return enc.frame(m, (head + bytes(changed)).rstrip(b"\x00"))
        return frame

    damaged = tmp_path / "damaged.tlog"
    _rewrite(crossing_mqtt_flight / "flight.tlog", damaged, damage)
    assert done == {"crc", "lost", "bytes"}
    last = list(iter_tlog(damaged))[-1]
    last_msg = MavlinkCodec(system_id=250, component_id=250).receive_frame(last.frame)
    cut_feed = last_msg is not None and _is_feed(last_msg, FEED_DATA)  # written at exit
    size = damaged.stat().st_size
    with damaged.open("r+b") as fh:
        fh.truncate(size - len(last.frame) // 2)  # the last record cut short
    s = _replay(damaged, crossing_mqtt_flight / "companion.toml", tmp_path / "out")
    bad = s["mqtt_feed_records_bad_by_kind"]
    # the CRC failure drops its frame; the lost frame; the cut one if it held feed data
    assert bad["missing_data"] == 2 + cut_feed
    assert bad["corrupt_data"] == 1
    assert bad["bad_marker"] == 1
    assert s["mqtt_feed_records_bad"] == sum(bad.values())
    assert s["bad_records"] >= 1  # the frame with the bad CRC
    assert s["truncated_records"] == 1
    counters = _counters(crossing_mqtt_flight / "companion.log")
    assert s["mqtt_feeds"] == counters["mqtt"]["messages"] - 4 - cut_feed
    assert any("could not be replayed" in w for w in s["warnings"])
    # a feed missing at 10 Hz of simulated time is superseded by the next one (each is a
    # whole snapshot): the setpoints still match, almost all of them exactly
    assert s["compared_setpoints"] == s["recorded_setpoints"] > 1000
    assert s["exact_setpoints"] > 0.5 * s["recorded_setpoints"]


def test_pymavlink_reads_the_mqtt_flight_without_bad_data(
    crossing_mqtt_flight: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from pymavlink import mavutil

    saved = (mavutil.mavlink, mavutil.current_dialect)
    monkeypatch.setenv("MAVLINK20", "1")
    try:
        conn = mavutil.mavlink_connection(
            str(crossing_mqtt_flight / "flight.tlog"), dialect="ardupilotmega", robust_parsing=True
        )
        counts: dict[str, int] = {}
        kinds: dict[int, int] = {}
        while (m := conn.recv_match()) is not None:
            t = m.get_type()
            counts[t] = counts.get(t, 0) + 1
            if t == "TUNNEL":
                assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 155)
                kinds[m.payload_type] = kinds.get(m.payload_type, 0) + 1
        conn.close()
    finally:
        mavutil.mavlink, mavutil.current_dialect = saved
    assert "BAD_DATA" not in counts
    counters = _counters(crossing_mqtt_flight / "companion.log")
    assert kinds[FEED_MARK] == counters["mqtt"]["messages"]
    assert kinds[FEED_DATA] >= kinds[FEED_MARK]
    assert counts["SET_POSITION_TARGET_LOCAL_NED"] > 1000


SIM_BRIDGE_MQTT_ONLY = """
[session.broadcast.obstacle_distance]
enabled = false
[session.broadcast.obstacle_distance_3d]
enabled = false
[session.broadcast.adsb]
enabled = false
"""


@pytest.mark.slow
async def test_broker_outage_flight_replays_exactly_but_at_its_time_boundaries(
    tmp_path: Path, mqtt_broker: Any
) -> None:
    """``companion run`` in real time (sim-bridge at 4x, movers on MQTT only) through a
    3 s broker outage: the movers expire by their TTL and the feed-lost cap engages and
    lifts, all by the daemon's clock; the replay, on record timestamps, decides the same
    at every setpoint but those within the daemon's reaction time of such a boundary
    (telemetry not paced by our answers: two datagrams can arrive before a decision, told
    apart by the record times)."""
    import asyncio

    from tests.e2e.harness import (
        reaped,
        running_service,
        start_sim_bridge,
        stop_process,
        wait_for,
        write_companion_toml,
    )
    from tests.helpers import free_udp_port

    port = free_udp_port()
    cfg = write_companion_toml(
        tmp_path / "companion.toml",
        endpoint=f"udpin:127.0.0.1:{port}",
        tlog=tmp_path / "flight.tlog",
        mqtt_url=mqtt_broker.url,
    )
    sim_cfg = tmp_path / "sim_bridge.toml"
    sim_cfg.write_text(SIM_BRIDGE_MQTT_ONLY)
    async with running_service(cfg, port) as run:
        svc = run.service
        sim = start_sim_bridge(
            f"udpout:127.0.0.1:{port}",
            log=tmp_path / "sim_bridge.log",
            speed=4.0,
            mqtt_url=mqtt_broker.url,
            config=sim_cfg,
        )
        with reaped(sim):
            await wait_for(
                lambda: svc.engage.engaged and svc.store.source_stats("mqtt").obstacles > 0,
                40,
                "engaged, movers known",
            )
            await asyncio.sleep(1.0)
            await asyncio.to_thread(mqtt_broker.stop)
            await asyncio.sleep(3.0)
            await asyncio.to_thread(mqtt_broker.start)
            assert svc.mqtt is not None
            sub = svc.mqtt.stats
            await wait_for(lambda: sub.reconnects == 1, 10, "the subscriber to reconnect")
            await asyncio.sleep(1.5)
            stop_process(sim)
    expired = svc.store.source_stats("mqtt").expired
    capped = svc.control.stats.capped
    assert expired > 0
    assert capped > 20
    s = _replay(tmp_path / "flight.tlog", cfg, tmp_path / "out")
    assert s["mqtt_feeds"] == sub.messages
    assert s["decisions_by_reason"].get("feed_lost_capped", 0) >= capped - 2
    assert s["recorded_setpoints"] > 500
    assert s["compared_setpoints"] == s["recorded_setpoints"]
    # exact but for the time-base residual the replay documents (companion/replay/openloop.py,
    # "Time"): a decision the daemon took within its reaction time (~1-3 ms) before the
    # feed-lost cap or an obstacle's expiry is replayed as just after it. An outage has a
    # few such boundaries (the cap on, the expiries); in about one run in three one of them
    # is hit: 1 to 3 of ~1,300 setpoints differ. Steady feeds have none: the flight above
    # (test_mqtt_flight_reproduces_every_setpoint_exactly) is held to every setpoint.
    story = {
        k: s.get(k)
        for k in (
            "exact_setpoints",
            "recorded_setpoints",
            "decisions_by_reason",
            "late_intake_decisions",
            "velocity_max_abs_diff_mps",
            "mqtt_feeds",
            "mqtt_bad",
            "feed_problems",
        )
    }
    assert s["recorded_setpoints"] - s["exact_setpoints"] <= 4, story
