"""The world's broadcasts come from their sensors' components on the vehicle's system id
(OBSTACLE_DISTANCE and OBSTACLE_DISTANCE_3D from 196, ADSB_VEHICLE from 156), each with its
own unbroken sequence, signed on a signed link, and the companion's parser takes them."""

from __future__ import annotations

import collections

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.link.codec import MavlinkCodec
from companion.obstacles.mavlink import MavlinkObstacleParser, VehiclePose
from sim_bridge.broadcast import BroadcastConfig
from sim_bridge.scenario import load_scenario
from sim_bridge.session import SessionConfig, SitlSession

PAPER = load_scenario("paper")
KEY = bytes(range(32))


def _fly(config: SessionConfig, n_links: int = 2, frames: int = 60):
    sess = SitlSession(PAPER, config, n_links=n_links)
    out = []
    for k in range(1, frames + 1):
        sess.advance(k * 0.02)
        out.extend(sess.outgoing())
    return sess, out


def _receive(frames, link: int, key: bytes | None = None):
    rx = MavlinkCodec(
        system_id=255,
        component_id=190,
        signing_key=key,
        timestamp_source=(lambda: 0) if key else None,
    )
    msgs = [m for lk, f in frames if lk == link for m in rx.receive_datagram(f)]
    return rx, msgs


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_each_kind_comes_from_its_component_with_its_own_sequence(signed):
    cfg = SessionConfig(signing_key_hex=KEY.hex() if signed else None)
    _, frames = _fly(cfg)
    for link in (0, 1):
        rx, msgs = _receive(frames, link, KEY if signed else None)
        by_comp = collections.defaultdict(set)
        for m in msgs:
            assert m.get_srcSystem() == 1
            by_comp[m.get_srcComponent()].add(m.get_type())
        assert by_comp[mav.MAV_COMP_ID_OBSTACLE_AVOIDANCE] == {
            "OBSTACLE_DISTANCE",
            "OBSTACLE_DISTANCE_3D",
        }
        assert by_comp[mav.MAV_COMP_ID_ADSB] == {"ADSB_VEHICLE"}
        assert {"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE"} <= by_comp[1]
        assert not by_comp[1] & {"OBSTACLE_DISTANCE", "OBSTACLE_DISTANCE_3D", "ADSB_VEHICLE"}
        assert rx.stats.lost == 0  # one sequence per sender
        assert rx.stats.dropped_frames == 0
        if signed:
            assert all(m.get_signed() for m in msgs)


def test_the_components_are_configurable():
    cast = BroadcastConfig.model_validate(
        {"obstacle_distance": {"component_id": 158}, "adsb": {"component_id": 1}}
    )
    _, frames = _fly(SessionConfig(broadcast=cast), n_links=1)
    _, msgs = _receive(frames, 0)
    comp = {m.get_type(): m.get_srcComponent() for m in msgs}
    assert comp["OBSTACLE_DISTANCE"] == 158
    assert comp["OBSTACLE_DISTANCE_3D"] == mav.MAV_COMP_ID_OBSTACLE_AVOIDANCE
    assert comp["ADSB_VEHICLE"] == 1


def test_the_companion_parser_takes_them_from_the_vehicle_system():
    sess, frames = _fly(SessionConfig(), n_links=1)
    _, msgs = _receive(frames, 0)
    parser = MavlinkObstacleParser()
    st = sess.autopilot.state
    pose = VehiclePose.from_euler(tuple(st.position_ned_m.tolist()), *sess.autopilot.euler())
    home = sess.config.sitl.home
    home_wgs84 = (home.latitude_deg, home.longitude_deg, home.altitude_amsl_m)
    ids: set[str] = set()
    for m in msgs:
        if m.get_type() in ("OBSTACLE_DISTANCE", "OBSTACLE_DISTANCE_3D", "ADSB_VEHICLE"):
            up = parser.parse(m, pose=pose, home_wgs84=home_wgs84)
            assert up is not None, m.get_type()
            ids.update(up.obstacles.ids)
    assert any(i.startswith("mav3d:1.196:") for i in ids)
    assert any(i.startswith("ICAO-") or i.isupper() for i in ids)  # the ADS-B mover(s)
    assert sum(parser.stats.bad.values()) == 0
