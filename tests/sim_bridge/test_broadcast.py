"""The world's obstacle broadcasts (sans-IO): hand-computed sector scans, 3D points, ADS-B."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.geo import ned_to_global
from companion.mission.models import ObstacleConfig
from companion.mission.world import World
from companion.obstacles import decode_payload
from companion.planner.limits import GeofenceConfig
from companion.planner.types import ObstacleSet
from sim_bridge.autopilot.core import HomeConfig
from sim_bridge.broadcast import (
    UINT16_MAX,
    AdsbConfig,
    BroadcastConfig,
    BroadcastError,
    MqttFeedConfig,
    Obstacle3dConfig,
    ObstacleBroadcaster,
    SectorScanConfig,
    sector_distances,
)

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
ORIGIN = np.zeros(3)
FIVE = math.radians(5.0)


def yaw_q(yaw_deg: float) -> np.ndarray:
    h = math.radians(yaw_deg) / 2
    return np.array([math.cos(h), 0.0, 0.0, math.sin(h)])


def one(oid="o", c=(10.0, 0.0, 0.0), r=0.5, hh=0.0, v=(0.0, 0.0, 0.0)) -> ObstacleSet:
    return ObstacleSet.from_lists([oid], [c], [r], [v], [hh])


def only(kind: str, **cfg) -> BroadcastConfig:
    """A config with just one kind enabled."""
    kinds = {
        "obstacle_distance": SectorScanConfig,
        "obstacle_distance_3d": Obstacle3dConfig,
        "adsb": AdsbConfig,
        "mqtt": MqttFeedConfig,
    }
    return BroadcastConfig(
        **{k: m(enabled=k == kind, **(cfg if k == kind else {})) for k, m in kinds.items()}
    )


def scan(obstacles, position=ORIGIN, q=LEVEL, **cfg) -> list[int]:
    b = ObstacleBroadcaster(config=only("obstacle_distance", **cfg))
    msg = b.obstacle_distance(0.0, obstacles, np.asarray(position, float), q)
    assert len(msg.distances) == 72
    return list(msg.distances)


NONE = 4001  # max_distance + 1 with the default 40 m range


# -- OBSTACLE_DISTANCE: hand-computed cases ---------------------------------------------------


def test_a_pole_dead_ahead_fills_its_sector_and_grazes_the_neighbours():
    # pole r = 0.5 m, 10 m north, tall enough to cross the scan plane
    d = scan(one(c=(10.0, 0.0, 0.0), r=0.5, hh=10.0))
    assert d[0] == 950  # D - r
    # sectors 1 and 71 are centred 5 deg off: their nearest rays are 2.5 deg off, inside the
    # disc's half-angle asin(0.5 / 10) = 2.87 deg: t = 10 cos 2.5 - sqrt(0.25 - 100 sin^2 2.5)
    t = 10 * math.cos(math.radians(2.5)) - math.sqrt(0.25 - 100 * math.sin(math.radians(2.5)) ** 2)
    assert t == pytest.approx(9.7461, abs=1e-4)
    assert d[1] == d[71] == math.floor(t * 100) == 974
    assert all(x == NONE for i, x in enumerate(d) if i not in (0, 1, 71))


def test_a_pole_at_a_known_bearing_lands_in_the_sector_of_that_bearing():
    # 20 m away at bearing 126.5 deg (sector 25 covers 122.5 .. 127.5, centred on 125)
    b = math.radians(126.5)
    d = scan(one(c=(20 * math.cos(b), 20 * math.sin(b), 0.0), r=0.2, hh=5.0))
    assert d[25] == 1980
    # half-angle asin(0.2 / 20) = 0.573 deg: 126.5 + 0.573 < 127.5, so only sector 25 sees it
    assert [i for i, x in enumerate(d) if x != NONE] == [25]
    # at 127.2 deg the disc (up to 127.77 deg) reaches into sector 26 as well, whose nearest
    # ray (127.5 deg) is 0.3 deg off: t = 20 cos 0.3 - sqrt(0.04 - 400 sin^2 0.3)
    b = math.radians(127.2)
    d = scan(one(c=(20 * math.cos(b), 20 * math.sin(b), 0.0), r=0.2, hh=5.0))
    off = math.radians(0.3)
    t = 20 * math.cos(off) - math.sqrt(0.04 - 400 * math.sin(off) ** 2)
    assert [i for i, x in enumerate(d) if x != NONE] == [25, 26]
    assert (d[25], d[26]) == (1980, math.floor(t * 100))


def test_a_pole_on_a_sector_boundary_is_seen_by_both_sectors_at_full_depth():
    b = math.radians(2.5)
    d = scan(one(c=(8 * math.cos(b), 8 * math.sin(b), 0.0), r=0.3, hh=3.0))
    assert d[0] == d[1] == 770


def test_body_frame_turns_with_yaw_and_the_local_frame_does_not():
    pole = one(c=(10.0, 0.0, 0.0), r=0.5, hh=10.0)
    # facing east, the north pole is 90 deg to the left: 270 deg clockwise = sector 54
    d = scan(pole, q=yaw_q(90.0))
    assert d[54] == 950
    assert d[0] == NONE
    d = scan(pole, q=yaw_q(90.0), frame="local_ned")
    assert d[0] == 950
    # yaw 30 deg: the pole is 30 deg left = 330 deg = sector 66
    assert scan(pole, q=yaw_q(30.0))[66] == 950


def test_capsules_above_or_below_the_scan_plane_are_not_seen():
    # vehicle 10 m up (z = -10); the pole's axis spans z -22 .. -18 (18 to 22 m up), r = 1
    high = one(c=(10.0, 0.0, -20.0), r=1.0, hh=2.0)
    low = one(c=(10.0, 0.0, -2.0), r=1.0, hh=1.0)  # axis 1 .. 3 m up, top of the cap at 4 m
    assert set(scan(high, position=(0, 0, -10))) == {NONE}
    assert set(scan(low, position=(0, 0, -10))) == {NONE}
    # the same pole is seen from inside its height, with its full radius
    assert scan(high, position=(0, 0, -21.5))[0] == 900
    assert scan(low, position=(0, 0, -2.0))[0] == 900


def test_a_cap_cut_by_the_scan_plane_shows_the_cut_radius():
    # sphere r = 1 centred 0.6 m above the vehicle: the plane cuts a disc of
    # rho = sqrt(1 - 0.36) = 0.8, so the wall is 10 - 0.8 = 9.2 m away
    ball = one(c=(10.0, 0.0, -10.6), r=1.0, hh=0.0)
    assert scan(ball, position=(0, 0, -10))[0] == 920
    # a capsule's cap: axis ends 0.6 m below the vehicle, the same cut
    pole = one(c=(10.0, 0.0, -5.0), r=1.0, hh=4.4)  # axis -9.4 .. -0.6
    assert scan(pole, position=(0, 0, -10))[0] == 920
    # just touching (gap == r) is not seen
    assert set(scan(one(c=(10.0, 0.0, -11.0), r=1.0), position=(0, 0, -10))) == {NONE}


def test_the_nearest_obstacle_in_a_sector_wins():
    s = ObstacleSet.from_lists(
        ["far", "near"], [(30.0, 0.0, 0.0), (12.0, 0.5, 0.0)], [1.0, 0.5], None, [5.0, 5.0]
    )
    d = scan(s)
    near = math.hypot(12.0, 0.5) - 0.5
    assert d[0] == math.floor(near * 100)


def test_range_limits_saturate_near_and_report_nothing_far():
    assert scan(one(c=(40.4, 0.0, 0.0), r=0.5, hh=1.0))[0] == 3990  # 39.9 m: in range
    assert scan(one(c=(40.6, 0.0, 0.0), r=0.5, hh=1.0))[0] == NONE  # 40.1 m: beyond 40 m
    assert scan(one(c=(0.6, 0.0, 0.0), r=0.5, hh=1.0))[0] == 20  # 0.1 m: saturates at 0.2 m
    # inside an obstacle: every sector reads the minimum
    assert set(scan(one(c=(0.2, 0.1, 0.0), r=0.5, hh=1.0))) == {20}
    # with no minimum range, contact still reads 1 cm (ArduPilot ignores 0)
    assert set(scan(one(c=(0.2, 0.1, 0.0), r=0.5, hh=1.0), min_range_m=0.0)) == {1}


def test_no_obstacle_encoding_and_message_fields():
    b = ObstacleBroadcaster(config=only("obstacle_distance", max_range_m=25.0, min_range_m=0.5))
    msg = b.obstacle_distance(1.25, ObstacleSet.empty(), ORIGIN, LEVEL)
    assert set(msg.distances) == {2501}
    assert (msg.min_distance, msg.max_distance) == (50, 2500)
    assert (msg.increment, msg.increment_f, msg.angle_offset) == (5, 5.0, 0.0)
    assert msg.frame == mav.MAV_FRAME_BODY_FRD
    assert msg.sensor_type == mav.MAV_DISTANCE_SENSOR_LASER
    assert msg.time_usec == 1_250_000
    unknown = scan(ObstacleSet.empty(), no_obstacle="uint16_max")
    assert set(unknown) == {UINT16_MAX}
    local = ObstacleBroadcaster(config=only("obstacle_distance", frame="local_ned"))
    assert local.obstacle_distance(0, ObstacleSet.empty(), ORIGIN, LEVEL).frame == 1


def test_the_message_packs_and_decodes_with_pymavlink():
    link = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = ObstacleBroadcaster(config=only("obstacle_distance")).obstacle_distance(
        3.0, one(hh=10.0), ORIGIN, LEVEL
    )
    back = link.decode(bytearray(msg.pack(link)))
    assert back.get_type() == "OBSTACLE_DISTANCE"
    assert list(back.distances) == list(msg.distances)
    assert back.frame == mav.MAV_FRAME_BODY_FRD


def brute_force(centres, radii, hh, p, first, inc, count=72, rays=64) -> list[float]:
    """Reference: sample rays in each wedge (edges and the exact bearings included)."""
    out = []
    discs = []
    for (cx, cy, cz), r, h in zip(centres, radii, hh, strict=True):
        gap = abs(p[2] - min(max(p[2], cz - h), cz + h))
        if gap < r:
            discs.append((cx - p[0], cy - p[1], math.sqrt(r * r - gap * gap)))
    for j in range(count):
        centre = first + j * inc
        angles = [centre - inc / 2 + inc * k / rays for k in range(rays + 1)]
        for dx, dy, _ in discs:  # the bearing itself, when it falls inside the wedge
            b = math.atan2(dy, dx)
            off = (b - centre + math.pi) % (2 * math.pi) - math.pi
            if abs(off) <= inc / 2:
                angles.append(centre + off)
        best = math.inf
        for a in angles:
            ux, uy = math.cos(a), math.sin(a)
            for dx, dy, rho in discs:
                if dx * dx + dy * dy <= rho * rho:
                    best = 0.0
                    continue
                along = ux * dx + uy * dy
                disc = along * along - (dx * dx + dy * dy - rho * rho)
                if along > 0 and disc >= 0:
                    best = min(best, along - math.sqrt(disc))
        out.append(best)
    return out


coord = st.floats(-30, 30, allow_nan=False)


@given(
    st.lists(
        st.tuples(coord, coord, st.floats(-8, 0), st.floats(0.05, 4), st.floats(0, 3)),
        min_size=1,
        max_size=6,
    ),
    st.floats(-math.pi, math.pi),
)
def test_property_the_vectorised_scan_matches_a_brute_force_ray_cast(obs, first):
    centres = np.array([o[:3] for o in obs])
    radii = np.array([o[3] for o in obs])
    hh = np.array([o[4] for o in obs])
    p = np.array([0.3, -0.2, -4.0])
    got = sector_distances(centres, radii, hh, p, first_bearing_rad=first, increment_rad=FIVE)
    want = brute_force(centres.tolist(), radii.tolist(), hh.tolist(), p.tolist(), first, FIVE)
    for g, w in zip(got.tolist(), want, strict=True):
        if math.isinf(w):
            assert math.isinf(g)
        else:
            assert g == pytest.approx(w, abs=1e-7)


# -- OBSTACLE_DISTANCE_3D -------------------------------------------------------------------------


def three_d(b, obstacles, p=ORIGIN, q=LEVEL, t=0.0):
    return b.obstacle_distance_3d(t, obstacles, np.asarray(p, float), q)


def test_3d_reports_the_closest_surface_point_in_local_ned():
    b = ObstacleBroadcaster(config=only("obstacle_distance_3d"))
    (m,) = three_d(b, one(c=(10.0, 0.0, 0.0), r=0.5, hh=5.0), t=2.5)
    assert (m.x, m.y, m.z) == pytest.approx((9.5, 0.0, 0.0))
    assert m.frame == mav.MAV_FRAME_LOCAL_NED
    assert m.time_boot_ms == 2500
    assert (m.min_distance, m.max_distance) == (0.0, 100.0)
    # above the pole's top (axis -5 .. 5; vehicle at z = -10): nearest the top cap
    (m,) = three_d(b, one(c=(10.0, 0.0, 0.0), r=0.5, hh=5.0), p=(0.0, 0.0, -10.0))
    w = np.array([-10.0, 0.0, -5.0])
    want = np.array([10.0, 0.0, -5.0]) + 0.5 * w / np.linalg.norm(w)
    assert (m.x, m.y, m.z) == pytest.approx(tuple(want))
    # from inside, the nearest surface point (straight out from the axis)
    (m,) = three_d(b, one(c=(0.0, 0.0, 0.0), r=2.0, hh=1.0), p=(0.0, 0.5, 0.0))
    assert (m.x, m.y, m.z) == pytest.approx((0.0, 2.0, 0.0))


def test_3d_centre_option_and_body_frame():
    c = only("obstacle_distance_3d", point="centre")
    (m,) = three_d(ObstacleBroadcaster(config=c), one(c=(10.0, 3.0, -2.0)))
    assert (m.x, m.y, m.z) == pytest.approx((10.0, 3.0, -2.0))
    body = ObstacleBroadcaster(config=only("obstacle_distance_3d", frame="body_frd"))
    # facing east from (1, 1, -2): the point 8.5 m north of the vehicle is on the left (-y)
    (m,) = three_d(body, one(c=(10.0, 1.0, -2.0), r=0.5), p=(1.0, 1.0, -2.0), q=yaw_q(90.0))
    assert m.frame == mav.MAV_FRAME_BODY_FRD
    assert (m.x, m.y, m.z) == pytest.approx((0.0, -8.5, 0.0), abs=1e-9)
    # pitched up 90 deg (nose up), a point straight above is dead ahead
    pitch = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])
    (m,) = three_d(body, one(c=(0.0, 0.0, -10.0), r=1.0), q=pitch)
    assert (m.x, m.y, m.z) == pytest.approx((9.0, 0.0, 0.0), abs=1e-9)


def test_3d_ids_are_stable_per_obstacle_across_steps_order_and_new_obstacles():
    b = ObstacleBroadcaster(config=only("obstacle_distance_3d"))
    first = ObstacleSet.from_lists(["a", "b"], [(5, 0, 0), (0, 5, 0)], [1, 1])
    ids1 = {round(m.x): m.obstacle_id for m in three_d(b, first)}
    assert ids1 == {4: 0, 0: 1}
    later = ObstacleSet.from_lists(["c", "b", "a"], [(-5, 0, 0), (0, 5, 0), (5, 0, 0)], [1, 1, 1])
    got = [m.obstacle_id for m in three_d(b, later, t=1.0)]
    assert got == [2, 1, 0]
    assert b.obstacle_id("a") == 0
    assert b.obstacle_id("c") == 2


def test_3d_in_range_only_and_shared_timestamp():
    b = ObstacleBroadcaster(config=only("obstacle_distance_3d", in_range_only=True, max_range_m=20))
    s = ObstacleSet.from_lists(
        ["in", "edge", "out"], [(10, 0, 0), (20.5, 0, 0), (20.6, 0, 0)], [0.5, 0.5, 0.5]
    )
    msgs = three_d(b, s, t=7.0)
    assert [m.obstacle_id for m in msgs] == [0, 1]
    assert {m.time_boot_ms for m in msgs} == {7000}
    assert three_d(b, ObstacleSet.empty()) == []


def test_3d_ids_run_out_at_uint16_max():
    b = ObstacleBroadcaster(config=only("obstacle_distance_3d"))
    for i in range(UINT16_MAX):
        b.obstacle_id(f"o{i}")
    assert b.obstacle_id("o65534") == 65534
    assert b.obstacle_id("one-too-many") == UINT16_MAX
    (m,) = three_d(b, one(oid="one-too-many"))
    assert m.obstacle_id == UINT16_MAX
    assert b.stats.ids_exhausted == 1


# -- ADSB_VEHICLE ----------------------------------------------------------------------------------

HOME = HomeConfig(latitude_deg=47.397742, longitude_deg=8.545594, altitude_amsl_m=488.0)


def moving(oid, transponder=True, **motion) -> ObstacleConfig:
    return ObstacleConfig(
        id=oid,
        center_ned_m=(30.0, -20.0, -15.0),
        radius_m=0.8,
        motion={"kind": "linear", "velocity_ned_mps": (3.0, 4.0, -1.0)} if motion == {} else motion,
        transponder=transponder,
    )


def test_adsb_fields_for_a_moving_transponder():
    cfgs = [
        moving("intruder-1"),
        moving("silent", transponder=False),
        ObstacleConfig(id="mast", center_ned_m=(0, 0, 0), radius_m=1, transponder=True),
    ]
    b = ObstacleBroadcaster.for_obstacles(cfgs, config=only("adsb"), home=HOME)
    assert b.transponder_ids == {"intruder-1"}  # static or silent obstacles send nothing
    world = World(cfgs, GeofenceConfig())
    (m,) = b.adsb_vehicles(world.snapshot())
    lat, lon, alt = ned_to_global(30.0, -20.0, -15.0, 47.397742, 8.545594, 488.0)
    assert alt == 503.0
    assert (m.lat, m.lon, m.altitude) == (round(lat * 1e7), round(lon * 1e7), 503_000)
    assert m.altitude_type == mav.ADSB_ALTITUDE_TYPE_GEOMETRIC
    assert m.heading == round(math.degrees(math.atan2(4.0, 3.0)) * 100)  # 53.13 deg
    assert m.hor_velocity == 500
    assert m.ver_velocity == 100  # climbing 1 m/s (NED down is -1)
    assert m.callsign == "INTRUDER"
    assert m.emitter_type == mav.ADSB_EMITTER_TYPE_UAV
    want = (
        mav.ADSB_FLAGS_VALID_COORDS
        | mav.ADSB_FLAGS_VALID_ALTITUDE
        | mav.ADSB_FLAGS_VALID_HEADING
        | mav.ADSB_FLAGS_VALID_VELOCITY
        | mav.ADSB_FLAGS_VALID_CALLSIGN
        | mav.ADSB_FLAGS_VERTICAL_VELOCITY_VALID
        | mav.ADSB_FLAGS_SIMULATED
    )
    assert m.flags == want
    assert not m.flags & mav.ADSB_FLAGS_VALID_SQUAWK
    assert (m.tslc, m.squawk) == (0, 0)
    assert 0 < m.ICAO_address <= 0xFFFFFF
    link = mav.MAVLink(None, srcSystem=1, srcComponent=156)
    back = link.decode(bytearray(m.pack(link)))
    assert (back.callsign, back.ICAO_address) == ("INTRUDER", m.ICAO_address)


def test_adsb_heading_is_invalid_when_hovering_and_headings_wrap():
    b = ObstacleBroadcaster(config=only("adsb"), transponder_ids=["h", "w"])
    s = ObstacleSet.from_lists(
        ["h", "w"], [(0, 0, -5), (0, 0, -5)], [1, 1], [(0.05, 0.0, 0.5), (1.0, -1e-9, 0.0)]
    )
    hover, west = b.adsb_vehicles(s)
    assert not hover.flags & mav.ADSB_FLAGS_VALID_HEADING
    assert hover.heading == 0
    assert hover.ver_velocity == -50
    assert west.flags & mav.ADSB_FLAGS_VALID_HEADING
    assert 0 <= west.heading < 36000  # 359.99999 deg rounds to 0, never 36000
    b2 = ObstacleBroadcaster(config=only("adsb", simulated=False), transponder_ids=["w"])
    (m,) = b2.adsb_vehicles(s)
    assert not m.flags & mav.ADSB_FLAGS_SIMULATED


def test_icao_addresses_and_callsigns_are_stable_across_broadcasters():
    a = ObstacleBroadcaster(transponder_ids=["x"])
    b = ObstacleBroadcaster(transponder_ids=["x"])
    assert b.icao_address("other") != b.icao_address("x")
    assert a.icao_address("x") == b.icao_address("x")  # independent of order and process
    many = {a.icao_address(f"id-{i}") for i in range(5000)}
    assert len(many) == 5000  # collisions are probed past
    s = ObstacleSet.from_lists(["~~~"], [(0, 0, 0)], [1], [(1, 0, 0)])
    (m,) = ObstacleBroadcaster(transponder_ids=["~~~"]).adsb_vehicles(s)
    assert m.callsign.startswith("OBS")
    assert len(m.callsign) == 8


# -- the step: rates, switches, the payload -----------------------------------------------------


def fly(b: ObstacleBroadcaster, seconds: float, tick_s: float, obstacles: ObstacleSet):
    ticks = range(round(seconds / tick_s))
    return [b.step(k * tick_s, obstacles, (0.0, 0.0, -5.0), LEVEL) for k in ticks]


def test_each_kind_at_its_own_rate_in_simulated_time():
    cfg = BroadcastConfig(
        obstacle_distance=SectorScanConfig(rate_hz=10),
        obstacle_distance_3d=Obstacle3dConfig(rate_hz=5),
        adsb=AdsbConfig(rate_hz=2),
        mqtt=MqttFeedConfig(rate_hz=4),
    )
    s = ObstacleSet.from_lists(["a", "b"], [(5, 0, -5), (0, 5, -5)], [1, 1], [(1, 0, 0), (0, 0, 0)])
    b = ObstacleBroadcaster(config=cfg, transponder_ids=["a"])
    outs = fly(b, 2.0, 0.01, s)
    kinds = [m.get_type() for o in outs for m in o.messages]
    assert kinds.count("OBSTACLE_DISTANCE") == 20
    assert kinds.count("OBSTACLE_DISTANCE_3D") == 2 * 10
    assert kinds.count("ADSB_VEHICLE") == 4
    payloads = [o.payload for o in outs if o.payload is not None]
    assert len(payloads) == 8
    feeds = [decode_payload(p) for p in payloads]
    assert [f.seq for f in feeds] == list(range(8))
    assert [f.t_s for f in feeds] == pytest.approx([0.25 * k for k in range(8)])
    assert feeds[0].source == "sim_bridge"
    assert {o.ttl_s for o in feeds[0].obstacles} == {1.0}
    assert b.stats.obstacle_distance == 20
    assert b.stats.payloads == 8


def test_a_coarse_tick_sends_once_per_tick_without_bursts():
    b = ObstacleBroadcaster(config=only("obstacle_distance", rate_hz=50))
    outs = fly(b, 1.0, 0.1, one())
    assert [len(o.messages) for o in outs] == [1] * 10


def test_disabled_kinds_send_nothing():
    off = BroadcastConfig(
        obstacle_distance=SectorScanConfig(enabled=False),
        obstacle_distance_3d=Obstacle3dConfig(enabled=False),
        adsb=AdsbConfig(enabled=False),
        mqtt=MqttFeedConfig(enabled=False),
    )
    outs = fly(ObstacleBroadcaster(config=off, transponder_ids=["o"]), 1.0, 0.01, one())
    assert all(not o.messages and o.payload is None for o in outs)
    mqtt_only = fly(ObstacleBroadcaster(config=only("mqtt")), 1.0, 0.01, one())
    assert sum(o.payload is not None for o in mqtt_only) == 10
    assert all(not o.messages for o in mqtt_only)


def test_the_payload_is_the_same_snapshot_as_the_messages():
    cfgs = [
        ObstacleConfig(
            id="mover",
            center_ned_m=(10.0, 0.0, -5.0),
            radius_m=0.5,
            half_height_m=2.0,
            motion={"kind": "linear", "velocity_ned_mps": (0.0, 1.0, 0.0)},
            transponder=True,
        )
    ]
    world = World(cfgs, GeofenceConfig())
    b = ObstacleBroadcaster.for_obstacles(cfgs)
    world.advance_to(2.0)
    out = b.step(2.0, world.snapshot(), (0.0, 0.0, -5.0), LEVEL)
    assert out.payload is not None
    feed = decode_payload(out.payload)
    (o,) = feed.obstacles
    assert o.position_ned_m == pytest.approx((10.0, 2.0, -5.0))
    assert o.velocity_ned_mps == pytest.approx((0.0, 1.0, 0.0))
    (m3,) = [m for m in out.messages if m.get_type() == "OBSTACLE_DISTANCE_3D"]
    direction = np.array([10.0, 2.0]) / math.hypot(10.0, 2.0)
    assert (m3.x, m3.y) == pytest.approx(tuple(np.array([10.0, 2.0]) - 0.5 * direction))
    (od,) = [m for m in out.messages if m.get_type() == "OBSTACLE_DISTANCE"]
    assert min(od.distances) == math.floor((math.hypot(10.0, 2.0) - 0.5) * 100)
    assert any(m.get_type() == "ADSB_VEHICLE" for m in out.messages)


def test_a_snapshot_too_large_to_encode_is_counted_not_raised():
    n = 6000
    s = ObstacleSet.from_lists(
        [f"a-rather-long-obstacle-identifier-{i}" for i in range(n)],
        np.random.default_rng(0).uniform(-500, 500, (n, 3)),
        np.full(n, 0.123456789),
    )
    b = ObstacleBroadcaster(config=only("mqtt"))
    assert b.step(0.0, s, ORIGIN, LEVEL).payload is None
    assert b.stats.payload_errors == 1
    assert b.last_error is not None
    assert b.last_error.kind.value == "too_large"


def test_misuse_is_refused():
    b = ObstacleBroadcaster()
    b.step(1.0, one(), ORIGIN, LEVEL)
    with pytest.raises(BroadcastError, match="back"):
        b.step(0.5, one(), ORIGIN, LEVEL)
    for t in (math.nan, -1.0, math.inf):
        with pytest.raises(BroadcastError):
            ObstacleBroadcaster().step(t, one(), ORIGIN, LEVEL)
    with pytest.raises(BroadcastError):
        b.step(2.0, one(), (0.0, 0.0), LEVEL)
    with pytest.raises(BroadcastError):
        b.step(2.0, one(), (0.0, math.nan, 0.0), LEVEL)
    with pytest.raises(BroadcastError):
        b.step(2.0, one(), ORIGIN, (0.0, 0.0, 0.0, 0.0))
    with pytest.raises(BroadcastError):
        ObstacleBroadcaster(transponder_ids="abc")
    with pytest.raises(BroadcastError):
        ObstacleBroadcaster(config={"adsb": {}})  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("model", "data"),
    [
        (SectorScanConfig, {"min_range_m": 5.0, "max_range_m": 5.0}),
        (SectorScanConfig, {"max_range_m": 700.0}),
        (SectorScanConfig, {"rate_hz": 0.0}),
        (SectorScanConfig, {"frame": "global"}),
        (Obstacle3dConfig, {"point": "middle"}),
        (AdsbConfig, {"emitter_type": "jumbo"}),
        (MqttFeedConfig, {"ttl_s": 0.0}),
        (BroadcastConfig, {"radar": {}}),
    ],
)
def test_bad_configuration_fails_naming_the_field(model, data):
    with pytest.raises(ValidationError):
        model.model_validate(data)
