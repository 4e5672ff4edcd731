"""A tlog as time series, for the flight report (no plotting here; numpy only).

Theory of operation
-------------------
:func:`read_flight` makes one pass over the file with :func:`companion.io.tlog.iter_tlog`
and :class:`companion.link.codec.MavlinkCodec` (every frame decoded, so the message counts
are those of valid messages, and the frames dropped are counted by reason), keeps the
messages the report draws, and then builds arrays from them:

Vehicle
    The ``(system, component)`` that sent the most LOCAL_POSITION_NED + GLOBAL_POSITION_INT
    (else the most ATTITUDE, else the first autopilot HEARTBEAT). Only its messages give
    the vehicle's state; the others are counted.

Time
    Report time ``t`` (s) is the vehicle's ``time_boot_ms`` of its LOCAL_POSITION_NED,
    GLOBAL_POSITION_INT and ATTITUDE ("clock events"), unshifted, so the first session of a
    simulated flight is in the scenario's own time. When the vehicle's clock goes back more
    than :data:`REBOOT_BACKSTEP_S` (a reboot, or another session appended to the file) or
    jumps forward far more than the recorder's clock did, a new segment starts where the
    last one ended plus the recorder's gap, so ``t`` keeps increasing. Every other message
    (wind, gains, setpoints, obstacles) takes the time of the last clock event before it
    in the file plus the recorder's time since then. A log with no clock event at all uses
    the recorder's clock from its first record.

Position
    LOCAL_POSITION_NED when the vehicle sends it. GLOBAL_POSITION_INT (lat/lon not both 0)
    fills the stretches with no LOCAL_POSITION_NED within :data:`FILL_GAP_S`: north and
    east from lat/lon around the local origin (GPS_GLOBAL_ORIGIN, else the origin
    HOME_POSITION implies: its lat/lon minus its local x, y; else the first GPS fix), down
    from ``relative_alt`` (height above home) placed at home's local height, then shifted
    by the median offset to LOCAL_POSITION_NED where both overlap (down always, north and
    east only when the origin is the first fix). Each sample is flagged with where it came
    from.

Obstacles in the log
    OBSTACLE_DISTANCE_3D and ADSB_VEHICLE through the companion's own parser
    (:class:`companion.obstacles.mavlink.MavlinkObstacleParser`, with the vehicle's pose
    and home at that moment, as the daemon does), one track per obstacle id. A 3-D report
    is a point on the obstacle's surface (sim-bridge and ArduPilot send the closest one), so
    its track has radius 0; an ADS-B report is a centre with the parser's radius. The
    distance of each report is from the vehicle's position at that time (interpolated).

The obstacle record (what the planner used)
    The daemon writes the obstacle set each plan used into its own tlog only, from the
    recorder's component (:data:`RECORDER_COMPONENT_ID`, MAV_COMP_ID_LOG):
    ``NAMED_VALUE_INT FPID_OBN`` opens a snapshot, DEBUG_VECT ``OBP/OBV/OBS<k>`` give each
    obstacle's centre, velocity and size, STATUSTEXT ``FPID obstacle <k>: <id>`` the ids
    (:mod:`companion.obstacles.record`; :class:`~companion.obstacles.record.ObstacleRecordReader`
    decodes them). A snapshot's time is its plan's ``time_boot_ms`` (the position sample the
    plan used) in the report's time. The recorder writes a snapshot only when the set
    changed, at most ``record.obstacles_hz`` (5 Hz by default, on the daemon's clock) and at
    once for an id never recorded before. So, between snapshots:

    * *membership* is the last snapshot at or before the time (the set was unchanged, or
      changed so shortly before the next snapshot that the rate limit held it back): an
      obstacle missing from a snapshot has expired (or left the feed) from that snapshot
      on and has no distance until a snapshot holds it again; before the first snapshot
      nothing is known;
    * *position*: linear between the obstacle's two recorded centres when the next snapshot
      still holds it (exact for a constant-velocity mover, never beyond the two recorded
      points), else the last recorded centre moved on with its recorded velocity
      (its last interval before it expires, or the log's last snapshot);
    * *size*: the radius and half height of the snapshot in effect;
    * the last snapshot of a daemon session holds until the daemon's last record in the
      log (its last message sent), and a new session (another ``FPID mission:`` record)
      starts with nothing known.

    Positions in a snapshot are as the feed last reported them (the store does not
    extrapolate), so a recorded centre can lag its snapshot's time by up to one feed
    period; values are float32.

The mission
    The daemon's first record in a tlog is a STATUSTEXT ``FPID mission: <scenario name>``
    from the recorder's component (:data:`MISSION_PREFIX`); :attr:`FlightData.missions`
    lists the names in file order (an appended file can hold several sessions).

The result, :class:`FlightData`, holds plain arrays; :mod:`companion.report.analysis`
adds the configuration (nominal path, scenario obstacles, limits) and the summary.
"""

