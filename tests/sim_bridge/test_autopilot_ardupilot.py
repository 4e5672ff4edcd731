"""The ArduPilot (ArduCopter) personality, sans-IO: messages in, messages out, simulated time."""

from __future__ import annotations

import itertools
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim_bridge.autopilot.ardupilot import (
    FLIGHT_SW_VERSION,
    ArduPilotPersonality,
    GuidedSub,
    RtlStage,
)
from tests.sim_bridge.autopilot_harness import GCS_LINK, OFFBOARD_LINK, Harness

ACCEPTED = mav.MAV_RESULT_ACCEPTED
FAILED = mav.MAV_RESULT_FAILED
DENIED = mav.MAV_RESULT_DENIED
NAN = math.nan
GUIDED, LOITER, RTL, LAND, BRAKE = 4, 5, 6, 9, 17
SET_MODE, ARM, TAKEOFF, CMD_RTL, CMD_LAND = 176, 400, 22, 20, 21
LOCAL_NED = mav.MAV_FRAME_LOCAL_NED
POS_ONLY = 0b1101_1111_1000  # velocity, acceleration, yaw, yaw rate ignored
VEL_ONLY = 0b1101_1100_0111  # position, acceleration, yaw, yaw rate ignored
POS_YAW = 0b1001_1111_1000  # position and yaw
YAW_BIT = 1 << 10


@pytest.fixture
def h() -> Harness:
    return Harness(ArduPilotPersonality)


def ap_of(h: Harness) -> ArduPilotPersonality:
    p = h.ap.personality
    assert isinstance(p, ArduPilotPersonality)
    return p


def alt(h: Harness) -> float:
    return -float(h.ap.state.position_ned_m[2])


def setpoint(
    h: Harness,
    mask: int,
    *,
    frame: int = LOCAL_NED,
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0),
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0),
    acc: tuple[float, float, float] = (0.0, 0.0, 0.0),
    yaw: float = 0.0,
    yaw_rate: float = 0.0,
) -> None:
    h.send(
        OFFBOARD_LINK,
        mav.MAVLink_set_position_target_local_ned_message(
            h.ap.time_boot_ms, 1, 1, frame, mask, *pos, *vel, *acc, yaw, yaw_rate
        ),
    )


def airborne(h: Harness, alt_m: float = 5.0) -> None:
    """GUIDED, armed once the EKF is ready, NAV_TAKEOFF to ``alt_m``, settled there."""
    h.advance(4.5)  # the EKF is ready 4 s after boot
    assert h.command(SET_MODE, 1, GUIDED) == [ACCEPTED]
    assert h.command(ARM, 1) == [ACCEPTED]
    assert h.command(TAKEOFF, 0, 0, 0, NAN, NAN, NAN, alt_m) == [ACCEPTED]
    h.advance(9.0)
    assert alt(h) == pytest.approx(alt_m, abs=0.2)


def no_statustext_after(h: Harness, text: str) -> bool:
    texts = h.texts()
    return texts[texts.index(text) + 1 :] == []


def hold_then_speed(h: Harness, seconds: float) -> float:
    """Largest horizontal speed over ``seconds`` of holding (m/s)."""
    top = 0.0
    for _ in range(round(seconds / 0.1)):
        h.advance(0.1)
        v = h.ap.state.velocity_ned_mps
        top = max(top, math.hypot(v[0], v[1]))
    return top


# ----------------------------------------------------------------- identity and modes
def test_heartbeat_identity_boot_mode_and_base_mode(h):
    h.advance(1.05)
    hb = h.of("HEARTBEAT", GCS_LINK)
    assert len(hb) == 2  # 1 Hz (t = 0 and t = 1)
    assert (hb[0].type, hb[0].autopilot) == (
        mav.MAV_TYPE_QUADROTOR,
        mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
    )
    assert (hb[0].custom_mode, hb[0].base_mode) == (0, 81)  # STABILIZE, disarmed
    assert hb[0].system_status == mav.MAV_STATE_STANDBY
    before = len(hb)
    assert h.command(SET_MODE, 1, GUIDED) == [ACCEPTED]
    h.advance(0.02)
    fresh = h.of("HEARTBEAT", GCS_LINK)[before:]
    assert len(fresh) == 1  # the mode change sends a HEARTBEAT at once
    assert (fresh[0].custom_mode, fresh[0].base_mode) == (GUIDED, 89)
    airborne(h)
    h.advance(1.0)
    last = h.of("HEARTBEAT")[-1]
    assert (last.custom_mode, last.base_mode) == (GUIDED, 217)
    assert last.system_status == mav.MAV_STATE_ACTIVE


