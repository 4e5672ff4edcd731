"""The PX4 personality, sans-IO: messages in, messages out, simulated time, no sockets."""

from __future__ import annotations

import itertools
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim_bridge.autopilot.px4 import Px4Personality, px4_custom_mode
from tests.sim_bridge.autopilot_harness import GCS_LINK, OFFBOARD_LINK, Harness

ACCEPTED = mav.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mav.MAV_RESULT_TEMPORARILY_REJECTED
OFFBOARD = px4_custom_mode(6)
RTL = px4_custom_mode(4, 5)
LOITER = px4_custom_mode(4, 3)
NAN = math.nan


@pytest.fixture
def h() -> Harness:
    return Harness(Px4Personality)


def airborne(h: Harness, alt_m: float = 2.5) -> None:
    h.advance(4.5)  # pre-arm checks pass 4 s after boot
    assert h.command(400, 1, NAN) == [ACCEPTED]
    assert h.command(22, *([NAN] * 7)) == [ACCEPTED]
    h.advance(8.0)
    assert -h.ap.state.position_ned_m[2] == pytest.approx(alt_m, abs=0.35)


def test_heartbeat_identity_and_modes(h):
    h.advance(1.05)
    hb = h.of("HEARTBEAT", GCS_LINK)
    assert len(hb) == 2  # 1 Hz (t = 0 and t = 1)
    assert (hb[0].type, hb[0].autopilot, hb[0].base_mode) == (
        mav.MAV_TYPE_QUADROTOR,
        mav.MAV_AUTOPILOT_PX4,
        29,
    )
    assert hb[0].custom_mode == 3 << 16  # POSCTL
    assert OFFBOARD == 393216
    assert RTL == 84148224
    airborne(h)
    h.advance(1.0)
    assert h.of("HEARTBEAT")[-1].base_mode == 157
    assert h.of("HEARTBEAT")[-1].custom_mode == LOITER


def test_arming_is_denied_until_prearm_checks_pass(h):
    h.advance(1.0)
    assert h.command(400, 1, NAN) == [TEMP_REJECTED]
    assert "Arming denied" in h.texts()[-1]
    assert not h.ap.armed
    h.advance(3.5)
    assert h.command(400, 1, NAN) == [ACCEPTED]
    assert h.ap.armed


def test_force_arm_and_disarm_in_air(h):
    assert h.command(400, 1, 21196) == [ACCEPTED]  # forced: no pre-arm wait
    h.command(22, *([NAN] * 7))
    h.advance(6.0)
    assert h.command(400, 0, NAN) == [TEMP_REJECTED]  # in the air
    assert h.ap.armed
    assert h.command(400, 0, 21196) == [ACCEPTED]
    assert not h.ap.armed


def test_statustext_only_to_links_with_a_gcs_heartbeat(h):
    h.command(400, 1, NAN)
    assert h.texts(GCS_LINK)
    assert h.of("STATUSTEXT", OFFBOARD_LINK) == []


def test_do_set_mode_is_answered_twice_and_offboard_needs_fresh_setpoints(h):
    airborne(h)
    acks = h.command(176, 1, 6, 0)
    assert acks == [ACCEPTED, TEMP_REJECTED]  # receiver, then commander
    assert "Switching to Offboard is currently not available" in h.texts()
    h.stream(0.5)
    assert h.command(176, 1, 6, 0) == [ACCEPTED, ACCEPTED]
    h.stream(1.0)
    assert h.of("HEARTBEAT")[-1].custom_mode == OFFBOARD


def test_disarmed_offboard_is_accepted_but_arming_then_denied(h):
    h.advance(5.0)
    assert h.command(176, 1, 6, 0) == [ACCEPTED, ACCEPTED]
    assert h.command(400, 1, NAN) == [TEMP_REJECTED]
    assert "Arming denied: Resolve system health failures first" in "".join(h.texts())
    h.stream(0.5)
    assert h.command(400, 1, NAN) == [ACCEPTED]