from __future__ import annotations

import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.errors import CompanionError
from companion.geo import global_to_ned, ned_to_global
from companion.io.tlog import LINK_SENT, TlogStats, iter_tlog
from companion.link.codec import MavlinkCodec
from companion.obstacles.mavlink import MavlinkObstacleConfig, MavlinkObstacleParser, VehiclePose
from companion.obstacles.record import (
    COUNT_NAME,
    MISSION_PREFIX,
    RECORDER_COMPONENT_ID,
    ObstacleRecordReader,
)
from companion.planner.types import ObstacleSet

__all__ = [
    "FILL_GAP_S",
    "GAIN_NAMES",
    "MISSION_PREFIX",
    "REBOOT_BACKSTEP_S",
    "RECORDER_COMPONENT_ID",
    "FlightData",
    "NotATlogError",
    "ObstacleTrack",
    "Series",
    "read_flight",
    "record_tracks",
]

FloatArray = NDArray[np.float64]

#: A GLOBAL_POSITION_INT sample is used when no LOCAL_POSITION_NED is this close in time, s.
FILL_GAP_S: Final = 1.0
#: The vehicle's clock stepping back more than this starts a new segment, s.
REBOOT_BACKSTEP_S: Final = 1.0
#: ... and so does a forward jump this much larger than the recorder's clock advanced, s.
_FORWARD_JUMP_S: Final = 300.0
#: The companion's planner state (NAMED_VALUE_FLOAT names, companion/service.py).
GAIN_NAMES: Final = ("FPID_KA", "FPID_KB", "FPID_ZETA", "FPID_E", "FPID_DE", "FPID_EM")

#: kept only from the recorder's component (the obstacle record, the mission)
_RECORD_TYPES: Final = frozenset({"NAMED_VALUE_INT", "DEBUG_VECT", "STATUSTEXT"})

_CLOCK_TYPES: Final = frozenset({"LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE"})
_KEPT_TYPES: Final = _CLOCK_TYPES | {
    "HEARTBEAT",
    "HOME_POSITION",
    "GPS_GLOBAL_ORIGIN",
    "WIND_COV",
    "WIND",
    "NAMED_VALUE_FLOAT",
    "SET_POSITION_TARGET_LOCAL_NED",
    "OBSTACLE_DISTANCE_3D",
    "ADSB_VEHICLE",
}
#: Types that carry the vehicle's time_boot_ms when the vehicle, or the companion, sends them.
_STAMPED_TYPES: Final = frozenset(
    {
        "NAMED_VALUE_FLOAT",
        "NAMED_VALUE_INT",
        "SET_POSITION_TARGET_LOCAL_NED",
        "OBSTACLE_DISTANCE_3D",
    }
)
_MAV_AUTOPILOT_INVALID: Final = 8
_MAV_TYPE_GCS: Final = 6
# SET_POSITION_TARGET_LOCAL_NED type_mask: bits set = fields ignored
_MASK_VEL: Final = 0b111 << 3
_MASK_ACC: Final = 0b111 << 6
_MASK_FORCE: Final = 1 << 9


class NotATlogError(CompanionError):
    """The file holds no MAVLink message that decodes: it is not a telemetry log."""


@dataclass(frozen=True, slots=True)
class Series:
    """Samples at times ``t`` (s, report time): ``values`` has one row per sample."""

    t: FloatArray
    values: FloatArray

    @staticmethod
    def empty(width: int) -> Series:
        return Series(np.zeros(0), np.zeros((0, width)))

    @property
    def count(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True, slots=True)