def test_every_modelled_mode_number_is_the_custom_mode(h):
    for mode in (2, 3, 4, 5, 6, 9, 16, 17, 0):
        assert h.command(SET_MODE, 1, mode) == [ACCEPTED]
        h.advance(0.02)
        assert h.of("HEARTBEAT")[-1].custom_mode == mode
    assert h.command(SET_MODE, 1, 8) == [FAILED]  # not a Copter mode
    assert h.texts()[-1] == "No such mode 8"
    assert h.command(SET_MODE, 0, GUIDED) == [DENIED]  # no custom-mode flag
    assert h.command(SET_MODE, 1, 256 + GUIDED) == [ACCEPTED]  # set_mode(uint8_t)
    assert ap_of(h).mode == GUIDED


def test_legacy_set_mode_message_is_acked_as_command_11(h):
    h.send(GCS_LINK, mav.MAVLink_set_mode_message(1, 1, LOITER))
    acks = h.of("COMMAND_ACK", GCS_LINK)
    assert [(a.command, a.result) for a in acks] == [(11, ACCEPTED)]
    assert ap_of(h).mode == LOITER
    h.send(GCS_LINK, mav.MAVLink_set_mode_message(1, 1, 42))
    assert h.of("COMMAND_ACK", GCS_LINK)[-1].result == FAILED


def test_guided_needs_no_setpoint_stream_but_a_position_when_armed(h):
    assert h.command(SET_MODE, 1, GUIDED) == [ACCEPTED]  # t = 0: no EKF, no stream
    assert h.of("SET_POSITION_TARGET_LOCAL_NED") == []
    assert h.command(SET_MODE, 1, 0) == [ACCEPTED]
    assert h.command(ARM, 1) == [ACCEPTED]  # STABILIZE needs no position
    assert h.command(SET_MODE, 1, GUIDED) == [FAILED]  # armed: needs the EKF
    assert h.texts()[-1] == "Mode change to GUIDED failed: requires position"
    h.advance(4.5)
    assert h.command(SET_MODE, 1, GUIDED) == [ACCEPTED]


def test_same_mode_again_is_accepted_and_restarts_nothing(h):
    airborne(h)
    setpoint(h, VEL_ONLY, vel=(1.0, 0.0, 0.0))
    assert h.command(SET_MODE, 1, GUIDED) == [ACCEPTED]
    assert ap_of(h).guided.vel_mps == (1.0, 0.0, 0.0)  # not re-initialised


# ----------------------------------------------------------------- arming
def test_arming_is_refused_with_prearm_text_until_the_ekf_is_ready(h):
    h.command(SET_MODE, 1, GUIDED)
    h.advance(1.0)
    assert h.command(ARM, 1) == [FAILED]
    assert h.texts()[-1] == "PreArm: Need Position Estimate"
    assert h.command(ARM, 1, 2989) == [FAILED]  # forced: still a mandatory check
    assert not h.ap.armed
    h.advance(3.5)
    assert "EKF3 IMU0 is using GPS" in h.texts()
    assert h.command(ARM, 1) == [ACCEPTED]
    assert h.ap.armed
    assert h.texts()[-1] == "Arming motors"


def test_modes_that_are_not_armable_unless_forced(h):
    h.advance(4.5)
    for mode in (RTL, LAND, BRAKE):
        h.command(SET_MODE, 1, mode)
        assert h.command(ARM, 1) == [FAILED]
        assert h.texts()[-1] == "Arm: Mode not armable"
    assert h.command(ARM, 1, 2989) == [ACCEPTED]  # forced skips the arm checks