def test_setpoints_fly_the_vehicle_only_in_offboard(h):
    airborne(h)
    h.stream(2.0, (2.0, 0.0, 0.0))  # proof of life, but POSCTL/LOITER: holds
    assert abs(h.ap.state.velocity_ned_mps[0]) < 0.2
    h.command(176, 1, 6, 0)
    h.stream(4.0, (2.0, -1.0, 0.0))
    v = h.ap.state.velocity_ned_mps
    assert v[0] == pytest.approx(2.0, abs=0.15)
    assert v[1] == pytest.approx(-1.0, abs=0.15)
    pt = h.of("POSITION_TARGET_LOCAL_NED")[-1]
    assert pt.vx == pytest.approx(2.0)


def test_offboard_loss_fails_safe_to_rtl_after_com_of_loss_t(h):
    airborne(h)
    h.stream(0.5)
    h.command(176, 1, 6, 0)
    h.stream(2.0, (1.0, 0.0, 0.0))
    last = h.ap.personality.last_setpoint_s
    for _ in range(300):
        h.advance(0.01)
        if h.ap.personality.main == 4:
            break
    assert 1.0 <= h.ap.t_s - last <= 1.07  # "Failsafe activated" 1.01-1.07 s, as PX4
    assert "Failsafe activated" in h.texts()
    h.advance(1.0)
    assert h.of("HEARTBEAT")[-1].custom_mode == RTL
    h.advance(60.0)  # returns, lands, disarms
    assert h.ap.state.landed
    assert not h.ap.armed
    assert math.hypot(*h.ap.state.position_ned_m[:2]) < 1.0


def test_bad_setpoints_are_rejected_with_statustext_and_are_no_proof_of_life(h):
    airborne(h)
    h.send(
        OFFBOARD_LINK,
        mav.MAVLink_set_position_target_local_ned_message(
            h.ap.time_boot_ms,
            1,
            1,
            mav.MAV_FRAME_LOCAL_OFFSET_NED,
            0xDC7,
            0,
            0,
            0,
            1,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        ),
    )
    assert "frame 7 unsupported" in h.texts()[-1]
    h.send(  # force setpoint
        OFFBOARD_LINK,
        mav.MAVLink_set_position_target_local_ned_message(
            h.ap.time_boot_ms,
            1,
            1,
            1,
            0b1111_1111 & ~0b1_1100_0000 | 0x200 | 0b111 | 0b111000,
            0,
            0,
            0,
            0,
            0,
            0,
            1,
            1,
            1,
            0,
            0,
        ),
    )
    assert "force not supported" in h.texts()[-1]
    h.send(  # everything ignored
        OFFBOARD_LINK,
        mav.MAVLink_set_position_target_local_ned_message(
            h.ap.time_boot_ms, 1, 1, 1, 0xFFF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
        ),
    )
    assert h.command(176, 1, 6, 0) == [ACCEPTED, TEMP_REJECTED]
    assert h.ap.personality.rejected_setpoints == 2


def test_body_ned_velocity_is_rotated_by_yaw(h):
    airborne(h)
    h.stream(0.5)
    h.command(176, 1, 6, 0)
    h.ap.nav.setpoint.yaw_rad = math.pi / 2  # not used; the vehicle's yaw is what rotates
    # turn the vehicle to face east with a yaw setpoint, then fly "forward" in BODY_NED
    for _ in range(80):
        h.send(
            OFFBOARD_LINK,
            mav.MAVLink_set_position_target_local_ned_message(
                h.ap.time_boot_ms,
                1,
                1,
                1,
                0b1001_1100_0111,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                math.pi / 2,
                0,
            ),
        )
        h.advance(0.05)
    for _ in range(80):
        h.velocity_setpoint(1.5, 0.0, 0.0, frame=mav.MAV_FRAME_BODY_NED)
        h.advance(0.05)
    v = h.ap.state.velocity_ned_mps
    assert v[1] == pytest.approx(1.5, abs=0.2)  # forward = east
    assert abs(v[0]) < 0.2