class ObstacleTrack:
    """One obstacle over time: centre (or surface point), its radius, distance to its surface.

    ``distance_m`` is from the vehicle's centre to the obstacle's surface (negative inside),
    ``source`` says where the track came from ("OBSTACLE_DISTANCE_3D", "ADSB_VEHICLE",
    "scenario", "record"). A recorded track is sampled at every position time; where the
    obstacle was not in the set in effect its centre and distance are NaN. Its radius and
    half height are those in effect at its closest approach.
    """

    id: str
    source: str
    t: FloatArray
    center_ned_m: FloatArray  # (n, 3)
    radius_m: float
    half_height_m: float
    distance_m: FloatArray  # (n,)


@dataclass(slots=True)
class FlightData:
    """What the report draws, from one tlog (see the module notes)."""

    path: Path
    records: int = 0
    messages: int = 0
    message_counts: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)  # codec drops by reason
    tlog_stats: TlogStats = field(default_factory=TlogStats)
    first_unix_s: float | None = None
    last_unix_s: float | None = None
    vehicle: tuple[int, int] | None = None
    vehicle_type: int | None = None
    autopilot: int | None = None
    time_base: str = "none"  # "vehicle" | "recorder" | "none"
    segments: int = 0
    # state, report time in s
    position: Series = field(default_factory=lambda: Series.empty(3))  # N, E, D (m)
    velocity: Series = field(default_factory=lambda: Series.empty(3))  # same times (m/s)
    position_from_global: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    position_record: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    global_origin: str | None = None  # how GLOBAL_POSITION_INT samples were placed
    attitude: Series = field(default_factory=lambda: Series.empty(3))  # roll, pitch, yaw (rad)
    wind: Series = field(default_factory=lambda: Series.empty(3))  # N, E, D (m/s)
    wind_message: str | None = None
    gains: dict[str, Series] = field(default_factory=dict)  # FPID_* -> (n, 1)
    setpoint_velocity: Series = field(default_factory=lambda: Series.empty(3))
    setpoint_accel: Series = field(default_factory=lambda: Series.empty(3))
    setpoints: int = 0
    companion_setpoints: int = 0  # sent by the recorder (link bits 3)
    first_companion_setpoint_record: int | None = None
    obstacle_tracks: list[ObstacleTrack] = field(default_factory=list)
    obstacle_reports: dict[str, int] = field(default_factory=dict)  # by message type
    # the obstacle record (module notes): snapshots decoded, dropped incomplete, tracks
    record_snapshots: int = 0
    record_incomplete: int = 0
    record_tracks: list[ObstacleTrack] = field(default_factory=list)
    missions: list[str] = field(default_factory=list)  # "FPID mission:" names, file order
    home_wgs84: tuple[float, float, float] | None = None

    @property
    def has_position(self) -> bool:
        return self.position.count > 0

    @property
    def mission(self) -> str | None:
        """The scenario the log says was flown (its first mission record), or None."""
        return self.missions[0] if self.missions else None

    @property
    def recorded_by_companion(self) -> bool:
        """The log carries the companion's planner state (FPID_* it sent)."""
        return bool(self.gains) or self.companion_setpoints > 0


@dataclass(slots=True)
class _Kept:
    index: int  # record index in the file
    ts_us: int
    link: int
    src: tuple[int, int]
    name: str
    msg: Any


def _vehicle_source(kept: list[_Kept]) -> tuple[int, int] | None:
    pos: Counter[tuple[int, int]] = Counter()
    att: Counter[tuple[int, int]] = Counter()
    first_ap: tuple[int, int] | None = None
    for k in kept:
        if k.name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
            pos[k.src] += 1
        elif k.name == "ATTITUDE":
            att[k.src] += 1
        elif (
            k.name == "HEARTBEAT"
            and first_ap is None
            and int(k.msg.autopilot) != _MAV_AUTOPILOT_INVALID
            and int(k.msg.type) != _MAV_TYPE_GCS
        ):
            first_ap = k.src
    if pos:
        return pos.most_common(1)[0][0]
    if att:
        return att.most_common(1)[0][0]
    return first_ap