def test_disarm_in_the_air_is_refused_unless_forced(h):
    airborne(h)
    assert h.command(ARM, 0) == [FAILED]
    assert h.ap.armed
    assert h.command(ARM, 0, 21196) == [ACCEPTED]
    assert not h.ap.armed
    assert h.texts()[-1] == "Disarming motors"


def test_armed_on_the_ground_disarms_after_disarm_delay(h):
    h.advance(4.5)
    h.command(SET_MODE, 1, GUIDED)
    h.command(ARM, 1)
    t_arm = h.ap.t_s
    while h.ap.armed and h.ap.t_s < t_arm + 20.0:
        h.advance(0.1)
    assert h.ap.t_s - t_arm == pytest.approx(10.0, abs=0.15)  # DISARM_DELAY 10 s


# ----------------------------------------------------------------- takeoff
def test_takeoff_flow_reaches_the_altitude_and_holds(h):
    h.advance(4.5)
    h.command(SET_MODE, 1, GUIDED)
    assert h.command(TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 6.0) == [FAILED]  # disarmed
    h.command(ARM, 1)
    assert h.command(TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 6.0) == [ACCEPTED]
    assert ap_of(h).guided.sub is GuidedSub.TAKEOFF
    h.advance(1.5)
    assert alt(h) < 0.05  # the arming delay: 2 s before the motors spin up
    h.advance(9.0)
    assert alt(h) == pytest.approx(6.0, abs=0.15)
    assert hold_then_speed(h, 3.0) < 0.1
    assert alt(h) == pytest.approx(6.0, abs=0.1)
    assert h.command(TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 9.0) == [FAILED]  # already flying


def test_takeoff_outside_a_takeoff_mode_is_refused(h):
    h.advance(4.5)
    h.command(ARM, 1)  # STABILIZE
    assert h.command(TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 5.0) == [FAILED]
    h.command(SET_MODE, 1, 2)  # ALT_HOLD: only if the pilot may navigate (param3 = 1)
    assert h.command(TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 5.0) == [FAILED]
    assert h.command(TAKEOFF, 0, 0, 1, NAN, NAN, NAN, 5.0) == [ACCEPTED]
    h.advance(10.0)
    assert alt(h) == pytest.approx(5.0, abs=0.4)


def test_setpoints_while_landed_do_nothing_and_abandon_a_takeoff(h):
    h.advance(4.5)
    h.command(SET_MODE, 1, GUIDED)
    h.command(ARM, 1)
    h.stream(3.0, (1.0, 0.5, -1.0))  # climb and fly: but landed
    assert ap_of(h).guided.sub is GuidedSub.VEL_ACCEL  # taken...
    assert abs(h.ap.state.position_ned_m).max() < 0.05  # ...but nothing moves
    assert h.command(ARM, 0) == [ACCEPTED]
    assert h.command(ARM, 1) == [ACCEPTED]
    assert h.command(TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 5.0) == [ACCEPTED]
    h.advance(0.5)
    h.stream(5.0, (1.0, 0.0, -1.0))  # before the takeoff lifted it (arming delay)
    assert alt(h) < 0.05  # the takeoff was abandoned
    assert abs(h.ap.state.position_ned_m).max() < 0.05
    assert h.ap.armed


# ----------------------------------------------------------------- setpoints
def test_velocity_stream_flies_the_vehicle(h):
    airborne(h)
    h.stream(4.0, (2.0, -1.0, 0.0))
    v = h.ap.state.velocity_ned_mps
    assert v[0] == pytest.approx(2.0, abs=0.15)
    assert v[1] == pytest.approx(-1.0, abs=0.15)
    assert alt(h) == pytest.approx(5.0, abs=0.3)


def test_stream_stop_brakes_after_guid_timeout_and_holds(h):
    airborne(h)
    h.stream(3.0, (2.0, 0.0, 0.0))
    last = ap_of(h).guided.updated_s
    while not h.ap.nav.setpoint.hold and h.ap.t_s < last + 10.0:
        h.advance(0.01)
    assert 3.0 < h.ap.t_s - last <= 3.02  # GUID_TIMEOUT 3 s, checked every tick
    assert h.ap.state.velocity_ned_mps[0] > 1.9  # still flying at the moment it brakes
    h.advance(3.0)
    p_stop = h.ap.state.position_ned_m.copy()
    assert hold_then_speed(h, 5.0) < 0.15  # stopped, and holds
    assert abs(h.ap.state.position_ned_m - p_stop).max() < 0.2