def test_set_message_interval_and_request_message(h):
    h.advance(0.5)
    assert h.command(511, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20_000, link=OFFBOARD_LINK) == [
        ACCEPTED
    ]
    t0 = h.ap.t_s
    h.advance(2.0)
    on_off = h.of("LOCAL_POSITION_NED", OFFBOARD_LINK, since=t0 + 1e-9)
    on_gcs = h.of("LOCAL_POSITION_NED", GCS_LINK, since=t0 + 1e-9)
    # 50 Hz on the link that asked (the first one at once), the default 10 Hz elsewhere
    assert len(on_off) in (100, 101)
    assert len(on_gcs) == 20
    times = [m.time_boot_ms for m in on_off]
    assert all(b - a == 20 for a, b in itertools.pairwise(times[1:]))
    h.command(511, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1, link=OFFBOARD_LINK)
    t1 = h.ap.t_s
    h.advance(1.0)
    assert h.of("LOCAL_POSITION_NED", OFFBOARD_LINK, since=t1 + 1e-9) == []
    assert h.command(512, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == [ACCEPTED]
    av = h.of("AUTOPILOT_VERSION", GCS_LINK)
    assert len(av) == 1
    assert av[0].capabilities & mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert av[0].flight_sw_version >> 16 == (1 << 8) | 17  # v1.17
    assert h.command(512, 9999) == [mav.MAV_RESULT_UNSUPPORTED]
    assert h.command(31337) == [mav.MAV_RESULT_UNSUPPORTED]


def test_parameters_and_takeoff_altitude(h):
    h.send(GCS_LINK, mav.MAVLink_param_request_list_message(1, 1))
    values = h.of("PARAM_VALUE")
    assert {v.param_id for v in values} >= {"COM_OF_LOSS_T", "MIS_TAKEOFF_ALT", "RTL_RETURN_ALT"}
    assert all(v.param_count == len(values) for v in values)
    h.send(GCS_LINK, mav.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 6.0, 9))
    assert h.of("PARAM_VALUE")[-1].param_value == 6.0
    h.send(GCS_LINK, mav.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, 9))
    assert h.of("PARAM_VALUE")[-1].param_id == "MIS_TAKEOFF_ALT"  # nothing for unknown
    h.send(GCS_LINK, mav.MAVLink_param_request_read_message(1, 1, b"MAV_SYS_ID", -1))
    import struct

    pv = h.of("PARAM_VALUE")[-1]
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 1  # bytewise int
    airborne(h, alt_m=6.0)


def test_empty_mission_and_timesync(h):
    h.send(GCS_LINK, mav.MAVLink_mission_request_list_message(1, 1, 0))
    assert h.of("MISSION_COUNT")[-1].count == 0
    h.advance(1.0)
    h.send(GCS_LINK, mav.MAVLink_timesync_message(0, 123456))
    ts = h.of("TIMESYNC")[-1]
    assert ts.ts1 == 123456
    assert ts.tc1 == pytest.approx(1e9, rel=1e-6)


def test_runs_are_deterministic():
    def run() -> list[bytes]:
        h = Harness(Px4Personality)
        airborne(h)
        h.stream(0.5)
        h.command(176, 1, 6, 0)
        h.stream(3.0, (1.0, 0.5, -0.2))
        packer = mav.MAVLink(None, 1, 1)
        return [m.pack(packer) for _, _, m in h.log]

    assert run() == run()


def test_armed_on_the_ground_it_rests_in_a_strong_wind_until_told_to_climb():
    from sim_bridge.wind import WindConfig

    h = Harness(Px4Personality, wind=WindConfig(mean_ned_mps=(8.0, 6.0, 0.0)))
    h.advance(4.5)
    assert h.command(400, 1, NAN) == [ACCEPTED]
    h.advance(10.0)
    st = h.ap.state
    assert st.landed
    assert st.position_ned_m.tolist() == [0.0, 0.0, 0.0]  # no sliding, no hopping
    h.command(22, *([NAN] * 7))
    h.advance(8.0)
    assert -h.ap.state.position_ned_m[2] == pytest.approx(2.5, abs=0.35)
    assert math.hypot(*h.ap.state.position_ned_m[:2]) < 1.0  # held against the wind