class _Clock:
    """Report time of every kept message (see the module notes, "Time").

    Queries must come in file order (:meth:`seek` moves a cursor forward only), which is
    how :func:`_build` visits the messages: a pass costs no search.
    """

    def __init__(self, kept: list[_Kept], vehicle: tuple[int, int] | None) -> None:
        ev_idx: list[int] = []
        ev_ts: list[float] = []
        ev_t: list[float] = []
        ev_off: list[float] = []
        segments = 0
        offset = 0.0
        last_boot = last_ts = last_t = 0.0
        for k in kept:
            if k.src != vehicle or k.name not in _CLOCK_TYPES:
                continue
            boot = int(k.msg.time_boot_ms) / 1000.0
            ts = k.ts_us / 1e6
            if segments == 0:
                segments = 1
            else:
                d_wall = max(ts - last_ts, 0.0)
                d_boot = boot - last_boot
                if d_boot < -REBOOT_BACKSTEP_S or d_boot > d_wall + _FORWARD_JUMP_S:
                    segments += 1
                    offset = last_t + d_wall - boot
            t = offset + boot
            ev_idx.append(k.index)
            ev_ts.append(ts)
            ev_t.append(t)
            ev_off.append(offset)
            last_boot, last_ts, last_t = boot, ts, t
        self.segments = segments
        self._idx = ev_idx
        self._ts = ev_ts
        self._t = ev_t
        self._off = ev_off
        self._t0_ts = kept[0].ts_us / 1e6 if kept else 0.0
        self.base = "vehicle" if ev_idx else "recorder"
        self._j = -1  # the last clock event at or before the current message

    def seek(self, k: _Kept) -> None:
        idx = self._idx
        j = self._j
        n = len(idx)
        while j + 1 < n and idx[j + 1] <= k.index:
            j += 1
        self._j = j

    def at(self, k: _Kept) -> float:
        """Time of the last clock event plus the recorder's time since (after :meth:`seek`)."""
        ts = k.ts_us / 1e6
        if not self._idx:
            return ts - self._t0_ts
        j = self._j
        if j < 0:  # before the vehicle's first clock event
            return self._t[0] - max(self._ts[0] - ts, 0.0)
        return self._t[j] + max(ts - self._ts[j], 0.0)

    def clock_time(self, k: _Kept) -> float | None:
        """The message's own time when it is a clock event (after :meth:`seek`), else None."""
        j = self._j
        if j >= 0 and self._idx[j] == k.index:
            return self._t[j]
        return None

    def stamped(self, k: _Kept, boot_ms: Any) -> float:
        """A message carrying the vehicle's ``time_boot_ms`` (the vehicle's, or the
        companion's stamped with it): that stamp in the current segment, unless it is more
        than a second away from :meth:`at` (another clock), then :meth:`at`."""
        guess = self.at(k)
        j = self._j
        if j < 0 or not isinstance(boot_ms, int):
            return guess
        t = self._off[j] + boot_ms / 1000.0
        return t if abs(t - guess) <= 1.0 else guess


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def read_flight(path: str | os.PathLike[str]) -> FlightData:
    """The time series of one tlog (module notes). Raises :class:`NotATlogError` when the
    file holds no valid MAVLink message, ``OSError`` when it cannot be read."""
    p = Path(path)
    if p.is_dir():
        raise NotATlogError(f"{p}: is a folder, not a tlog")
    data = FlightData(path=p)
    codec = MavlinkCodec(system_id=250, component_id=250)
    counts: Counter[str] = Counter()
    kept: list[_Kept] = []
    first_ts: int | None = None
    last_ts = 0
    receive = codec.receive_frame
    keep = _KEPT_TYPES
    for index, rec in enumerate(iter_tlog(p, stats=data.tlog_stats)):
        ts = rec.timestamp_us
        msg = receive(rec.frame)
        if msg is None:
            continue
        if first_ts is None:
            first_ts = ts
        last_ts = ts
        name = msg.get_type()
        counts[name] += 1
        if name in keep or (
            name in _RECORD_TYPES and msg.get_srcComponent() == RECORDER_COMPONENT_ID
        ):
            kept.append(
                _Kept(index, ts, ts & 3, (msg.get_srcSystem(), msg.get_srcComponent()), name, msg)
            )
    data.records = data.tlog_stats.records
    data.messages = sum(counts.values())
    data.message_counts = dict(counts.most_common())
    data.dropped = {k: v for k, v in codec.stats.as_dict().items() if k != "bytes_in" and v}
    data.dropped.pop("messages", None)
    data.dropped.pop("lost", None)  # sequence gaps: not drops of this file's bytes
    if not data.messages:
        raise NotATlogError(
            f"{p}: not a tlog (no valid MAVLink message in {data.records} records, "
            f"{data.tlog_stats.garbage_bytes} bytes skipped)"
        )
    data.first_unix_s = first_ts / 1e6 if first_ts is not None else None
    data.last_unix_s = last_ts / 1e6
    vehicle = _vehicle_source(kept)
    data.vehicle = vehicle
    clock = _Clock(kept, vehicle)
    data.time_base = clock.base
    data.segments = clock.segments
    _build(data, kept, vehicle, clock)
    return data


