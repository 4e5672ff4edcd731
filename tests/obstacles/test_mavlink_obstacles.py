"""MAVLink obstacle parsing, fed with the SITL's own broadcasts (round trips) and bad input.

Messages go through a real pack/decode (pymavlink's generated ardupilotmega dialect), so
the parser sees what it would on a link: float32 fields, str callsigns, a source header.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.geo import ned_to_global
from companion.obstacles.mavlink import (
    MavlinkObstacleConfig,
    MavlinkObstacleError,
    MavlinkObstacleParser,
    VehiclePose,
)
from companion.obstacles.store import ObstacleStore
from companion.planner.types import FloatArray, ObstacleSet
from sim_bridge.autopilot.core import HomeConfig
from sim_bridge.broadcast import (
    BroadcastConfig,
    Obstacle3dConfig,
    ObstacleBroadcaster,
    SectorScanConfig,
)

HOME = HomeConfig()
HOME_T = (HOME.latitude_deg, HOME.longitude_deg, HOME.altitude_amsl_m)
WORLD = ObstacleSet.from_lists(
    ["pole", "ball"], [(10.0, 0.0, -3.0), (0.0, -8.0, -3.0)], [0.5, 1.0], half_heights=[3.0, 0.0]
)
P = np.array((0.0, 0.0, -3.0))
YAW = math.radians(30.0)


def quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    pose = VehiclePose.from_euler((0.0, 0.0, 0.0), roll, pitch, yaw)
    return np.array(pose.q_wxyz)


def wire(msg):
    """``msg`` as received from system 1, component 158 (packed and decoded)."""
    m = mav.MAVLink(None, srcSystem=1, srcComponent=158)
    return m.decode(bytearray(msg.pack(m)))


def broadcaster(**kinds) -> ObstacleBroadcaster:
    return ObstacleBroadcaster(config=BroadcastConfig(**kinds), home=HOME)


def pose_of(q: np.ndarray, p: np.ndarray = P) -> VehiclePose:
    return VehiclePose(tuple(p.tolist()), tuple(q.tolist()))


def test_config_and_constructor_validate() -> None:
    with pytest.raises(MavlinkObstacleError):
        MavlinkObstacleParser(config={"point_radius_m": 1.0})  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        MavlinkObstacleConfig(adsb_radius_by_emitter_m={"jumbo": 3.0})
    with pytest.raises(ValidationError):
        MavlinkObstacleConfig(sector_radius_m=5.0, sector_max_radius_m=1.0)
    with pytest.raises(TypeError):
        MavlinkObstacleParser(MavlinkObstacleConfig())  # type: ignore[call-arg]  # the misuse under test


def test_euler_pose_matches_the_sitl_yaw() -> None:
    q = quat(0.0, 0.0, YAW)
    w, x, y, z = q
    assert math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) == pytest.approx(YAW)


# -- OBSTACLE_DISTANCE_3D -------------------------------------------------------------------


def test_3d_local_ned_centre_round_trip() -> None:
    b = broadcaster(obstacle_distance_3d=Obstacle3dConfig(point="centre"))
    parser = MavlinkObstacleParser(config=MavlinkObstacleConfig(point_radius_m=0.75))
    msgs = b.obstacle_distance_3d(1.0, WORLD, P, quat(0, 0, YAW))
    ups = [parser.parse(wire(m)) for m in msgs]  # no pose needed in LOCAL_NED
    assert [u.obstacles.ids for u in ups if u] == [("mav3d:1.158:0",), ("mav3d:1.158:1",)]
    centres = np.vstack([u.obstacles.center_ned_m for u in ups if u])
    np.testing.assert_allclose(centres, WORLD.center_ned_m, atol=1e-5)
    assert all(u is not None and u.obstacles.radius_m[0] == 0.75 for u in ups)
    assert all(u is not None and u.scan is None for u in ups)
    assert parser.stats.obstacles == 2


def test_3d_body_frd_closest_point_round_trip_with_attitude() -> None:
    """The SITL sends R^T (point - p); the parser recovers the local point."""
    q = quat(0.1, -0.2, 0.5)
    p = np.array((3.0, -1.0, -4.0))
    b = broadcaster(obstacle_distance_3d=Obstacle3dConfig(frame="body_frd"))
    local = broadcaster(obstacle_distance_3d=Obstacle3dConfig(frame="local_ned"))
    msgs = b.obstacle_distance_3d(2.0, WORLD, p, q)
    truth = local.obstacle_distance_3d(2.0, WORLD, p, q)
    assert all(m.frame == mav.MAV_FRAME_BODY_FRD for m in msgs)
    parser = MavlinkObstacleParser()
    for m, t in zip(msgs, truth, strict=True):
        u = parser.parse(wire(m), pose=pose_of(q, p))
        assert u is not None
        np.testing.assert_allclose(u.obstacles.center_ned_m[0], (t.x, t.y, t.z), atol=1e-4)
    # by hand for the pole: closest surface point at the vehicle's altitude, toward it
    d = np.array((3.0 - 10.0, -1.0, 0.0))
    expected = np.array((10.0, 0.0, -4.0)) + 0.5 * d / np.linalg.norm(d)
    u = parser.parse(wire(msgs[0]), pose=pose_of(q, p))
    assert u is not None
    np.testing.assert_allclose(u.obstacles.center_ned_m[0], expected, atol=1e-4)


def test_3d_frames_ranges_and_bad_values() -> None:
    parser = MavlinkObstacleParser()

    def m3d(frame=mav.MAV_FRAME_LOCAL_NED, x=1.0, n=3, lo=0.0, hi=100.0, t=10):
        return mav.MAVLink_obstacle_distance_3d_message(t, 0, frame, n, x, 2.0, 3.0, lo, hi)

    assert parser.parse(wire(m3d(frame=mav.MAV_FRAME_BODY_FRD))) is None  # no pose
    assert parser.stats.ignored == {"no_pose": 1}
    assert parser.parse(wire(m3d(frame=mav.MAV_FRAME_GLOBAL))) is None
    assert parser.parse(m3d(x=math.nan)) is None
    assert parser.parse(m3d(x=math.inf)) is None
    assert parser.parse(m3d(x=1e7)) is None
    assert parser.parse(m3d(lo=5.0, hi=1.0)) is None
    origin = VehiclePose((0.0, 0.0, 0.0))
    assert parser.parse(m3d(x=200.0), pose=origin) is None  # beyond max_distance
    assert parser.parse(m3d(x=200.0)) is not None  # LOCAL_NED without a pose: not checkable
    bad_pose = VehiclePose((math.nan, 0.0, 0.0))
    assert parser.parse(m3d(frame=mav.MAV_FRAME_BODY_FRD), pose=bad_pose) is None
    assert parser.stats.ignored == {"no_pose": 1, "frame": 1, "beyond_range": 1}
    assert parser.stats.bad == {
        "non_finite": 2, "out_of_bounds": 1, "bad_range_limits": 1, "bad_pose": 1,
    }  # fmt: skip
    # unknown obstacle_id: ids per scan, never confused with tracked ones
    a = parser.parse(m3d(n=65535, t=7))
    b = parser.parse(m3d(n=65535, t=7))
    c = parser.parse(m3d(n=65535, t=8))
    assert a
    assert b
    assert c
    assert [u.obstacles.ids[0] for u in (a, b, c)] == [
        "mav3d:0.0:t7:0", "mav3d:0.0:t7:1", "mav3d:0.0:t8:0",
    ]  # fmt: skip
    assert parser.parse(mav.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3)) is None
    assert parser.parse(object()) is None
    assert parser.stats.messages == 12  # the heartbeat and the object are not counted


# -- OBSTACLE_DISTANCE ----------------------------------------------------------------------


def nearest_surface(obstacles: ObstacleSet, p: np.ndarray) -> np.ndarray:
    return obstacles.surface_distance_m(p.copy())


def test_sectors_body_frd_round_trip_hand_computed() -> None:
    """Yaw 30 deg: the pole (north, surface 9.5 m) is in element 66 (30 + 5 * 66 = 360),
    the ball (west, surface 7 m) in element 48 (30 + 5 * 48 = 270)."""
    q = quat(0.0, 0.0, YAW)
    msg = wire(broadcaster().obstacle_distance(1.0, WORLD, P, q))
    assert msg.distances[66] == 950
    assert msg.distances[48] == 700
    parser = MavlinkObstacleParser()
    u = parser.parse(msg, pose=pose_of(q))
    assert u is not None
    assert u.scan == "mavod:1.158.0"
    ids = u.obstacles.ids
    assert "mavod:1.158.0:66" in ids
    assert "mavod:1.158.0:48" in ids
    # every recovered sphere's near surface is at its reading, on its sector's centre ray
    dist = nearest_surface(u.obstacles, P)
    for oid, d, c in zip(ids, dist, u.obstacles.center_ned_m, strict=True):
        j = int(oid.rsplit(":", 1)[1])
        assert d == pytest.approx(msg.distances[j] / 100.0, abs=1e-9)
        bearing = math.degrees(math.atan2(c[1], c[0]))
        off = (bearing - 30.0 - 5.0 * j + 180.0) % 360.0 - 180.0
        assert off == pytest.approx(0.0, abs=1e-9)
        assert c[2] == -3.0
    pole = ids.index("mavod:1.158.0:66")
    s = math.sin(math.radians(2.5))
    r = 9.5 * s / (1 - s)  # the sphere inscribed in the 5-degree wedge
    assert u.obstacles.radius_m[pole] == pytest.approx(r)
    np.testing.assert_allclose(u.obstacles.center_ned_m[pole], (9.5 + r, 0.0, -3.0), atol=1e-9)
    # the recovered obstacles are where the true ones are: a true surface point is at the
    # reading's range somewhere across the wedge, so within half the wedge's arc of the
    # recovered near point (plus the cm of flooring)
    for c, rr, d in zip(u.obstacles.center_ned_m, u.obstacles.radius_m, dist, strict=True):
        near = c - (c - P) / np.linalg.norm(c - P) * rr  # the near surface point
        assert WORLD.surface_distance_m(near.copy()).min() < d * math.radians(2.5) + 0.02


def test_sectors_local_ned_and_fixed_radius() -> None:
    b = broadcaster(obstacle_distance=SectorScanConfig(frame="local_ned"))
    msg = wire(b.obstacle_distance(1.0, WORLD, P, quat(0.0, 0.0, YAW)))  # yaw does not matter
    assert msg.distances[0] == 950
    cfg = MavlinkObstacleConfig(sector_radius="fixed", sector_radius_m=0.3)
    u = MavlinkObstacleParser(config=cfg).parse(msg, pose=pose_of(quat(0.0, 0.0, 1.0)))
    assert u is not None
    i = u.obstacles.ids.index("mavod:1.158.0:0")
    np.testing.assert_allclose(u.obstacles.center_ned_m[i], (9.8, 0.0, -3.0))
    assert set(u.obstacles.radius_m.tolist()) == {0.3}


@pytest.mark.parametrize("no_obstacle", ["max_plus_one", "uint16_max"])
def test_sectors_empty_conventions_and_invalid_readings(no_obstacle) -> None:
    b = broadcaster(obstacle_distance=SectorScanConfig(no_obstacle=no_obstacle))
    msg = wire(b.obstacle_distance(1.0, ObstacleSet.empty(), P, quat(0, 0, 0)))
    parser = MavlinkObstacleParser()
    u = parser.parse(msg, pose=pose_of(quat(0, 0, 0)))
    assert u is not None
    assert u.obstacles.count == 0  # an empty scan: still an update, so it clears the last
    d = [65535] * 72
    d[:6] = [0, 19, 20, 4000, 4001, 65535]  # below min, below min, min, max, max+1, unknown
    m = mav.MAVLink_obstacle_distance_message(0, 0, d, 5, 20, 4000, 5.0, 0.0, 12)
    u = parser.parse(wire(m), pose=pose_of(quat(0, 0, 0)))
    assert u is not None
    assert u.obstacles.ids == ("mavod:1.158.0:2", "mavod:1.158.0:3")
    assert u.obstacles.radius_m[0] == 0.25  # the wedge is narrower at 0.2 m: the minimum
    s = math.sin(math.radians(2.5))
    assert u.obstacles.radius_m[1] == pytest.approx(40.0 * s / (1 - s))


def test_sectors_bad_headers_and_frames() -> None:
    parser = MavlinkObstacleParser()
    pose = pose_of(quat(0, 0, 0))

    def od(inc=5, inc_f=0.0, lo=20, hi=4000, frame=12, offset=0.0):
        return mav.MAVLink_obstacle_distance_message(0, 0, [100] * 72, inc, lo, hi, inc_f,
                                                     offset, frame)  # fmt: skip

    assert parser.parse(od(), pose=pose) is not None
    assert parser.parse(od(inc=5, inc_f=0.0), pose=None) is None
    assert parser.parse(od(inc=0), pose=pose) is None
    assert parser.parse(od(inc=0, inc_f=math.nan), pose=pose) is None
    assert parser.parse(od(inc_f=200.0), pose=pose) is None
    assert parser.parse(od(lo=100, hi=50), pose=pose) is None
    assert parser.parse(od(frame=mav.MAV_FRAME_LOCAL_FRD), pose=pose) is None
    assert parser.parse(od(offset=math.inf), pose=pose) is None
    assert parser.stats.bad == {
        "bad_increment": 2, "non_finite": 2, "bad_range_limits": 1,
    }  # fmt: skip
    assert parser.stats.ignored == {"no_pose": 1, "frame": 1}
    # a reading that is not an integer (a bool, a float), wherever it is: the scan is refused
    for bad in (True, 150.0):
        m = od()
        m.distances = [*[65535] * 70, bad, 100]
        assert parser.parse(m, pose=pose) is None
    assert parser.stats.bad["non_numeric"] == 2
    # increment_f wins over increment; angle_offset turns element 0
    u = parser.parse(od(inc=5, inc_f=1.0, offset=90.0, frame=1), pose=pose)
    assert u is not None
    c = u.obstacles.center_ned_m
    assert math.degrees(math.atan2(c[1, 1], c[1, 0])) == pytest.approx(91.0)


def test_a_new_scan_replaces_the_previous_in_the_store() -> None:
    store = ObstacleStore(default_ttl_s=10.0, max_obstacles=500)
    parser = MavlinkObstacleParser()
    q = quat(0, 0, 0)
    b = broadcaster()
    for t, world in ((0.0, WORLD), (0.1, ObstacleSet.empty())):
        u = parser.parse(wire(b.obstacle_distance(t, world, P, q)), pose=pose_of(q))
        assert u is not None
        store.upsert("mavlink", u.obstacles, t, scan=u.scan)
        if t == 0.0:
            assert store.snapshot(t).count > 2
    assert store.snapshot(0.1).count == 0
    assert store.source_stats("mavlink").removed > 2


# -- ADSB_VEHICLE ---------------------------------------------------------------------------


def test_adsb_round_trip() -> None:
    world = ObstacleSet.from_lists(
        ["intruder-1"], [(120.0, -45.0, -30.0)], [3.0], velocities=[(3.0, 4.0, -1.5)]
    )
    b = ObstacleBroadcaster(home=HOME, transponder_ids=["intruder-1"])
    (msg,) = b.adsb_vehicles(world)
    parser = MavlinkObstacleParser()
    u = parser.parse(wire(msg), home_wgs84=HOME_T)
    assert u is not None
    assert u.obstacles.ids == ("INTRUDER",)  # callsign: 8 characters at most
    np.testing.assert_allclose(u.obstacles.center_ned_m[0], (120.0, -45.0, -30.0), atol=0.02)
    np.testing.assert_allclose(u.obstacles.velocity_ned_mps[0], (3.0, 4.0, -1.5), atol=0.01)
    assert u.obstacles.radius_m[0] == 1.0  # UAV, the SITL's default emitter type
    icao = MavlinkObstacleParser(config=MavlinkObstacleConfig(adsb_id="icao"))
    u = icao.parse(wire(msg), home_wgs84=HOME_T)
    assert u is not None
    assert u.obstacles.ids == (f"ICAO-{b.icao_address('intruder-1'):06X}",)


def adsb(flags=0xFF, lat=None, lon=None, heading=9000, tslc=0, emitter=7, callsign=b"N123"):
    la, lo, _ = ned_to_global(10.0, 20.0, -50.0, *HOME_T)
    return mav.MAVLink_adsb_vehicle_message(
        0xABCDEF, round(la * 1e7) if lat is None else lat, round(lo * 1e7) if lon is None else lon,
        1, round((HOME.altitude_amsl_m + 50.0) * 1000), heading, 1000, -200, callsign, emitter,
        tslc, flags, 0,
    )  # fmt: skip


def test_adsb_hand_computed_flags_and_bad_values() -> None:
    parser = MavlinkObstacleParser()
    u = parser.parse(wire(adsb()), home_wgs84=HOME_T)
    assert u is not None
    assert u.obstacles.ids == ("N123",)
    np.testing.assert_allclose(u.obstacles.center_ned_m[0], (10.0, 20.0, -50.0), atol=0.02)
    np.testing.assert_allclose(u.obstacles.velocity_ned_mps[0], (0.0, 10.0, 2.0), atol=1e-9)
    assert u.obstacles.radius_m[0] == 10.0  # rotorcraft
    no_heading = parser.parse(wire(adsb(flags=0xFF & ~4)), home_wgs84=HOME_T)
    assert no_heading is not None
    np.testing.assert_allclose(no_heading.obstacles.velocity_ned_mps[0], (0.0, 0.0, 2.0))
    nocall = parser.parse(wire(adsb(flags=0xFF & ~16)), home_wgs84=HOME_T)
    assert nocall
    assert nocall.obstacles.ids == ("ICAO-ABCDEF",)
    blank = parser.parse(wire(adsb(callsign=b"  ")), home_wgs84=HOME_T)
    assert blank
    assert blank.obstacles.ids == ("ICAO-ABCDEF",)
    other = parser.parse(wire(adsb(emitter=16)), home_wgs84=HOME_T)
    assert other
    assert other.obstacles.radius_m[0] == 5.0
    assert parser.parse(wire(adsb(flags=0xFF & ~1)), home_wgs84=HOME_T) is None
    assert parser.parse(wire(adsb(flags=0xFF & ~2)), home_wgs84=HOME_T) is None
    assert parser.parse(wire(adsb())) is None
    assert parser.parse(wire(adsb(tslc=30)), home_wgs84=HOME_T) is None
    assert parser.parse(wire(adsb(lat=950_000_000)), home_wgs84=HOME_T) is None
    assert parser.parse(wire(adsb(heading=40000)), home_wgs84=HOME_T) is None
    assert parser.parse(wire(adsb()), home_wgs84=(math.nan, 0.0, 0.0)) is None
    assert parser.parse(wire(adsb(lat=-900_000_000)), home_wgs84=HOME_T) is None  # far away
    assert parser.stats.ignored == {"flags": 2, "no_home": 1, "stale": 1}
    assert parser.stats.bad == {
        "bad_coords": 1, "bad_heading": 1, "bad_home": 1, "out_of_bounds": 1,
    }  # fmt: skip


# -- anything in, finite obstacles or nothing out --------------------------------------------

any_float = st.floats(allow_nan=True, allow_infinity=True, width=32)
u8, u16, u32 = st.integers(0, 255), st.integers(0, 65535), st.integers(0, 2**32 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)
frames = st.one_of(st.sampled_from([0, 1, 12]), u8)
poses = st.one_of(
    st.none(),
    st.builds(
        VehiclePose,
        st.tuples(any_float, any_float, any_float),
        st.tuples(any_float, any_float, any_float, any_float),
    ),
)
homes = st.one_of(st.none(), st.just(HOME_T), st.tuples(any_float, any_float, any_float))
messages = st.one_of(
    st.builds(mav.MAVLink_obstacle_distance_3d_message, u32, u8, frames, u16,
              any_float, any_float, any_float, any_float, any_float),
    st.builds(mav.MAVLink_obstacle_distance_message, st.integers(0, 2**64 - 1), u8,
              st.lists(st.one_of(u16, st.sampled_from([0, 4001, 65535])), min_size=72,
                       max_size=72),
              u8, u16, u16, any_float, any_float, frames),
    st.builds(mav.MAVLink_adsb_vehicle_message, u32, i32, i32, u8, i32, u16, u16,
              st.integers(-32768, 32767), st.binary(max_size=9), u8, u8, u16, u16),
)  # fmt: skip


@settings(max_examples=300)
@given(msg=messages, pose=poses, home=homes, packed=st.booleans())
def test_any_field_values_give_finite_obstacles_or_nothing(msg, pose, home, packed) -> None:
    parser = MavlinkObstacleParser()
    if packed:
        msg = wire(msg)
    u = parser.parse(msg, pose=pose, home_wgs84=home)
    assert parser.stats.messages == 1
    if u is None:
        assert sum(parser.stats.bad.values()) + sum(parser.stats.ignored.values()) == 1
        return
    o = u.obstacles
    for a in (o.center_ned_m, o.velocity_ned_mps, o.radius_m, o.half_height_m):
        assert np.isfinite(a).all()
    assert (o.radius_m > 0).all()
    assert len(set(o.ids)) == o.count
    store = ObstacleStore(default_ttl_s=1.0, max_obstacles=100)
    assert store.upsert("mavlink", o, 0.0, scan=u.scan) == o.count  # the store takes them all


# -- OBSTACLE_DISTANCE_3D velocity by tracking --------------------------------------------


def _point(t_ms: int, x: float, y: float, n: int = 7):
    return wire(
        mav.MAVLink_obstacle_distance_3d_message(
            t_ms, 0, mav.MAV_FRAME_LOCAL_NED, n, x, y, -10.0, 0.0, 500.0
        )
    )


def _vel(parser: MavlinkObstacleParser, msg: Any) -> FloatArray:
    u = parser.parse(msg)
    assert u is not None
    velocity: FloatArray = u.obstacles.velocity_ned_mps[0]
    return velocity


def test_3d_tracked_point_gets_its_velocity() -> None:
    """A point crossing at (3, -2) m/s, reported at 10 Hz: the first report is at rest,
    the second has the finite difference, later ones stay on it."""
    parser = MavlinkObstacleParser()
    vs = [_vel(parser, _point(1000 + 100 * k, 3.0 * 0.1 * k, -2.0 * 0.1 * k)) for k in range(20)]
    np.testing.assert_allclose(vs[0], 0.0)
    np.testing.assert_allclose(vs[1], (3.0, -2.0, 0.0), atol=1e-4)
    np.testing.assert_allclose(vs[-1], (3.0, -2.0, 0.0), atol=1e-4)


def test_3d_track_smoothing_and_restarts() -> None:
    cfg = MavlinkObstacleConfig(track_smoothing=0.25, track_max_gap_s=1.0, track_max_speed_mps=20)
    parser = MavlinkObstacleParser(config=cfg)
    _vel(parser, _point(0, 0.0, 0.0))
    np.testing.assert_allclose(_vel(parser, _point(100, 0.4, 0.0)), (4.0, 0.0, 0.0), atol=1e-4)
    # a step to 8 m/s: a quarter of the way per report
    np.testing.assert_allclose(_vel(parser, _point(200, 1.2, 0.0)), (5.0, 0.0, 0.0), atol=1e-4)
    # the same report again (same time): velocity kept
    np.testing.assert_allclose(_vel(parser, _point(200, 1.2, 0.0)), (5.0, 0.0, 0.0), atol=1e-4)
    # a gap over track_max_gap_s restarts the track at rest
    np.testing.assert_allclose(_vel(parser, _point(1500, 2.0, 0.0)), 0.0)
    np.testing.assert_allclose(_vel(parser, _point(1600, 2.5, 0.0)), (5.0, 0.0, 0.0), atol=1e-4)
    # a jump faster than track_max_speed_mps (another object, a bad fix): at rest again
    np.testing.assert_allclose(_vel(parser, _point(1700, 30.0, 0.0)), 0.0)
    # time going backwards (the sender rebooted): at rest
    np.testing.assert_allclose(_vel(parser, _point(50, 30.5, 0.0)), 0.0)
    # tracks are per id and per sender: another id starts at rest
    np.testing.assert_allclose(_vel(parser, _point(60, 0.0, 0.0, n=8)), 0.0)


def test_3d_anonymous_points_and_tracking_off_stay_at_rest() -> None:
    parser = MavlinkObstacleParser()
    for k in range(3):
        np.testing.assert_allclose(_vel(parser, _point(100 * k, k * 1.0, 0.0, n=65535)), 0.0)
    off = MavlinkObstacleParser(config=MavlinkObstacleConfig(track_velocity=False))
    for k in range(3):
        np.testing.assert_allclose(_vel(off, _point(100 * k, k * 1.0, 0.0)), 0.0)


@settings(max_examples=150)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 5000),
            st.floats(-1e4, 1e4, allow_nan=False),
            st.floats(-1e4, 1e4, allow_nan=False),
        ),
        min_size=1,
        max_size=30,
    )
)
def test_3d_tracked_velocity_is_finite_and_bounded(reports) -> None:
    cfg = MavlinkObstacleConfig(track_max_speed_mps=25.0)
    parser = MavlinkObstacleParser(config=cfg)
    for t, x, y in reports:
        u = parser.parse(_point(t, x, y))
        assert u is not None
        v = u.obstacles.velocity_ned_mps[0]
        assert np.all(np.isfinite(v))
        assert np.linalg.norm(v) <= 25.0 + 1e-9
