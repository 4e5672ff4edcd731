"""``companion report`` from the log alone: the mission it names and the obstacle record.

The daemon's tlog names the scenario flown (``FPID mission: <name>``) and records the
obstacle set each plan used (companion/obstacles/record.py). Without ``--config`` the
report takes the nominal path, workspace and limits from that scenario, and the obstacles
from the record.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from companion import records
from companion.core import CompanionCore
from companion.io.tlog import LINK_SENT, TlogWriter, iter_tlog
from companion.link.codec import MavlinkCodec, build_message
from companion.mission.models import CircularMotion
from companion.mission.world import World
from companion.obstacles.record import ObstacleRecorder
from companion.planner.types import ObstacleSet
from companion.report.analysis import (
    load_report_config,
    nominal_path_points,
    obstacle_tracks,
    resolve_mission,
    summarize,
)
from companion.report.cli import make_report
from companion.report.data import read_flight, record_tracks
from companion.settings import CompanionConfig
from companion.tlogread import mission_name
from sim_bridge.scenario import load_scenario

DPI = 40
CROSSING = load_scenario("crossing")


def test_the_mission_the_daemon_records_is_the_mission_the_readers_find() -> None:
    """The daemon's core writes the mission record; the one tlog reader (the report's and
    the replay's) reads the same name back from the recorder's component."""
    core = CompanionCore(CompanionConfig(), CROSSING.mission())
    msg = MavlinkCodec(system_id=255, component_id=190).receive_frame(core.mission_record())
    assert msg is not None
    assert msg.get_srcComponent() == records.RECORDER_COMPONENT_ID
    assert mission_name(msg) == "crossing"


def _assert_crossing_config(cfg) -> None:
    """The overlay is the crossing scenario's: its straight path, workspace and limits."""
    assert cfg.scenario is not None
    assert cfg.scenario.name == "crossing"
    assert not cfg.explicit
    nominal = nominal_path_points(cfg)
    assert nominal is not None
    # crossing: waypoints (-40, 0, -15) -> (40, 0, -15); the paper's helix is neither
    # straight nor at 15 m
    np.testing.assert_allclose(nominal[0], [-40.0, 0.0, -15.0], atol=1e-9)
    np.testing.assert_allclose(nominal[-1], [40.0, 0.0, -15.0], atol=1e-9)
    np.testing.assert_allclose(nominal[:, 1:], np.tile([0.0, -15.0], (len(nominal), 1)))
    ws = cfg.workspace
    assert ws is not None
    assert ws.radius_m == 50.0
    assert ws.max_altitude_m == 40.0
    assert cfg.limits == CROSSING.limits
    assert cfg.vehicle_radius_m == CROSSING.planner.vehicle_radius_m


# -- the recorded crossing flight (MAVLink obstacle feed) -----------------------------------