def _build(
    data: FlightData, kept: list[_Kept], vehicle: tuple[int, int] | None, clock: _Clock
) -> None:
    lpn: list[tuple[float, int, float, float, float, float, float, float]] = []
    gpi: list[tuple[float, int, float, float, float, float, float, float]] = []
    att: list[tuple[float, float, float, float]] = []
    wind: list[tuple[float, float, float, float]] = []
    wind_kind: Counter[str] = Counter()
    gains: dict[str, list[tuple[float, float]]] = {}
    sp_v: list[tuple[float, float, float, float]] = []
    sp_a: list[tuple[float, float, float, float]] = []
    origin: tuple[float, float, float] | None = None
    origin_kind: str | None = None
    home_origin: tuple[float, float, float] | None = None
    home_down_m = 0.0
    parser = MavlinkObstacleParser(
        config=MavlinkObstacleConfig(point_radius_m=1e-3, adsb_radius_by_emitter_m={"uav": 1.0})
    )
    tracks: dict[str, tuple[str, list[float], list[tuple[float, float, float]], float, float]] = {}
    reports: Counter[str] = Counter()
    pose_p: tuple[float, float, float] | None = None
    pose_rpy = (0.0, 0.0, 0.0)
    last_lpn_t = -math.inf
    reader = ObstacleRecordReader()
    snaps: list[tuple[float, ObstacleSet | None]] = []  # None: a daemon session starts
    obn_t = 0.0
    last_sent_t = -math.inf
    for k in kept:
        m = k.msg
        name = k.name
        own = k.src == vehicle
        if name == "HEARTBEAT":
            if own and data.autopilot is None:
                data.autopilot, data.vehicle_type = int(m.autopilot), int(m.type)
            continue
        clock.seek(k)
        t = clock.clock_time(k) if own and name in _CLOCK_TYPES else None
        if t is None:
            if name in _STAMPED_TYPES and (own or k.link == LINK_SENT):
                t = clock.stamped(k, m.time_boot_ms)
            else:
                t = clock.at(k)
        if k.link == LINK_SENT:
            last_sent_t = max(last_sent_t, t)
        if name in _RECORD_TYPES:
            if k.src[1] != RECORDER_COMPONENT_ID:
                continue
            if name == "STATUSTEXT":
                text = _text(m.text)
                if text.startswith(MISSION_PREFIX):
                    if data.missions or snaps:
                        snaps.append((t, None))
                    data.missions.append(text[len(MISSION_PREFIX) :].strip())
                    continue
            elif name == "NAMED_VALUE_INT" and _text(m.name) == COUNT_NAME:
                obn_t = t
            snap = reader.feed(m)
            if snap is not None:
                snaps.append((obn_t, snap.obstacles))
            continue
        if name == "LOCAL_POSITION_NED":
            if not own:
                continue
            x, y, z, vx, vy, vz = (float(m.x), float(m.y), float(m.z), m.vx, m.vy, m.vz)
            if not _finite(x, y, z, vx, vy, vz) or t <= last_lpn_t:
                continue  # a repeated stamp (demo's metrics skip it too)
            last_lpn_t = t
            lpn.append((t, k.index, x, y, z, float(vx), float(vy), float(vz)))
            pose_p = (x, y, z)
        elif name == "GLOBAL_POSITION_INT":
            if not own or (int(m.lat) == 0 and int(m.lon) == 0):
                continue
            gpi.append(
                (
                    t,
                    k.index,
                    int(m.lat) / 1e7,
                    int(m.lon) / 1e7,
                    int(m.relative_alt) / 1000.0,
                    int(m.vx) / 100.0,
                    int(m.vy) / 100.0,
                    int(m.vz) / 100.0,
                )
            )
        elif name == "ATTITUDE":
            if own and _finite(m.roll, m.pitch, m.yaw):
                att.append((t, float(m.roll), float(m.pitch), float(m.yaw)))
                pose_rpy = (float(m.roll), float(m.pitch), float(m.yaw))
        elif name == "GPS_GLOBAL_ORIGIN":
            if own and origin_kind != "GPS_GLOBAL_ORIGIN":
                origin = (int(m.latitude) / 1e7, int(m.longitude) / 1e7, int(m.altitude) / 1000.0)
                origin_kind = "GPS_GLOBAL_ORIGIN"
        elif name == "HOME_POSITION":
            if not own:
                continue
            home = (int(m.latitude) / 1e7, int(m.longitude) / 1e7, int(m.altitude) / 1000.0)
            hx, hy, hz = float(m.x), float(m.y), float(m.z)
            if _finite(hx, hy, hz) and not (home[0] == 0.0 and home[1] == 0.0):
                data.home_wgs84 = home
                home_down_m = hz
                home_origin = ned_to_global(-hx, -hy, -hz, *home)
                if origin_kind is None:
                    origin, origin_kind = home_origin, "HOME_POSITION"
        elif name == "WIND_COV":
            if own and _finite(m.wind_x, m.wind_y, m.wind_z):
                wind.append((t, float(m.wind_x), float(m.wind_y), float(m.wind_z)))
                wind_kind["WIND_COV"] += 1
        elif name == "WIND":
            if own and _finite(m.direction, m.speed, m.speed_z):
                # ArduPilot: the direction the wind comes FROM (deg), as companion/link does
                d = math.radians(float(m.direction))
                s = float(m.speed)
                wind.append((t, -s * math.cos(d), -s * math.sin(d), float(m.speed_z)))
                wind_kind["WIND"] += 1
        elif name == "NAMED_VALUE_FLOAT":
            label = str(m.name).rstrip("\x00")
            if label in GAIN_NAMES and math.isfinite(m.value):
                gains.setdefault(label, []).append((t, float(m.value)))
        elif name == "SET_POSITION_TARGET_LOCAL_NED":
            data.setpoints += 1
            if k.link == LINK_SENT:
                data.companion_setpoints += 1
                if data.first_companion_setpoint_record is None:
                    data.first_companion_setpoint_record = k.index
            mask = int(m.type_mask)
            if not mask & _MASK_VEL and _finite(m.vx, m.vy, m.vz):
                sp_v.append((t, float(m.vx), float(m.vy), float(m.vz)))
            if not mask & (_MASK_ACC | _MASK_FORCE) and _finite(m.afx, m.afy, m.afz):
                sp_a.append((t, float(m.afx), float(m.afy), float(m.afz)))
        else:  # OBSTACLE_DISTANCE_3D, ADSB_VEHICLE
            reports[name] += 1
            pose = VehiclePose.from_euler(pose_p, *pose_rpy) if pose_p is not None else None
            update = parser.parse(m, pose=pose, home_wgs84=home_origin)
            if update is None:
                continue
            obs = update.obstacles
            point = name == "OBSTACLE_DISTANCE_3D"
            for i, oid in enumerate(obs.ids):
                c = obs.center_ned_m[i]
                r = 0.0 if point else float(obs.radius_m[i])
                hh = float(obs.half_height_m[i])
                tr = tracks.setdefault(oid, (name, [], [], r, hh))
                tr[1].append(t)
                tr[2].append((float(c[0]), float(c[1]), float(c[2])))
    data.attitude = _series(att)
    data.wind = _series(wind)
    data.wind_message = wind_kind.most_common(1)[0][0] if wind_kind else None
    data.gains = {n: _series(v) for n, v in gains.items() if v}
    data.setpoint_velocity = _series(sp_v)
    data.setpoint_accel = _series(sp_a)
    _positions(data, lpn, gpi, origin, origin_kind, home_down_m)
    data.obstacle_reports = dict(reports)
    data.obstacle_tracks = [
        _log_track(oid, src, ts, cs, r, hh, data) for oid, (src, ts, cs, r, hh) in tracks.items()
    ]
    reader.finish()
    data.record_snapshots = len(reader.snapshots)
    data.record_incomplete = reader.incomplete
    if data.record_snapshots and data.has_position:
        snaps.append((float(np.nextafter(last_sent_t, math.inf)), None))
        data.record_tracks = record_tracks(snaps, data.position.t, data.position.values)


