"""The daemon's per-tick core (companion.core), flown in memory: each test is a deterministic
lockstep flight of a few simulated seconds against the SITL session (tests/core_flight.py),
with the fault injected between the two sides, and judged as the whole-flight tests in
tests/e2e judge the daemon (the same rules, without the wall clock's slack)."""

from __future__ import annotations

import itertools
import math
from typing import Any

import pytest

from companion.control import Reason
from companion.core import CompanionCore
from companion.link.codec import MavlinkCodec, MavMessage, build_message
from companion.link.engage import EngageState
from companion.obstacles.feed_record import FLAG_TOO_LARGE, FeedProblem, FeedRecordReader
from companion.obstacles.record import ObstacleRecordReader
from companion.obstacles.schema import MAX_PAYLOAD_BYTES
from companion.records import (
    DIAGNOSTIC_NAMES,
    FEED_DATA,
    FEED_SOURCE_MAVLINK,
    FEED_SOURCE_MQTT,
    OBSTACLE_COUNT_NAME,
    OBSTACLE_STATUS_PREFIX,
    RECORDER_COMPONENT_ID,
)
from companion.settings import FailsafeConfig, RecordConfig
from sim_bridge.broadcast import MqttFeedConfig
from sim_bridge.scenario import load_scenario
from tests.core_flight import PX4_OFFBOARD, CoreFlight, flight_config, hspeed, is_brake

FAILSAFE = FailsafeConfig()
STALE_S = FAILSAFE.position_stale_s  # 0.5 s
WATCHDOG_S = 1.0 / FAILSAFE.min_rate_hz  # 0.1 s
FEED_STALE_S = FAILSAFE.obstacle_feed_stale_s  # 2 s
CAP_MPS = FAILSAFE.feed_lost_speed_cap_mps  # 1 m/s
_FEED_TTL_S = MqttFeedConfig().ttl_s  # what sim-bridge puts in each MQTT obstacle (1 s)
assert _FEED_TTL_S is not None  # the default feed gives every obstacle a TTL
TTL_S: float = _FEED_TTL_S
MOVERS = frozenset({"bird_a", "bird_b", "drone_c", "balloon"})  # crossing's moving ones
EPS = 1e-6  # simulated time: exact up to float rounding


def _cruising(**kwargs: Any) -> CoreFlight:
    """PX4 flying the crossing path at speed, a second after it got there. It boots in the
    air at the path's start (the engagement arms it and skips the takeoff): the takeoff's
    5 s of flight are not what these tests are about."""
    f = CoreFlight("crossing", start_on_ground=False, **kwargs)
    f.run_until(lambda: f.cruising(2.5), 10, "cruising along the path")
    f.run(1.0)
    return f


def _messages(caplog: pytest.LogCaptureFixture, text: str, since: int = 0) -> list[str]:
    return [r.getMessage() for r in caplog.records[since:] if text in r.getMessage()]


def _decode(frames: list[bytes]) -> list[MavMessage]:
    codec = MavlinkCodec(system_id=250, component_id=250)
    out = [codec.receive_frame(f) for f in frames]
    assert None not in out
    return [m for m in out if m is not None]