@pytest.fixture(scope="module")
def crossing_no_config(crossing_flight: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("crossing_no_config")
    return out, make_report(crossing_flight / "flight.tlog", out, dpi=DPI)


def test_crossing_without_config_flies_the_mission_the_log_names(crossing_no_config) -> None:
    out, result = crossing_no_config
    assert result.data is not None
    assert result.data.missions == ["crossing"]
    assert result.config is not None
    _assert_crossing_config(result.config)
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "named by the log&#x27;s mission record" in page
    assert "paper" not in page.split("<h2>Summary</h2>")[0]
    # the summary's limits are crossing's (max horizontal speed limit 8.00 m/s there)
    row = re.search(r"max horizontal speed / limit.*?</tr>", page)
    assert row is not None
    assert f"/ {CROSSING.limits.max_speed_horizontal_mps:.2f}" in row.group(0)


def test_crossing_without_config_uses_the_obstacle_record(
    crossing_flight: Path, crossing_no_config
) -> None:
    """The crossing fixture feeds obstacles over MAVLink: the planner knew the static mast
    (the configuration's, true size), OBSTACLE_DISTANCE_3D points (mav3d:*, 0.5 m assumed
    radius), ADS-B traffic (DRONEC, 1.0 m guessed) and OBSTACLE_DISTANCE sectors; the
    record has exactly those, under the ids the planner used."""
    out, result = crossing_no_config
    data = result.data
    assert data is not None
    assert data.record_snapshots > 20
    assert data.record_incomplete == 0
    tracks, source = obstacle_tracks(data, result.config)
    assert source.startswith("recorded by the companion")
    assert {t.source for t in tracks} == {"record"}
    by_id = {t.id: t for t in tracks}
    assert {"mast", "DRONEC", "mav3d:1.196:2"} <= set(by_id)
    assert (by_id["mast"].radius_m, by_id["mast"].half_height_m) == pytest.approx((0.8, 15.0))
    assert by_id["DRONEC"].radius_m == pytest.approx(1.0)  # the daemon's adsb_radius_m
    assert by_id["mav3d:1.196:2"].radius_m == pytest.approx(0.5)  # mavlink_point_radius_m
    metrics = json.loads((crossing_flight / "metrics.json").read_text())
    control = result.data and summarize(data, result.config, tracks)[1]
    assert control.name == "companion in control"
    # the mast is static and recorded exactly (float32 of 5, 1, -15): demo's number
    assert control.min_clearance_by_obstacle_m["mast"] == pytest.approx(
        metrics["min_clearance_by_obstacle_m"]["mast"], abs=1e-3
    )
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "id='obstacle-source'" in page
    assert "interpolated between its two recorded centres" in page
    assert "min clearance to DRONEC" in page


def test_without_the_record_the_log_reports_and_the_default_config_are_used(
    crossing_flight: Path, tmp_path: Path
) -> None:
    """The same flight with the recorder's frames taken out (an older daemon's log): the
    obstacles are OBSTACLE_DISTANCE_3D / ADSB_VEHICLE reports, the configuration the
    default one, as before the record existed."""
    log = tmp_path / "no_record.tlog"
    codec = MavlinkCodec(system_id=250, component_id=250)
    kept = 0
    with TlogWriter(path=log) as w:
        for rec in iter_tlog(crossing_flight / "flight.tlog"):
            msg = codec.receive_frame(rec.frame)
            if msg is not None and msg.get_srcComponent() == records.RECORDER_COMPONENT_ID:
                continue
            w.write(rec.timestamp_us & ~3, rec.frame, link=rec.timestamp_us & 3)
            kept += 1
    assert kept > 1000
    data = read_flight(log)
    assert data.missions == []
    assert data.record_snapshots == 0
    assert data.record_tracks == []
    cfg, _ = load_report_config(None, recorded_by_companion=True, mission=data.mission)
    assert cfg.scenario is not None
    assert cfg.scenario.name != "crossing"  # the default configuration's
    tracks, source = obstacle_tracks(data, cfg)
    assert source.startswith("reported in the log")
    assert {t.source for t in tracks} == {"OBSTACLE_DISTANCE_3D", "ADSB_VEHICLE"}


# -- a crossing flight with the MQTT feed: the scenario's ids in the record -----------------


# ``crossing_mqtt_flight``: the session's MQTT-fed crossing flight (tests/flights.py)


def test_mqtt_flight_without_config_has_the_scenarios_obstacles(
    crossing_mqtt_flight: Path, tmp_path: Path
) -> None:
    """No --config: the nominal path is crossing's, the record gives the scenario's ids
    with their true sizes, and each one's closest clearance is demo's (its metrics.json,
    computed from the simulated truth) within a bound the test derives: the distance to a
    capsule's surface moves by at most as much as its centre, so the two minima differ by
    at most the largest distance between the recorded centre (interpolated as the report
    does) and the true one at the same position times. That gap is the record's own: a
    centre is as the feed last reported it (sim-bridge publishes at 10 Hz of simulated
    time, and the MQTT round trip in wall time is stretched by the lockstep's speed-up),
    plus the corner a linear interpolation cuts where the balloon bounces; float32 adds
    ~1e-5 m."""
    result = make_report(crossing_mqtt_flight / "flight.tlog", tmp_path, dpi=DPI)
    data, cfg = result.data, result.config
    assert data is not None
    assert cfg is not None
    _assert_crossing_config(cfg)
    tracks, source = obstacle_tracks(data, cfg)
    assert source.startswith("recorded by the companion")
    by_id = {t.id: t for t in tracks}
    truth_ids = [o.id for o in CROSSING.obstacles]
    assert set(truth_ids) <= set(by_id)  # bird_a, bird_b, drone_c, balloon, mast
    for o in CROSSING.obstacles:  # the true sizes, not guesses
        assert by_id[o.id].radius_m == pytest.approx(o.radius_m, abs=1e-6)
        assert by_id[o.id].half_height_m == pytest.approx(o.half_height_m, abs=1e-6)
    metrics = json.loads((crossing_mqtt_flight / "metrics.json").read_text())
    want = metrics["min_clearance_by_obstacle_m"]
    control = summarize(data, cfg, tracks)[1]
    assert control.name == "companion in control"
    first = data.first_companion_setpoint_record
    assert first is not None
    sel = data.position_record > first
    t = data.position.t[sel]
    world = World(CROSSING.obstacles, CROSSING.workspace)
    true_c = np.zeros((len(truth_ids), t.size, 3))
    for i, ti in enumerate(t.tolist()):
        world.advance_to(max(ti, world.t_s))
        true_c[:, i] = world.snapshot().center_ned_m
    page = (tmp_path / "index.html").read_text(encoding="utf-8")
    for k, oid in enumerate(truth_ids):
        rec_c = by_id[oid].center_ned_m[sel]
        assert np.all(np.isfinite(rec_c)), f"{oid} not held over the whole window"
        bound = float(np.max(np.linalg.norm(rec_c - true_c[k], axis=1))) + 1e-3
        got = control.min_clearance_by_obstacle_m[oid]
        assert abs(got - want[oid]) <= bound, (oid, got, want[oid], bound)
        # and the record is close to the truth at all: its centres lag by well under
        # 1.5 s of the obstacle's motion (0.1-0.7 s measured)
        motion = CROSSING.obstacles[k].motion
        if motion is None:
            speed = 0.0
        elif isinstance(motion, CircularMotion):
            speed = motion.speed_mps
        else:
            speed = float(np.linalg.norm(motion.velocity_ned_mps))
        assert bound <= 1.5 * speed + 0.1, (oid, bound)
        assert f"min clearance to {oid}" in page
    assert control.min_clearance_by_obstacle_m["mast"] == pytest.approx(want["mast"], abs=1e-3)


# -- synthetic logs: the timeline between snapshots -----------------------------------------

T0_US = 1_700_000_000_000_000


Vec = tuple[float, float, float]


def _obstacles(rows: list[tuple[str, Vec, Vec, float, float]]) -> ObstacleSet:
    return ObstacleSet(
        tuple(r[0] for r in rows),
        np.array([r[1] for r in rows], dtype=np.float64).reshape(-1, 3),
        np.array([r[2] for r in rows], dtype=np.float64).reshape(-1, 3),
        np.array([r[3] for r in rows], dtype=np.float64),
        np.array([r[4] for r in rows], dtype=np.float64),
    )


A = ("A", (10.0, 5.0, -5.0), (0.0, 0.0, 0.0), 1.0, 0.0)  # static
#: B moves +x at 1 m/s; its velocity recorded at t = 2 is wrong on purpose (2 m/s), so
#: interpolating (1.5 at t = 2.5) and extrapolating (3.0) tell apart
SNAPSHOTS = {
    1000: [A, ("B", (0.0, 10.0, -5.0), (1.0, 0.0, 0.0), 0.5, 0.0)],
    2000: [A, ("B", (1.0, 10.0, -5.0), (2.0, 0.0, 0.0), 0.5, 0.0)],
    3000: [("B", (2.0, 10.0, -5.0), (1.0, 0.0, 0.0), 0.5, 0.0)],  # A expired
    4000: [A],  # B expired, A back
}
LAST_SENT_MS = 4500  # the daemon's last message: the last snapshot holds until then


def _write_recorded(path: Path, mission: str) -> None:
    """Positions at 50 Hz for 5 s (x = t, y = 0, z = -5), the mission record, the obstacle
    record of :data:`SNAPSHOTS` (encoded by the daemon's own recorder) and a companion
    NAMED_VALUE_FLOAT at :data:`LAST_SENT_MS`."""
    veh = MavlinkCodec(system_id=1, component_id=1)
    rec = MavlinkCodec(system_id=1, component_id=records.RECORDER_COMPONENT_ID)
    recorder = ObstacleRecorder(5.0)
    with TlogWriter(path=path) as w:
        text = f"{records.MISSION_PREFIX}{mission}"
        w.write(T0_US, rec.send(build_message("STATUSTEXT", severity=6, text=text)), link=LINK_SENT)
        for i in range(251):
            t_ms = 20 * i
            ts = T0_US + 100_000 + t_ms * 1000
            x = t_ms / 1000.0
            lpn = build_message(
                "LOCAL_POSITION_NED", time_boot_ms=t_ms, x=x, y=0.0, z=-5.0, vx=1.0, vy=0, vz=0
            )
            w.write(ts, veh.send(lpn), link=0)
            if t_ms in SNAPSHOTS:
                for m in recorder.encode(_obstacles(SNAPSHOTS[t_ms]), t_ms):
                    w.write(ts + 200, rec.send(m), link=LINK_SENT)
            if t_ms == LAST_SENT_MS:
                nv = build_message("NAMED_VALUE_FLOAT", time_boot_ms=t_ms, name="FPID_E", value=0)
                w.write(
                    ts + 300, MavlinkCodec(system_id=1, component_id=191).send(nv), link=LINK_SENT
                )


def test_record_timeline_expiry_interpolation_extrapolation(tmp_path: Path) -> None:
    log = tmp_path / "recorded.tlog"
    _write_recorded(log, "crossing")
    data = read_flight(log)
    assert data.missions == ["crossing"]
    assert data.record_snapshots == 4
    assert data.record_incomplete == 0
    tracks = {tr.id: tr for tr in data.record_tracks}
    assert set(tracks) == {"A", "B"}
    t = data.position.t
    x = t  # the vehicle's north position
    a, b = tracks["A"], tracks["B"]

    def at(ts: float) -> int:
        return int(np.argmin(np.abs(t - ts)))

    held_a = ((t >= 1.0) & (t < 3.0)) | ((t >= 4.0) & (t <= 4.5))
    held_b = (t >= 1.0) & (t < 4.0)
    assert np.array_equal(np.isfinite(a.distance_m), held_a)  # expired 3-4 s, after 4.5 s
    assert np.array_equal(np.isfinite(b.distance_m), held_b)  # nothing known before 1 s
    want_a = np.sqrt((x - 10.0) ** 2 + 25.0) - 1.0
    np.testing.assert_allclose(a.distance_m[held_a], want_a[held_a], atol=1e-5)
    # B between its snapshots: interpolated (truly at x = t - 1), not extrapolated with the
    # recorded 2 m/s ...
    np.testing.assert_allclose(b.center_ned_m[at(2.5)], [1.5, 10.0, -5.0], atol=1e-5)
    np.testing.assert_allclose(b.center_ned_m[at(1.5)], [0.5, 10.0, -5.0], atol=1e-5)
    # ... and after its last snapshot (it expires at 4 s): moved on with its velocity
    np.testing.assert_allclose(b.center_ned_m[at(3.5)], [2.5, 10.0, -5.0], atol=1e-5)
    want_b = np.hypot(1.0, 10.0) - 0.5  # 1 m behind the vehicle along x, 10 m aside
    np.testing.assert_allclose(b.distance_m[held_b], want_b, atol=1e-5)
    assert (a.radius_m, b.radius_m) == (1.0, 0.5)
    # the report uses the record, and the mission's scenario
    result = make_report(log, tmp_path / "out", dpi=DPI)
    assert result.config is not None
    assert result.config.scenario is not None
    assert result.config.scenario.name == "crossing"
    (whole,) = summarize(data, result.config, obstacle_tracks(data, result.config)[0])
    r = CROSSING.planner.vehicle_radius_m
    assert whole.min_clearance_by_obstacle_m["A"] == pytest.approx(
        float(want_a[held_a].min()) - r, abs=1e-5
    )
    assert whole.min_clearance_by_obstacle_m["B"] == pytest.approx(want_b - r, abs=1e-5)


def test_a_mission_that_does_not_resolve_falls_back_and_says_so(tmp_path: Path) -> None:
    log = tmp_path / "unknown.tlog"
    _write_recorded(log, "no_such_mission")
    result = make_report(log, tmp_path / "out", dpi=DPI)
    assert result.config is not None
    assert result.config.scenario is not None
    assert result.config.scenario.name != "no_such_mission"
    assert result.config.source.startswith("default configuration")
    page = (tmp_path / "out" / "index.html").read_text(encoding="utf-8")
    assert "no_such_mission" in page
    assert "does not resolve to a scenario" in page
    assert any("does not resolve" in n for n in result.notes)


@pytest.mark.parametrize(
    "name", ["../scenarios/crossing", "/etc/passwd", "crossing.toml", ".hidden", "a b", ""]
)
def test_a_mission_name_is_looked_up_only_as_a_plain_name(name: str) -> None:
    sc, why = resolve_mission(name)
    assert sc is None
    assert why


def test_resolve_mission_finds_every_shipped_scenario() -> None:
    for name in ("crossing", "forest", "paper", "trap"):
        sc, where = resolve_mission(name)
        assert sc is not None
        assert sc.name == name
        assert where.endswith(f"{name}.toml")


def test_record_tracks_pure_sessions_and_order() -> None:
    """A None snapshot (another daemon session starting) ends what was known; snapshots
    given out of order are sorted; an id only held while no position exists is left out."""
    t = np.linspace(0.0, 4.0, 41)
    pos = np.zeros((41, 3))
    c = ("C", (3.0, 4.0, 0.0), (0.0, 0.0, 0.0), 1.0, 0.0)
    d = ("D", (0.0, 0.0, 10.0), (0.0, 0.0, 0.0), 0.0, 2.0)
    snaps = [
        (2.0, None),
        (1.0, _obstacles([c, d])),
        (3.0, _obstacles([c])),
        (5.0, _obstacles([("E", (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 0.0)])),
    ]
    tracks = {tr.id: tr for tr in record_tracks(snaps, t, pos)}
    assert set(tracks) == {"C", "D"}  # E only after the last position
    held_c = ((t >= 1.0) & (t < 2.0)) | (t >= 3.0)
    assert np.array_equal(np.isfinite(tracks["C"].distance_m), held_c)
    np.testing.assert_allclose(tracks["C"].distance_m[held_c], 4.0)
    # D: a capsule 2 m half height centred 10 m below: 8 m to its bottom cap
    held_d = (t >= 1.0) & (t < 2.0)
    np.testing.assert_allclose(tracks["D"].distance_m[held_d], 8.0)
    assert not np.isfinite(tracks["D"].distance_m[~held_d]).any()