def _text(value: object) -> str:
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    return str(value).split("\x00", 1)[0]


def record_tracks(
    snapshots: list[tuple[float, ObstacleSet | None]], t: FloatArray, pos: FloatArray
) -> list[ObstacleTrack]:
    """One track per recorded obstacle id, sampled at the position times ``t`` (positions
    ``pos``, (n, 3) NED), from ``(time, set)`` snapshots (None: nothing known from then on);
    membership, position and size between snapshots as the module notes say."""
    order = sorted(range(len(snapshots)), key=lambda i: snapshots[i][0])
    snaps = [snapshots[i] for i in order]
    n_snap = len(snaps)
    ts = np.array([s[0] for s in snaps], dtype=np.float64)
    rows: dict[str, tuple[NDArray[np.bool_], FloatArray, FloatArray, FloatArray]] = {}
    for k, (_, obs) in enumerate(snaps):
        if obs is None:
            continue
        for i, oid in enumerate(obs.ids):
            row = rows.get(oid)
            if row is None:
                row = (
                    np.zeros(n_snap, bool),
                    np.full((n_snap, 3), np.nan),
                    np.full((n_snap, 3), np.nan),
                    np.full((n_snap, 2), np.nan),
                )
                rows[oid] = row
            row[0][k] = True
            row[1][k] = obs.center_ned_m[i]
            row[2][k] = obs.velocity_ned_mps[i]
            row[3][k] = (obs.radius_m[i], obs.half_height_m[i])
    j = np.searchsorted(ts, t, side="right") - 1  # the snapshot in effect at each time
    known = j >= 0
    jc = np.clip(j, 0, None)
    jn = np.minimum(jc + 1, n_snap - 1)
    has_next = known & (jc + 1 < n_snap)
    span = ts[jn] - ts[jc]
    dt = (t - ts[jc])[:, None]
    frac = np.divide(dt, span[:, None], out=np.zeros_like(dt), where=span[:, None] > 0)
    out: list[ObstacleTrack] = []
    for oid, (present, c, v, size) in rows.items():
        here = known & present[jc]
        if not here.any():
            continue  # held only while no position was recorded: nothing to measure
        interp = (here & has_next & present[jn] & (span > 0))[:, None]
        centre = np.where(interp, c[jc] + (c[jn] - c[jc]) * frac, c[jc] + v[jc] * dt)
        centre[~here] = np.nan
        r, hh = size[jc, 0], size[jc, 1]
        rel = pos - centre
        rz = rel[:, 2]
        rz = np.where(rz > hh, rz - hh, np.where(rz < -hh, rz + hh, 0.0))
        d = np.sqrt(rel[:, 0] ** 2 + rel[:, 1] ** 2 + rz**2) - r
        d[~here] = np.nan
        fin = np.isfinite(d)
        i_min = int(np.argmin(np.where(fin, d, np.inf))) if fin.any() else int(np.argmax(here))
        out.append(ObstacleTrack(oid, "record", t, centre, float(r[i_min]), float(hh[i_min]), d))
    return out