def test_guid_timeout_is_a_parameter(h):
    airborne(h)
    h.send(GCS_LINK, mav.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", 1.0, 9))
    h.stream(2.0, (1.5, 0.0, 0.0))
    last = ap_of(h).guided.updated_s
    while not h.ap.nav.setpoint.hold and h.ap.t_s < last + 10.0:
        h.advance(0.01)
    assert 1.0 < h.ap.t_s - last <= 1.02


def test_position_targets_do_not_time_out(h):
    airborne(h)
    setpoint(h, POS_ONLY, pos=(4.0, 0.0, -5.0))
    h.advance(10.0)
    assert h.ap.state.position_ned_m[0] == pytest.approx(4.0, abs=0.15)
    assert ap_of(h).guided.sub is GuidedSub.POS


def test_ignore_bits_are_read_per_group(h):
    airborne(h)
    h.stream(2.0, (2.0, 0.0, 0.0))
    # x and y of the position group used, z ignored: the group is ignored, nothing is left
    setpoint(h, POS_ONLY | 0b100, pos=(0.0, 0.0, -5.0))
    assert h.ap.nav.setpoint.hold  # invalid: stop and hold
    assert ap_of(h).guided.vel_mps == (0.0, 0.0, 0.0)
    h.advance(2.0)
    assert hold_then_speed(h, 3.0) < 0.15
    # a partial velocity group alone is invalid too
    h.stream(2.0, (1.5, 0.0, 0.0))
    setpoint(h, VEL_ONLY | 0b100000, vel=(1.5, 0.0, 0.0))
    assert h.ap.nav.setpoint.hold
    # a partial position group with a whole velocity group: velocity only, position dropped
    setpoint(h, 0b1101_1100_0100, pos=(50.0, 50.0, -5.0), vel=(0.0, 1.0, 0.0))
    assert ap_of(h).guided.sub is GuidedSub.VEL_ACCEL
    h.stream(3.0, (0.0, 1.0, 0.0))
    assert h.ap.state.velocity_ned_mps[1] == pytest.approx(1.0, abs=0.15)
    assert no_statustext_after(h, "Arming motors")


def test_invalid_setpoints_stop_the_vehicle_silently(h):
    airborne(h)
    bad = [
        {"mask": VEL_ONLY, "frame": mav.MAV_FRAME_GLOBAL, "vel": (2.0, 0.0, 0.0)},  # frame
        {"mask": VEL_ONLY, "vel": (NAN, 0.0, 0.0)},  # NaN velocity
        {"mask": VEL_ONLY, "vel": (1001.0, 0.0, 0.0)},  # insane velocity
        {"mask": 0x200 | 0xC3F, "acc": (1.0, 0.0, 0.0)},  # force
        {"mask": 0xFFF & ~YAW_BIT},  # a yaw but no group
        {"mask": 0b1100_0011_1000, "pos": (1.0, 1.0, -5.0), "acc": (1.0, 0.0, 0.0)},  # pos+acc
    ]
    for kwargs in bad:
        h.stream(1.0, (2.0, 0.0, 0.0))
        assert not h.ap.nav.setpoint.hold
        setpoint(h, **kwargs)
        assert h.ap.nav.setpoint.hold, kwargs
        assert ap_of(h).guided.sub is GuidedSub.VEL_ACCEL
    assert no_statustext_after(h, "Arming motors")
    h.advance(3.0)
    assert hold_then_speed(h, 2.0) < 0.15


def test_offset_frames_are_relative_to_the_vehicle(h):
    airborne(h)
    setpoint(h, POS_ONLY, pos=(3.0, 2.0, -5.0))
    h.advance(8.0)
    here = h.ap.state.position_ned_m.copy()
    setpoint(h, POS_ONLY, frame=mav.MAV_FRAME_LOCAL_OFFSET_NED, pos=(2.0, -1.0, -1.0))
    target = ap_of(h).guided.pos_m
    assert target == pytest.approx((here[0] + 2.0, here[1] - 1.0, here[2] - 1.0))
    h.advance(8.0)
    assert h.ap.state.position_ned_m == pytest.approx(target, abs=0.15)
    pt_id = mav.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
    assert h.command(512, pt_id) == [ACCEPTED]
    pt = h.of("POSITION_TARGET_LOCAL_NED")[-1]
    assert pt.coordinate_frame == LOCAL_NED  # reported in LOCAL_NED, absolute
    assert (pt.x, pt.y, pt.z) == pytest.approx(target, abs=1e-4)
    assert pt.type_mask == POS_ONLY


def test_body_frames_rotate_with_yaw(h):
    airborne(h)
    for _ in range(60):  # face east
        setpoint(h, POS_YAW, pos=(0.0, 0.0, -5.0), yaw=math.pi / 2)
        h.advance(0.1)
    _, _, yaw = h.ap.euler()
    assert yaw == pytest.approx(math.pi / 2, abs=0.05)
    here = h.ap.state.position_ned_m.copy()
    setpoint(h, POS_YAW, frame=mav.MAV_FRAME_BODY_OFFSET_NED, pos=(3.0, 0.0, 0.0))
    target = ap_of(h).guided.pos_m  # 3 m forward = 3 m east, yaw relative: keep the heading
    assert target == pytest.approx((here[0], here[1] + 3.0, here[2]), abs=0.05)
    assert ap_of(h).guided.yaw_rad == pytest.approx(yaw)
    h.advance(8.0)
    assert h.ap.state.position_ned_m == pytest.approx(target, abs=0.15)
    for _ in range(80):  # BODY_NED velocity: forward (east) and right (south), same heading
        setpoint(h, VEL_ONLY & ~YAW_BIT, frame=mav.MAV_FRAME_BODY_NED, vel=(1.5, 0.8, 0.0))
        h.advance(0.05)
    v = h.ap.state.velocity_ned_mps
    assert (v[0], v[1]) == pytest.approx((-0.8, 1.5), abs=0.15)


def test_without_a_yaw_the_nose_turns_into_the_direction_of_travel(h):
    airborne(h)
    h.stream(6.0, (0.0, 2.0, 0.0))  # east, yaw ignored
    _, _, yaw = h.ap.euler()
    assert yaw == pytest.approx(math.pi / 2, abs=0.1)  # WP_YAW_BEHAVIOR 2
    h.send(GCS_LINK, mav.MAVLink_param_set_message(1, 1, b"WP_YAW_BEHAVIOR", 0.0, 2))
    h.stream(6.0, (2.0, 0.0, 0.0))  # north, the nose stays east
    _, _, yaw = h.ap.euler()
    assert yaw == pytest.approx(math.pi / 2, abs=0.1)


def test_setpoints_are_ignored_outside_guided(h):
    airborne(h)
    assert h.command(SET_MODE, 1, LOITER) == [ACCEPTED]
    h.stream(3.0, (2.0, 0.0, 0.0))
    assert hold_then_speed(h, 1.0) < 0.15
    assert ap_of(h).guided.vel_mps == (0.0, 0.0, 0.0)
    h.command(SET_MODE, 1, GUIDED)
    h.stream(3.0, (2.0, 0.0, 0.0))
    assert h.ap.state.velocity_ned_mps[0] == pytest.approx(2.0, abs=0.15)


# ----------------------------------------------------------------- telemetry
def test_nothing_but_heartbeat_unless_asked(h):
    h.advance(20.0)
    for link in (GCS_LINK, OFFBOARD_LINK):
        counts: dict[str, int] = {}
        for m in (m for _, lk, m in h.log if lk == link):
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        assert set(counts) == {"HEARTBEAT", "STATUSTEXT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN"}
        assert counts["HEARTBEAT"] == 21  # 1 Hz, t = 0 ... 20
        assert counts["HOME_POSITION"] == counts["GPS_GLOBAL_ORIGIN"] == 1  # once, EKF ready
    home = h.of("HOME_POSITION", OFFBOARD_LINK)[0]
    assert home.latitude == round(h.ap.config.home.latitude_deg * 1e7)
    assert h.texts(OFFBOARD_LINK) == h.texts(GCS_LINK)  # STATUSTEXT to every link
    assert h.command(512, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED) == [ACCEPTED]
    assert len(h.of("LOCAL_POSITION_NED")) == 1


def test_no_local_position_before_the_ekf_origin(h):
    assert h.command(512, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED) == [ACCEPTED]
    assert h.command(512, mav.MAVLINK_MSG_ID_HOME_POSITION) == [ACCEPTED]
    assert h.of("LOCAL_POSITION_NED") == h.of("HOME_POSITION") == []
    assert h.command(512, mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT) == [ACCEPTED]
    assert not h.of("EKF_STATUS_REPORT")[-1].flags & mav.EKF_POS_HORIZ_ABS
    h.advance(4.5)
    h.command(512, mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT)
    assert h.of("EKF_STATUS_REPORT")[-1].flags & mav.EKF_POS_HORIZ_ABS


def request_stream(h: Harness, stream: int, rate_hz: int, start: int = 1) -> None:
    h.send(OFFBOARD_LINK, mav.MAVLink_request_data_stream_message(1, 1, stream, rate_hz, start))


def count_since(h: Harness, name: str, t0: float, link: int = OFFBOARD_LINK) -> int:
    return len(h.of(name, link, since=t0 + 1e-9))


def test_request_data_stream_sets_the_groups_on_its_link(h):
    h.advance(5.0)
    acks = len(h.of("COMMAND_ACK"))
    request_stream(h, mav.MAV_DATA_STREAM_POSITION, 10)
    request_stream(h, mav.MAV_DATA_STREAM_EXTRA1, 4)
    request_stream(h, mav.MAV_DATA_STREAM_EXTENDED_STATUS, 2)
    request_stream(h, mav.MAV_DATA_STREAM_EXTRA3, 1)
    assert len(h.of("COMMAND_ACK")) == acks  # no ACK for REQUEST_DATA_STREAM
    t0 = h.ap.t_s
    h.advance(2.0)
    expected = {
        "GLOBAL_POSITION_INT": 20,
        "LOCAL_POSITION_NED": 20,
        "ATTITUDE": 8,
        "SYS_STATUS": 4,
        "GPS_RAW_INT": 4,
        "WIND": 2,
        "BATTERY_STATUS": 2,
        "EKF_STATUS_REPORT": 2,
        "SYSTEM_TIME": 2,
    }
    for name, n in expected.items():
        assert count_since(h, name, t0) in (n, n + 1), name
        assert count_since(h, name, t0, GCS_LINK) == 0, name  # only the link that asked
    assert count_since(h, "VFR_HUD", t0) == 0  # EXTRA2 not asked
    request_stream(h, mav.MAV_DATA_STREAM_POSITION, 0, start=0)
    t1 = h.ap.t_s
    h.advance(1.0)
    assert count_since(h, "GLOBAL_POSITION_INT", t1) == 0
    assert count_since(h, "ATTITUDE", t1) in (4, 5)
    request_stream(h, mav.MAV_DATA_STREAM_ALL, 2)
    t2 = h.ap.t_s
    h.advance(1.0)
    for name in ("VFR_HUD", "GLOBAL_POSITION_INT", "ATTITUDE", "WIND"):
        assert count_since(h, name, t2) in (2, 3), name


def test_set_message_interval_rates_and_default(h):
    h.advance(5.0)
    lp = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert h.command(511, lp, 20_000, link=OFFBOARD_LINK) == [ACCEPTED]
    t0 = h.ap.t_s
    h.advance(2.0)
    on = h.of("LOCAL_POSITION_NED", OFFBOARD_LINK, since=t0 + 1e-9)
    assert len(on) in (100, 101)  # 50 Hz
    assert all(b.time_boot_ms - a.time_boot_ms == 20 for a, b in itertools.pairwise(on[1:]))
    assert count_since(h, "LOCAL_POSITION_NED", t0, GCS_LINK) == 0
    h.command(511, lp, 0, link=OFFBOARD_LINK)  # back to the default: the stream rate, 0
    t1 = h.ap.t_s
    h.advance(1.0)
    assert count_since(h, "LOCAL_POSITION_NED", t1) == 0
    request_stream(h, mav.MAV_DATA_STREAM_POSITION, 5)
    h.command(511, lp, 100_000, link=OFFBOARD_LINK)
    h.command(511, lp, 0, link=OFFBOARD_LINK)  # default now: the POSITION group's 5 Hz
    t2 = h.ap.t_s
    h.advance(2.0)
    assert count_since(h, "LOCAL_POSITION_NED", t2) in (10, 11)


def test_position_target_only_in_guided(h):
    h.advance(4.5)
    pt_id = mav.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
    assert h.command(511, pt_id, 100_000, link=OFFBOARD_LINK) == [ACCEPTED]
    h.advance(2.0)
    assert h.of("POSITION_TARGET_LOCAL_NED") == []  # STABILIZE
    airborne(h)
    h.stream(1.0, (1.0, 0.5, 0.0))
    pt = h.of("POSITION_TARGET_LOCAL_NED", OFFBOARD_LINK)[-1]
    assert pt.type_mask == 0xC07  # VelAccel: velocity and acceleration
    assert (pt.vx, pt.vy, pt.vz) == pytest.approx((1.0, 0.5, 0.0))
    h.command(SET_MODE, 1, LOITER)
    t0 = h.ap.t_s
    h.advance(2.0)
    assert h.of("POSITION_TARGET_LOCAL_NED", since=t0 + 0.02) == []


def test_parameters_are_c_cast_with_ardupilot_names_types_and_units(h):
    h.send(GCS_LINK, mav.MAVLink_param_request_list_message(1, 1))
    values = {v.param_id: v for v in h.of("PARAM_VALUE")}
    assert all(v.param_count == len(values) for v in values.values())
    assert values["SYSID_THISMAV"].param_value == 1.0  # cast, not the int's bits
    assert values["SYSID_THISMAV"].param_type == mav.MAV_PARAM_TYPE_INT16
    assert values["RTL_ALT"].param_value == 1500.0  # cm
    assert values["RTL_ALT"].param_type == mav.MAV_PARAM_TYPE_INT32
    assert values["GUID_TIMEOUT"].param_value == pytest.approx(3.0)
    assert values["GUID_TIMEOUT"].param_type == mav.MAV_PARAM_TYPE_REAL32
    assert values["DISARM_DELAY"].param_type == mav.MAV_PARAM_TYPE_INT8
    assert values["WPNAV_SPEED"].param_value == 1000.0  # cm/s
    h.send(GCS_LINK, mav.MAVLink_param_set_message(1, 1, b"RTL_ALT", 2500.0, 6))
    assert h.of("PARAM_VALUE")[-1].param_value == 2500.0
    assert h.ap.param_store.get("RTL_ALT") == 2500
    h.send(GCS_LINK, mav.MAVLink_param_set_message(1, 1, b"DISARM_DELAY", 300.0, 2))
    assert h.of("PARAM_VALUE")[-1].param_value == 10.0  # not an int8: unchanged
    assert h.command(512, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == [ACCEPTED]
    assert h.command(520, 1) == [ACCEPTED]
    av = h.of("AUTOPILOT_VERSION")
    assert len(av) == 2
    caps = av[0].capabilities
    assert caps & mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert not caps & mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert caps & mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert av[0].flight_sw_version == FLIGHT_SW_VERSION
    assert av[0].flight_sw_version >> 16 == 0x0405  # 4.5.x


# ----------------------------------------------------------------- RTL, LAND, BRAKE, failsafe
def test_rtl_climbs_to_rtl_alt_brings_it_home_loiters_and_lands(h):
    airborne(h)
    setpoint(h, POS_ONLY, pos=(25.0, -10.0, -5.0))
    h.advance(12.0)
    assert h.command(CMD_RTL) == [ACCEPTED]
    h.advance(0.05)
    assert h.of("HEARTBEAT")[-1].custom_mode == RTL
    top = 0.0
    loiter_s = 0.0
    while h.ap.armed and h.ap.t_s < 120.0:
        h.advance(0.1)
        top = max(top, alt(h))
        if ap_of(h).rtl_stage is RtlStage.LOITER:
            loiter_s += 0.1
            assert math.hypot(*h.ap.state.position_ned_m[:2]) < 1.0
    assert top == pytest.approx(15.0, abs=0.3)  # RTL_ALT 1500 cm
    assert loiter_s == pytest.approx(5.0, abs=0.15)  # RTL_LOIT_TIME 5000 ms
    assert not h.ap.armed
    assert h.ap.state.landed
    assert math.hypot(*h.ap.state.position_ned_m[:2]) < 0.5
    assert h.of("HEARTBEAT")[-1].custom_mode == RTL  # it stays in RTL, disarmed


def test_rtl_alt_final_holds_instead_of_landing(h):
    airborne(h)
    for name, value in ((b"RTL_ALT_FINAL", 300.0), (b"RTL_LOIT_TIME", 0.0)):
        h.send(GCS_LINK, mav.MAVLink_param_set_message(1, 1, name, value, 6))
    h.command(CMD_RTL)
    h.advance(40.0)
    assert h.ap.armed
    assert alt(h) == pytest.approx(3.0, abs=0.15)
    assert ap_of(h).rtl_stage is RtlStage.FINAL


def test_land_descends_slowly_near_the_ground_and_disarms(h):
    airborne(h, alt_m=12.0)
    assert h.command(CMD_LAND) == [ACCEPTED]
    assert ap_of(h).mode == LAND
    h.advance(1.0)
    assert h.ap.state.velocity_ned_mps[2] == pytest.approx(1.5, abs=0.1)  # WPNAV_SPEED_DN
    while alt(h) > 5.0:
        h.advance(0.1)
    h.advance(1.0)
    assert h.ap.state.velocity_ned_mps[2] == pytest.approx(0.5, abs=0.05)  # LAND_SPEED
    while h.ap.armed and h.ap.t_s < 60.0:
        h.advance(0.1)
    assert h.ap.state.landed
    assert "Disarming motors" in h.texts()


def test_brake_stops_short_and_holds(h):
    airborne(h)
    h.stream(4.0, (4.0, 0.0, 0.0))
    x0 = float(h.ap.state.position_ned_m[0])
    assert h.command(SET_MODE, 1, BRAKE) == [ACCEPTED]
    h.advance(4.0)
    assert float(h.ap.state.position_ned_m[0]) - x0 < 3.0  # v^2 / 2a at 7.5 m/s^2 ~ 1.1 m
    assert hold_then_speed(h, 3.0) < 0.15


def test_gcs_failsafe_returns_home_when_the_gcs_goes_quiet(h):
    h.send(GCS_LINK, mav.MAVLink_param_set_message(1, 1, b"FS_GCS_ENABLE", 1.0, 2))
    gcs_hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, 8, 0, 0, 0, 3)
    h.advance(4.5)
    h.command(SET_MODE, 1, GUIDED)
    h.command(ARM, 1)
    h.command(TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 5.0)
    for _ in range(9):
        h.send(GCS_LINK, gcs_hb)
        h.advance(1.0)
    last = ap_of(h).gcs_seen_s
    assert last is not None
    assert ap_of(h).mode == GUIDED
    while ap_of(h).mode == GUIDED and h.ap.t_s < last + 10.0:
        h.advance(0.1)
    assert h.ap.t_s - last == pytest.approx(5.0, abs=0.15)  # FS_GCS_TIMEOUT 5 s
    assert ap_of(h).mode == RTL
    assert "GCS Failsafe" in h.texts()
    h.advance(0.5)
    assert h.of("HEARTBEAT")[-1].system_status == mav.MAV_STATE_CRITICAL
    h.send(GCS_LINK, gcs_hb)
    h.advance(0.1)
    assert h.texts()[-1] == "GCS Failsafe Cleared"


def test_runs_are_deterministic():
    def run() -> list[bytes]:
        h = Harness(ArduPilotPersonality)
        airborne(h)
        request_stream(h, mav.MAV_DATA_STREAM_ALL, 4)
        h.stream(3.0, (1.0, 0.5, -0.2))
        h.advance(4.0)  # and the timeout
        packer = mav.MAVLink(None, 1, 1)
        return [m.pack(packer) for _, _, m in h.log]

    assert run() == run()