# ---------------------------------------------------------------------------- failsafes
def test_planner_exception_brakes_holds_logs_once_and_resumes_along_the_path(caplog):
    """tests/e2e/test_planner_error.py, in memory."""
    caplog.set_level("INFO", logger="companion")
    f = _cruising()
    core = f.core
    x_fault = f.x()
    t_fault = f.t_s
    with f.planner_raises("injected planner fault"):
        f.run(1.0)
    x_hold, v_hold = f.x(), f.speed()
    t_fixed = f.t_s
    f.run_until(lambda: f.x() > x_hold + 10.0, 6, "progress along the path (+x)")
    t_end = f.t_s

    # every position while it failed was answered, with a brake: the lockstep never waited
    assert f.unanswered == []
    during = f.steps_between(t_fault + EPS, t_fixed + EPS)
    assert len(during) == 50  # 1 s of positions at 50 Hz
    assert all(s.reason is Reason.PLANNER_ERROR and not s.watchdog for s in during)
    errors = core.control.stats.planner_errors
    assert errors == len(during)
    assert core.control.stats.last_error == "RuntimeError: injected planner fault"

    # logged once, with the traceback; and once when it cleared
    failed = [r for r in caplog.records if r.getMessage().startswith("planning failed")]
    assert len(failed) == 1
    assert failed[0].levelname == "ERROR"
    assert failed[0].exc_info is not None
    assert failed[0].exc_info[2] is not None  # the traceback itself
    assert "injected planner fault" in caplog.text
    assert len(_messages(caplog, "planner_error cleared")) == 1

    # brakes while it failed, the vehicle held, then the planner's setpoints again
    assert v_hold < 0.3
    assert abs(x_hold - x_fault) < 10.0
    sps = f.setpoints(t_fault + EPS, t_fixed + EPS)
    assert len(sps) == len(during)
    assert all(is_brake(s.msg) for s in sps)
    after = f.setpoints(t_fixed + EPS, t_end + EPS)
    assert after
    assert not any(is_brake(s.msg) for s in after)
    assert all(s.reason is Reason.PLANNED for s in f.steps_between(t_fixed + EPS))
    # it went on from where it was (the path runs +x): it did not start the path over
    assert min(s.msg.vx for s in after) > -1.0
    xs = [p.msg.x for p in f.vehicle.positions if p.t_s >= t_fixed]
    assert min(xs) > x_hold - 2.0
    # engaged all along
    assert core.engage.engaged
    assert all(
        h.msg.custom_mode == f.companion_mode for h in f.vehicle.heartbeats if h.t_s >= t_fault
    )


@pytest.mark.parametrize(("personality", "start_on_ground"), [("px4", False), ("ardupilot", True)])
def test_telemetry_outage_brakes_at_the_watchdog_rate_holds_and_resumes(
    caplog, personality, start_on_ground
):
    """tests/e2e/test_telemetry_outage.py, in memory (PX4; and ArduPilot, from the ground)."""
    caplog.set_level("INFO", logger="companion")
    f = CoreFlight("crossing", personality=personality, start_on_ground=start_on_ground)
    f.run_until(lambda: f.cruising(2.5), 20, "cruising along the path")
    f.run(1.0)
    planned = f.core.control.stats.planned
    t_cut = f.t_s  # the last position the companion hears is this frame's
    with f.telemetry_cut():
        f.run(2.0)
    t_back = f.t_s
    assert f.core.control.stats.planned == planned  # nothing new to plan from: no plan
    f.run(3.0)
    t_end = f.t_s

    # the link is judged by anything from the autopilot: 2 s of silence is under its 3 s
    assert "link lost" not in caplog.text
    assert len(_messages(caplog, "position telemetry stale")) == 1
    assert len(_messages(caplog, "stale_position cleared: planning again")) == 1

    # the watchdog's steps: the last setpoint repeated while the position is fresh, then
    # brakes from the stale timeout on, every watchdog period
    cut = f.steps_between(t_cut + EPS, t_back + EPS)
    assert cut
    assert all(s.watchdog for s in cut)
    assert [b.t_s - a.t_s for a, b in itertools.pairwise(cut)] == pytest.approx(
        [WATCHDOG_S] * (len(cut) - 1), abs=EPS
    )
    stale = [s for s in cut if s.reason is Reason.STALE_POSITION]
    first_brake = stale[0].t_s
    assert STALE_S - EPS <= first_brake - t_cut <= STALE_S + WATCHDOG_S + EPS
    assert all(s.reason is Reason.REPEAT for s in cut if s.t_s < first_brake)
    assert all(s.reason is Reason.STALE_POSITION for s in cut if s.t_s >= first_brake)
    sps = f.setpoints(t_cut + EPS, t_back + EPS)
    late = [s for s in sps if s.t_s >= first_brake]
    assert len(late) == len(stale) >= round((t_back - first_brake) / WATCHDOG_S)
    assert all(is_brake(s.msg) for s in late)
    assert not any(is_brake(s.msg) for s in sps if s.t_s < first_brake)
    # nothing but the positions lost in the cut kept the lockstep waiting
    assert f.unanswered
    assert all(t_cut < t <= t_back + EPS for t in f.unanswered)

    # the vehicle (positions it sent, dropped ones too) came to a standstill and held
    dropped = [p for p in f.vehicle.positions if p.dropped]
    assert t_cut < dropped[0].t_s
    assert dropped[-1].t_s <= t_back
    assert hspeed(dropped[0].msg) > 1.0  # it was flying when the telemetry stopped
    hold = [p.msg for p in dropped if p.t_s >= t_back - 0.5]
    assert max(hspeed(m) for m in hold) < 0.3
    assert max(abs(m.vz) for m in hold) < 0.3
    assert max(abs(hold[-1].x - m.x) + abs(hold[-1].y - m.y) for m in hold) < 0.5

    # telemetry back: the planner's setpoints again at once, along the path (+x), progress
    after = f.setpoints(t_back + EPS, t_end + EPS)
    assert after
    assert not any(is_brake(s.msg) for s in after)
    assert max(s.msg.vx for s in after) > 1.5
    later = [p.msg for p in f.vehicle.positions if p.t_s > t_back]
    assert later[-1].x > hold[-1].x + 3.0
    assert max(hspeed(m) for m in later) > 1.5
    # still engaged: in the companion's mode to the end (no takeover, no failsafe)
    assert f.core.engage.engaged
    assert all(
        h.msg.custom_mode == f.companion_mode for h in f.vehicle.heartbeats if h.t_s >= t_cut
    )
    assert not [s.msg.text for s in f.vehicle.texts if "ailsafe" in s.msg.text]