def _series(rows: list[tuple[float, float, float, float]] | list[tuple[float, float]]) -> Series:
    if not rows:
        return Series.empty(3)
    a = np.asarray(rows, dtype=np.float64)
    order = np.argsort(a[:, 0], kind="stable")
    a = a[order]
    return Series(a[:, 0].copy(), a[:, 1:].copy())


def _positions(
    data: FlightData,
    lpn: list[tuple[float, int, float, float, float, float, float, float]],
    gpi: list[tuple[float, int, float, float, float, float, float, float]],
    origin: tuple[float, float, float] | None,
    origin_kind: str | None,
    home_down_m: float,
) -> None:
    """Merge LOCAL_POSITION_NED with GLOBAL_POSITION_INT fill-ins (module notes).

    GLOBAL_POSITION_INT rows are ``(t, record, lat, lon, relative_alt, vn, ve, vd)``: the
    horizontal position comes from lat/lon around the origin, the vertical from
    ``relative_alt`` (height above home: early in a flight the AMSL altitude can still be
    the barometer's, metres off), placed at home's local height; both are shifted by the
    median offset to LOCAL_POSITION_NED where the two overlap (the horizontal only when the
    origin is a guess, the first fix).
    """
    loc = np.asarray(lpn, dtype=np.float64).reshape(-1, 8)
    fill = np.zeros((0, 8))
    if gpi:
        g = np.asarray(gpi, dtype=np.float64)
        if origin is None:
            origin = (float(g[0, 2]), float(g[0, 3]), 0.0)
            origin_kind = "first GPS fix"
        lat0, lon0, _ = origin
        ned = np.array(
            [global_to_ned(la, lo, 0.0, lat0, lon0, 0.0) for la, lo in g[:, 2:4].tolist()]
        ).reshape(-1, 3)
        ned[:, 2] = home_down_m - g[:, 4]
        if loc.shape[0]:
            j = np.clip(np.searchsorted(loc[:, 0], g[:, 0]), 0, loc.shape[0] - 1)
            close = np.abs(loc[j, 0] - g[:, 0]) <= 0.25
            if np.any(close):
                off = np.median(loc[j[close], 2:5] - ned[close], axis=0)
                if origin_kind != "first GPS fix":
                    off[:2] = 0.0
                ned = ned + off
                origin_kind = f"{origin_kind}, aligned to LOCAL_POSITION_NED"
        rows = np.column_stack([g[:, 0], g[:, 1], ned, g[:, 5:8]])
        if loc.shape[0]:
            j = np.searchsorted(loc[:, 0], rows[:, 0])
            before = np.abs(rows[:, 0] - loc[np.clip(j - 1, 0, None), 0])
            after = np.abs(loc[np.clip(j, None, loc.shape[0] - 1), 0] - rows[:, 0])
            rows = rows[np.minimum(before, after) > FILL_GAP_S]
        fill = rows
        if fill.shape[0]:
            data.global_origin = origin_kind
    allp = np.concatenate([loc, fill]) if fill.shape[0] else loc
    from_global = np.concatenate([np.zeros(loc.shape[0], bool), np.ones(fill.shape[0], bool)])
    order = np.argsort(allp[:, 0], kind="stable")
    allp = allp[order]
    data.position = Series(allp[:, 0].copy(), allp[:, 2:5].copy())
    data.velocity = Series(allp[:, 0].copy(), allp[:, 5:8].copy())
    data.position_record = allp[:, 1].astype(np.int64)
    data.position_from_global = from_global[order]


def _log_track(
    oid: str,
    source: str,
    ts: list[float],
    cs: list[tuple[float, float, float]],
    radius: float,
    half_height: float,
    data: FlightData,
) -> ObstacleTrack:
    t = np.asarray(ts, dtype=np.float64)
    c = np.asarray(cs, dtype=np.float64).reshape(-1, 3)
    order = np.argsort(t, kind="stable")
    t, c = t[order], c[order]
    if data.has_position:
        pt, pv = data.position.t, data.position.values
        p = np.column_stack([np.interp(t, pt, pv[:, i]) for i in range(3)])
        rz = p[:, 2] - c[:, 2]
        rz = np.where(
            rz > half_height, rz - half_height, np.where(rz < -half_height, rz + half_height, 0.0)
        )
        d = np.sqrt((p[:, 0] - c[:, 0]) ** 2 + (p[:, 1] - c[:, 1]) ** 2 + rz**2) - radius
    else:
        d = np.full(t.shape, np.nan)
    return ObstacleTrack(oid, source, t, c, radius, half_height, d)
