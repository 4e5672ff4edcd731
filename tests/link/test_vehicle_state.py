"""The vehicle tracker, sans-IO: discovery, decoding, ages, readiness, planner state."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.link.codec import MavlinkCodec, MavMessage, build_message
from companion.link.vehicle import AutopilotKind, Part, VehicleTracker, decode_mode
from sim_bridge.autopilot.ardupilot import ArduPilotPersonality
from sim_bridge.autopilot.px4 import Px4Personality
from tests.fresh import fresh
from tests.helpers import ConnectionPair
from tests.sim_bridge.autopilot_harness import OFFBOARD_LINK, Harness


def _codec(sysid: int, compid: int) -> MavlinkCodec:
    return MavlinkCodec(system_id=sysid, component_id=compid)


COMPANION = _codec(1, 191)


def from_(sysid: int, compid: int, *msgs: MavMessage) -> list[MavMessage]:
    """``msgs`` as the companion receives them from (sysid, compid)."""
    return ConnectionPair(a=_codec(sysid, compid), b=COMPANION).a_to_b(*msgs)


def hb(
    *, type_: int = mav.MAV_TYPE_QUADROTOR, ap: int = mav.MAV_AUTOPILOT_PX4, base=29, custom=0
) -> MavMessage:
    return build_message(
        "HEARTBEAT",
        type=type_,
        autopilot=ap,
        base_mode=base,
        custom_mode=custom,
        system_status=3,
        mavlink_version=3,
    )


def local(t_ms: int, x: float = 1.0, z: float = -2.0) -> MavMessage:
    return build_message(
        "LOCAL_POSITION_NED", time_boot_ms=t_ms, x=x, y=2.0, z=z, vx=0.5, vy=0.0, vz=-0.1
    )


def home() -> MavMessage:
    return build_message(
        "HOME_POSITION",
        latitude=473977420,
        longitude=85455940,
        altitude=488000,
        x=0.0,
        y=0.0,
        z=0.0,
        q=[1.0, 0.0, 0.0, 0.0],
        approach_x=0.0,
        approach_y=0.0,
        approach_z=0.0,
        time_usec=0,
    )


def tracker() -> VehicleTracker:
    return VehicleTracker(companion_system_id=1, companion_component_id=191)


def feed(t: VehicleTracker, msgs: list[MavMessage], now_s: float) -> None:
    for m in msgs:
        t.handle(m, now_s)


def test_discovery_ignores_gcs_onboard_and_invalid_autopilot():
    t = tracker()
    feed(t, from_(255, 190, hb(type_=mav.MAV_TYPE_GCS, ap=mav.MAV_AUTOPILOT_INVALID)), 0.0)
    feed(t, from_(1, 191, hb(type_=mav.MAV_TYPE_ONBOARD_CONTROLLER)), 0.0)  # our own ids
    feed(t, from_(7, 100, hb(type_=mav.MAV_TYPE_CAMERA, ap=mav.MAV_AUTOPILOT_INVALID)), 0.0)
    feed(t, from_(1, 1, local(100)), 0.0)  # before any autopilot heartbeat: not read
    assert not t.known
    assert fresh(t).local is None
    feed(t, from_(1, 1, hb(custom=6 << 16, base=157)), 0.5)
    assert (t.system_id, t.component_id, t.kind) == (1, 1, AutopilotKind.PX4)
    assert t.armed
    assert t.in_companion_mode
    # another vehicle's position is ignored; the autopilot's is read
    feed(t, from_(2, 1, local(5, x=99.0)), 0.6)
    assert fresh(t).local is None
    feed(t, from_(1, 1, local(1234)), 0.7)
    assert t.local is not None
    assert t.local.position_ned_m == (1.0, 2.0, -2.0)


def test_modes_decoded_per_autopilot():
    m = decode_mode(AutopilotKind.PX4, (4 << 16) | (5 << 24))
    assert (m.main, m.sub) == (4, 5)
    assert decode_mode(AutopilotKind.ARDUPILOT, 4).main == 4
    t = tracker()
    feed(t, from_(3, 1, hb(ap=mav.MAV_AUTOPILOT_ARDUPILOTMEGA, custom=5, base=217)), 0.0)
    assert t.kind is AutopilotKind.ARDUPILOT
    assert fresh(t).armed
    assert not fresh(t).in_companion_mode  # LOITER
    feed(t, from_(3, 1, hb(ap=mav.MAV_AUTOPILOT_ARDUPILOTMEGA, custom=4, base=89)), 1.0)
    assert t.in_companion_mode
    assert not t.armed


def test_ages_and_vehicle_state():
    t = tracker()
    assert t.to_vehicle_state(0.0) is None
    feed(t, from_(1, 1, hb()), 10.0)
    assert t.age_s(Part.LOCAL_POSITION, 10.0) == math.inf
    feed(t, from_(1, 1, local(4321)), 10.0)
    feed(
        t,
        from_(
            1,
            1,
            build_message(
                "ATTITUDE",
                time_boot_ms=1,
                roll=0.0,
                pitch=0.0,
                yaw=0.7,
                rollspeed=0,
                pitchspeed=0,
                yawspeed=0,
            ),
        ),
        10.2,
    )
    assert t.age_s(Part.LOCAL_POSITION, 10.5) == pytest.approx(0.5)
    assert t.age_s(Part.HEARTBEAT, 12.0) == pytest.approx(2.0)
    s = t.to_vehicle_state(99.0)
    assert s is not None
    assert s.t_s == pytest.approx(4.321)  # the vehicle's clock, not ours
    assert s.position_ned_m.tolist() == [1.0, 2.0, -2.0]
    assert s.velocity_ned_mps.tolist() == pytest.approx([0.5, 0.0, -0.1])
    assert s.yaw_rad == pytest.approx(0.7)


def test_px4_readiness_needs_fresh_position_and_home():
    t = tracker()
    feed(t, from_(1, 1, hb()), 0.0)
    assert not t.ready_for_offboard(0.0)
    feed(t, from_(1, 1, local(10)), 0.0)
    assert not t.ready_for_offboard(0.0)
    assert t.not_ready_reasons(0.0) == ["no home"]
    feed(t, from_(1, 1, home()), 0.0)
    assert t.ready_for_offboard(0.5)
    assert not t.ready_for_offboard(2.0)  # position stale (fresh_s = 1)
    assert "local_position stale" in t.not_ready_reasons(2.0)[0]
    feed(t, from_(1, 1, local(2000)), 2.0)
    assert t.ready_for_offboard(2.0)  # the home is a fact: not re-checked for age


def test_ardupilot_readiness_needs_ekf_position_and_3d_fix():
    t = tracker()
    apm = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    no_gps = mav.EKF_ATTITUDE | mav.EKF_POS_VERT_ABS | mav.EKF_CONST_POS_MODE
    ready = mav.EKF_ATTITUDE | mav.EKF_POS_HORIZ_ABS | mav.EKF_POS_VERT_ABS

    def ekf(flags: int) -> MavMessage:
        return build_message(
            "EKF_STATUS_REPORT",
            flags=flags,
            velocity_variance=0,
            pos_horiz_variance=0,
            pos_vert_variance=0,
            compass_variance=0,
            terrain_alt_variance=0,
            airspeed_variance=0,
        )

    def gps(fix: int) -> MavMessage:
        return build_message(
            "GPS_RAW_INT",
            time_usec=0,
            fix_type=fix,
            lat=0,
            lon=0,
            alt=0,
            eph=0,
            epv=0,
            vel=0,
            cog=0,
            satellites_visible=10,
        )

    feed(t, from_(1, 1, hb(ap=apm), local(1), home(), ekf(no_gps), gps(2)), 0.0)
    reasons = t.not_ready_reasons(0.0)
    assert any("lack position" in r for r in reasons)
    assert "EKF in constant-position mode" in reasons
    assert any("GPS fix 2" in r for r in reasons)
    feed(t, from_(1, 1, ekf(ready), gps(3)), 0.1)
    assert t.ready_for_offboard(0.1)
    assert not t.ready_for_offboard(3.0)  # EKF, GPS and position stale


def test_wind_battery_landed_from_the_sitl():
    """The tracker reads the SITL's own telemetry (both personalities' messages)."""
    for personality in (Px4Personality, ArduPilotPersonality):
        h = Harness(personality)
        t = tracker()
        for name in (
            "LOCAL_POSITION_NED",
            "HOME_POSITION",
            "EXTENDED_SYS_STATE",
            "WIND_COV",
            "WIND",
            "SYS_STATUS",
            "BATTERY_STATUS",
            "GPS_RAW_INT",
            "EKF_STATUS_REPORT",
            "GLOBAL_POSITION_INT",
            "ATTITUDE",
        ):
            msg_id = getattr(mav, "MAVLINK_MSG_ID_" + name)
            h.command(511, msg_id, 100_000, link=OFFBOARD_LINK)
        h.advance(5.0)
        feed(t, [m for _, lk, m in h.log if lk == OFFBOARD_LINK], 5.0)
        assert t.known
        assert t.on_ground
        assert t.battery is not None
        assert t.battery.voltage_v > 10
        assert t.wind is not None
        assert t.gps is not None
        assert t.gps.fix_type == 3
        assert t.global_position is not None
        assert t.global_position.latitude_deg == pytest.approx(47.397742, abs=1e-6)
        assert t.home is not None
        assert t.home.altitude_amsl_m == pytest.approx(488.0)
        assert t.relative_altitude_m() == pytest.approx(0.0, abs=0.05)
        assert t.ready_for_offboard(5.0)


def test_bad_ids_rejected():
    with pytest.raises(ValueError, match="companion ids"):
        VehicleTracker(companion_system_id=0, companion_component_id=191)