@pytest.mark.parametrize("feed", [FEED_SOURCE_MAVLINK, FEED_SOURCE_MQTT])
def test_obstacle_feed_lost_caps_the_speed_logged_once_and_lifts_when_back(caplog, feed):
    """The movers' feed (sim-bridge's MAVLink obstacle messages; or MQTT alone, with those
    off) goes silent mid-path: what it reported expires by its TTL, the speed cap engages
    once the feed is stale, is logged once, and lifts as the feed is back
    (tests/e2e/test_mqtt_broker_restart.py's store and setpoint rules)."""
    caplog.set_level("INFO", logger="companion")
    mqtt = feed == FEED_SOURCE_MQTT
    f = _cruising(mqtt=mqtt, mavlink_obstacles=not mqtt)
    core, store = f.core, f.core.store
    ttl = TTL_S if mqtt else core.config.obstacles.default_ttl_s  # per obstacle, or default
    static = {o.id for o in f.scenario.obstacles if o.motion is None}
    assert not core.feed_lost
    since = len(caplog.records)
    last = store.last_update_s(feed)
    assert last is not None
    t_cut = f.t_s
    with f.feed_cut():  # what the feed reported, in the store after every frame
        fed = [(t, frozenset(store.snapshot(t).ids) - static) for t in f.fly(4.0)]
    t_back = f.t_s
    assert store.last_update_s(feed) == last
    updates = [(t, store.last_update_s(feed)) for t in f.fly(2.0)]
    t_end = f.t_s

    # the feed's obstacles expire by their TTL after it went silent, not before
    assert fed[0][1]
    vanished = next(t for t, ids in fed if not ids)
    assert last + ttl - EPS <= vanished <= last + ttl + f.frame_s + EPS
    assert all(not ids for t, ids in fed if t >= vanished)
    if mqtt:  # a payload is a whole snapshot: the movers all there until then
        assert all(ids == MOVERS for t, ids in fed if t < vanished)
    assert store.source_stats(feed).expired >= len(fed[0][1])

    # the cap: from the first decision after the feed has been silent for the stale
    # timeout, on every setpoint, until the decision after the feed's first update
    steps = f.steps_between(t_cut + EPS)
    lost = next(s.t_s for s in steps if s.feed_lost)
    assert last + FEED_STALE_S < lost <= last + FEED_STALE_S + f.frame_s + EPS
    back = next(t for t, u in updates if u != last)  # the frame the feed came back in
    assert all(s.feed_lost for s in steps if lost <= s.t_s <= back)
    lifted = next(s.t_s for s in steps if s.t_s > back)
    assert not any(s.feed_lost for s in steps if s.t_s >= lifted)
    assert lifted - back <= f.frame_s + EPS
    assert back - t_back <= 0.5
    capped = f.setpoints(lost, t_back + EPS)
    assert len(capped) > 20
    assert max(hspeed(s.msg) for s in capped) <= CAP_MPS + 1e-6
    assert not any(is_brake(s.msg) for s in capped)  # it creeps on: no brake
    assert core.control.stats.capped > 0
    before = f.setpoints(t_cut - 1.0, t_cut + EPS)
    assert max(hspeed(s.msg) for s in before) > CAP_MPS + 0.5
    after = f.setpoints(lifted, t_end + EPS)
    assert max(hspeed(s.msg) for s in after) > CAP_MPS + 0.5

    # logged once as it started, once as it ended
    lost_logs = [r for r in caplog.records[since:] if "obstacle feed lost" in r.getMessage()]
    assert len(lost_logs) == 1
    assert lost_logs[0].levelname == "WARNING"
    assert len(_messages(caplog, "speed cap lifted", since)) == 1


PX4_LOITER = 4 << 16 | 3 << 24  # AUTO.LOITER: what "Hold" is on PX4
DO_SET_MODE = 176


def _set_mode(main: int, sub: int = 0):
    return build_message(
        "COMMAND_LONG", target_system=1, target_component=1, command=DO_SET_MODE,
        confirmation=0, param1=1.0, param2=float(main), param3=float(sub),
        param4=0.0, param5=0.0, param6=0.0, param7=0.0,
    )  # fmt: skip


def test_a_takeover_is_respected_with_keepalive_brakes_and_the_hand_back_followed():
    """tests/e2e/test_handback.py, in memory: the pilot's HOLD (from a ground station's
    link) stops the commanding but not the keep-alive brakes (PX4 refuses OFFBOARD without
    fresh setpoints); the companion never asks for its mode back, nor brakes the vehicle
    when it stops; OFFBOARD from the pilot again: it follows, and flies the path on."""
    f = _cruising(gcs=True)
    core = f.core

    def mode() -> int:
        return int(f.vehicle.heartbeats[-1].msg.custom_mode)

    assert mode() == PX4_OFFBOARD
    f.gcs_send(_set_mode(4, 3))  # the pilot: Hold
    t_hold = f.run_until(lambda: mode() == PX4_LOITER, 2, "HOLD")
    f.run_until(lambda: core.engage.state is EngageState.HELD, 2, "the takeover seen")
    f.run(1.5)  # the companion must not take it back by itself
    assert mode() == PX4_LOITER
    assert core.engage.state is EngageState.HELD
    assert f.stop() == []  # stopping while the pilot has it: no brake of ours
    f.gcs_send(_set_mode(6))  # the pilot hands it back: OFFBOARD
    t_back = f.run_until(lambda: mode() == PX4_OFFBOARD, 2, "OFFBOARD again")
    f.run(2.0)
    t_end = f.t_s

    events = core.stats.engage_events
    assert sum("text='engaged'" in e for e in events) == 1  # it never asked again itself
    assert any("re-engaged: back in the companion's mode" in e for e in events)
    assert core.engage.engaged
    assert all(h.msg.custom_mode == PX4_OFFBOARD for h in f.vehicle.heartbeats if h.t_s >= t_back)
    held = f.setpoints(t_hold + 0.3, t_back - 0.1)
    # held: keep-alive brakes, at the control rate (PX4 wants more than 2 Hz)
    assert len(held) > 10
    assert all(is_brake(s.msg) for s in held)
    after = f.setpoints(t_back + 0.5, t_end + EPS)
    assert after
    assert not any(is_brake(s.msg) for s in after)
    assert max(s.msg.vx for s in after) > 1.0
    sent_modes = [
        s for s in f.sent
        if s.t_s >= t_hold and s.msg.get_type() == "COMMAND_LONG" and s.msg.command == DO_SET_MODE
    ]  # fmt: skip
    assert sent_modes == []


# ---------------------------------------------------------------------------- stopping
def test_stop_brakes_three_times_after_streaming_and_not_before():
    f = CoreFlight("crossing", start_on_ground=False)
    assert f.stop() == []  # nothing heard yet
    f.run(0.1)
    assert not f.core.engage.should_stream()
    assert f.stop() == []  # not streaming yet: nothing to hold
    assert f.core.stats.brakes == 0
    f.run_until(lambda: f.cruising(2.0), 10, "cruising along the path")
    stamp = f.vehicle.positions[-1].msg.time_boot_ms
    brakes = f.stop()
    assert len(brakes) == 3
    assert all(is_brake(s.msg) for s in brakes)
    assert {s.msg.time_boot_ms for s in brakes} == {stamp}  # the last position heard
    assert f.core.stats.brakes == 1


# ---------------------------------------------------------------------------- records
def test_the_diagnostics_records_go_with_the_sent_fpid_ka_or_not_at_all():
    f = _cruising(recording=True)
    core = f.core
    out = core.step(f.t_s)  # a watchdog's step: no new position, a repeat
    ka = [m for m in out if m.get_type() == "NAMED_VALUE_FLOAT"]
    assert [m.name for m in ka] == ["FPID_KA"]
    # not sent (the link is down): FPID_KB..FPID_EM dropped with it, not kept for later
    assert not [m for m in _decode(core.records(sent=False)) if m.get_type() == "NAMED_VALUE_FLOAT"]
    assert not [m for m in _decode(core.records(sent=True)) if m.get_type() == "NAMED_VALUE_FLOAT"]
    out = core.step(f.t_s)
    ka_msg = next(m for m in out if m.get_type() == "NAMED_VALUE_FLOAT")
    diag = [m for m in _decode(core.records(sent=True)) if m.get_type() == "NAMED_VALUE_FLOAT"]
    assert [m.name for m in diag] == list(DIAGNOSTIC_NAMES[1:])
    assert {m.time_boot_ms for m in diag} == {ka_msg.time_boot_ms}
    assert {m.get_srcComponent() for m in diag} == {RECORDER_COMPONENT_ID}
    assert [m.value for m in diag] == pytest.approx(list(core.gains()[1:]), rel=1e-6)
    # the flight recorded them after every step that sent an FPID_KA
    names = [
        m.name for m in _decode([r for _, r in f.records]) if m.get_type() == "NAMED_VALUE_FLOAT"
    ]
    sent_ka = [s for s in f.sent if s.msg.get_type() == "NAMED_VALUE_FLOAT"]
    assert {s.msg.name for s in sent_ka} == {"FPID_KA"}
    assert names.count("FPID_KB") == names.count("FPID_EM") == len(sent_ka) > 100


def test_the_obstacle_record_is_rate_limited():
    hz = RecordConfig().obstacles_hz  # 5 Hz
    f = _cruising(recording=True)
    start = len(f.records)
    f.run(3.0)
    msgs = _decode([r for _, r in f.records[start:]])
    # each snapshot: FPID_OBN, then a STATUSTEXT per obstacle id never recorded before
    snaps: list[tuple[int, bool]] = []  # (time_boot_ms, announced new ids)
    for m in msgs:
        if m.get_type() == "NAMED_VALUE_INT" and m.name == OBSTACLE_COUNT_NAME:
            snaps.append((int(m.time_boot_ms), False))
        elif m.get_type() == "STATUSTEXT" and m.text.startswith(OBSTACLE_STATUS_PREFIX):
            snaps[-1] = (snaps[-1][0], True)
    assert len(snaps) >= 0.9 * 3.0 * hz  # the movers change the set every plan
    for (a, _), (b, new) in itertools.pairwise(snaps):
        assert new or b - a >= 1000.0 / hz - 1e-6, (a, b)
    assert len(snaps) <= 3.0 * hz + 1 + sum(new for _, new in snaps)
    reader = ObstacleRecordReader()
    got = [s for m in msgs if (s := reader.feed(m)) is not None]
    assert len(got) == len(snaps)
    assert reader.incomplete == 0
    # not recording (no tlog): no obstacle record at all
    f.core.recording = False
    f.core.step(f.t_s)
    assert not [m for m in _decode(f.core.records(sent=True)) if m.get_type() == "NAMED_VALUE_INT"]


def test_the_mqtt_feeds_are_recorded_exactly_marker_first_data_after_the_next_step():
    f = _cruising(recording=True, mqtt=True, mavlink_obstacles=False)
    assert f.payloads
    # at exit, the data still waiting (the service writes it before closing the tlog)
    f.records.extend((math.inf, r) for r in f.core.feed_frames())
    msgs = _decode([r for _, r in f.records])
    reader = FeedRecordReader()
    marks = []
    for i, m in enumerate(msgs):
        if m.get_type() == "TUNNEL" and (mark := reader.feed(m, i, 0)) is not None:
            marks.append(mark)
    assert reader.problems == {}
    # every payload applied, in order, exactly, with the clock it was applied with
    assert [m.payload() for m in marks] == [raw for _, raw in f.payloads]
    assert [m.number for m in marks] == list(range(len(f.payloads)))
    assert [m.now_s for m in marks] == [t for t, _ in f.payloads]
    taken = [m.taken_in for m in marks]
    assert taken == sorted(taken)
    assert taken[-1] <= f.core.stats.messages_in
    # the marker at once, the data with the records of the next step (off the hot path)
    data_times: dict[int, list[float]] = {}
    for (t, _), m in zip(f.records, msgs, strict=True):
        if m.get_type() == "TUNNEL" and m.payload_type == FEED_DATA:
            data_times.setdefault(int.from_bytes(bytes(m.payload[:4]), "little"), []).append(t)
    assert sorted(data_times) == [m.number for m in marks]
    for mark, (t, _) in zip(marks, f.payloads, strict=True):
        assert min(data_times[mark.number]) > t


def test_feed_marks_flush_their_data_when_too_many_wait_and_big_payloads_are_not_kept():
    core = CompanionCore(flight_config(), load_scenario("crossing").mission())
    raws = [b'{"feed": %d}' % i for i in range(65)]
    frames: list[bytes] = []
    for i, raw in enumerate(raws[:64]):
        marker = core.feed_mark(raw, float(i))
        assert len(marker) == 1  # the marker only: its data waits for the next records()
        frames += marker
    flushed = core.feed_mark(raws[64], 64.0)  # the 65th waiting: their data comes too
    assert len(flushed) > 1
    frames += flushed
    assert core.feed_frames() == []
    assert core.records(sent=True) == []
    reader = FeedRecordReader()
    marks = [mk for i, m in enumerate(_decode(frames)) if (mk := reader.feed(m, i, 0))]
    assert reader.problems == {}
    assert [m.payload() for m in marks] == raws
    assert [m.now_s for m in marks] == [float(i) for i in range(65)]

    # over the schema's size limit: marked as such, never kept
    big = b"x" * (MAX_PAYLOAD_BYTES + 1)
    frames = core.feed_mark(big, 65.0)
    assert len(frames) == 1
    (mark,) = [mk for i, m in enumerate(_decode(frames)) if (mk := reader.feed(m, i, 0))]
    assert mark.flags & FLAG_TOO_LARGE
    assert mark.size == len(big)
    assert mark.payload() is FeedProblem.NOT_RECORDED
    assert core.feed_frames() == []

    # what waits at exit comes with feed_frames(), once
    frames = core.feed_mark(raws[0], 66.0)
    frames += core.feed_frames()
    assert len(frames) > 1
    assert core.feed_frames() == []
    (mark,) = [mk for i, m in enumerate(_decode(frames)) if (mk := reader.feed(m, i, 0))]
    assert mark.payload() == raws[0]
