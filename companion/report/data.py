"""A tlog as time series, for the flight report (no plotting here; numpy only).

Theory of operation
-------------------
:func:`read_flight` makes one pass over the file with :func:`companion.io.tlog.iter_tlog`
and the one tlog reader, :class:`companion.tlogread.TlogDecoder` (every frame decoded, so
the message counts are those of valid messages, and the frames dropped are counted by
reason; the log split into sessions and each session's vehicle named by the rules the
replay reads logs by too), keeps the messages the report draws, and then builds arrays from
them, one handler per message type (:data:`_HANDLERS`):

Vehicle
    Each session's vehicle by :mod:`companion.tlogread`'s rule: the first flight controller
    whose HEARTBEAT appears in the session (VehicleTracker's rule: not a GCS, a radio, a
    camera or an onboard computer), its messages all through the session; in a session
    with no such HEARTBEAT, the source of most of its positions. Only the vehicle's
    messages give the vehicle's state; the others are counted. :attr:`FlightData.vehicle`
    is the first session's that has one.

Time
    Report time ``t`` (s) is the vehicle's ``time_boot_ms`` of its LOCAL_POSITION_NED,
    GLOBAL_POSITION_INT and ATTITUDE ("clock events"), unshifted, so the first session of a
    simulated flight is in the scenario's own time. Each later session (the reader's rule:
    a silence of the recorder's clock over :data:`~companion.tlogread.SESSION_GAP_S`, or a
    reboot: the vehicle's position clock stepping back over
    :data:`~companion.tlogread.REBOOT_STEP_MS`) is a new segment that starts where the last
    one ended plus the recorder's gap, so ``t`` keeps increasing across them. Every other
    message (wind, gains, setpoints, obstacles) takes the time of the last clock event
    before it in the file plus the recorder's time since then. A log with no clock event at
    all uses the recorder's clock from its first record.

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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.geo import global_to_ned, ned_to_global
from companion.io.tlog import LINK_SENT, TlogStats, iter_tlog
from companion.obstacles.mavlink import MavlinkObstacleConfig, MavlinkObstacleParser, VehiclePose
from companion.obstacles.record import ObstacleRecordReader
from companion.planner.types import ObstacleSet
from companion.records import (
    DIAGNOSTIC_NAMES,
    MISSION_PREFIX,
    OBSTACLE_COUNT_NAME,
    RECORDER_COMPONENT_ID,
)
from companion.tlogread import (
    NotATlogError,
    SessionSpan,
    Source,
    TlogDecoder,
    mavlink_text,
    mission_name,
    not_a_tlog,
)

__all__ = [
    "FILL_GAP_S",
    "MISSION_PREFIX",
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

#: kept only from the recorder's component (the obstacle record, the mission)
_RECORD_TYPES: Final = frozenset({"NAMED_VALUE_INT", "DEBUG_VECT", "STATUSTEXT"})
_CLOCK_TYPES: Final = frozenset({"LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE"})
#: Types that carry the vehicle's time_boot_ms when the vehicle, or the companion, sends them.
_STAMPED_TYPES: Final = frozenset(
    {
        "NAMED_VALUE_FLOAT",
        "NAMED_VALUE_INT",
        "SET_POSITION_TARGET_LOCAL_NED",
        "OBSTACLE_DISTANCE_3D",
    }
)
# SET_POSITION_TARGET_LOCAL_NED type_mask: bits set = fields ignored
_MASK_VEL: Final = 0b111 << 3
_MASK_ACC: Final = 0b111 << 6
_MASK_FORCE: Final = 1 << 9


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
    segments: int = 0  # sessions with the vehicle's clock in them (module notes, "Time")
    sessions: int = 0  # the reader's sessions (companion.tlogread)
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
    src: Source
    name: str
    msg: Any
    session: int  # index into the reader's sessions
    own: bool = False  # from its session's vehicle (set once the sessions are known)


class _Clock:
    """Report time of every kept message (see the module notes, "Time").

    Queries must come in file order (:meth:`seek` moves a cursor forward only), which is
    how :class:`_Builder` visits the messages: a pass costs no search.
    """

    def __init__(self, kept: list[_Kept]) -> None:
        ev_idx: list[int] = []
        ev_ts: list[float] = []
        ev_t: list[float] = []
        ev_off: list[float] = []
        segments = 0
        session = -1
        offset = 0.0
        last_ts = last_t = 0.0
        for k in kept:
            if not k.own or k.name not in _CLOCK_TYPES:
                continue
            boot = int(k.msg.time_boot_ms) / 1000.0
            ts = k.ts_us / 1e6
            if k.session != session:
                if segments:  # a later session: on from the last one, plus the recorder's gap
                    offset = last_t + max(ts - last_ts, 0.0) - boot
                segments += 1
                session = k.session
            t = offset + boot
            ev_idx.append(k.index)
            ev_ts.append(ts)
            ev_t.append(t)
            ev_off.append(offset)
            last_ts, last_t = ts, t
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

    def time(self, k: _Kept) -> float:
        """The report time of ``k`` (after :meth:`seek`): its own if it is a clock event,
        its stamp if it carries the vehicle's, else :meth:`at`."""
        if k.own and k.name in _CLOCK_TYPES:
            t = self.clock_time(k)
            if t is not None:
                return t
        if k.name in _STAMPED_TYPES and (k.own or k.link == LINK_SENT):
            return self.stamped(k, k.msg.time_boot_ms)
        return self.at(k)


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def read_flight(path: str | os.PathLike[str]) -> FlightData:
    """The time series of one tlog (module notes). Raises
    :class:`~companion.tlogread.NotATlogError` when the file holds no valid MAVLink
    message, ``OSError`` when it cannot be read."""
    p = Path(path)
    if p.is_dir():
        raise NotATlogError(str(p), "it is a folder")
    data = FlightData(path=p)
    reader = TlogDecoder(SessionSpan)
    counts: Counter[str] = Counter()
    kept: list[_Kept] = []
    first_ts: int | None = None
    last_ts = 0
    add = reader.add
    keep = _KEPT_TYPES
    for rec in iter_tlog(p, stats=data.tlog_stats):
        ts = rec.timestamp_us
        msg = add(ts, rec.frame)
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
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            kept.append(_Kept(reader.index, ts, ts & 3, src, name, msg, len(reader.sessions) - 1))
    stats = reader.finish(data.tlog_stats)
    data.records = data.tlog_stats.records
    data.messages = sum(counts.values())
    data.message_counts = dict(counts.most_common())
    dropped = reader.codec.stats.as_dict()
    data.dropped = {k: v for k, v in dropped.items() if k != "bytes_in" and v}
    data.dropped.pop("messages", None)
    data.dropped.pop("lost", None)  # sequence gaps: not drops of this file's bytes
    if not data.messages:
        raise not_a_tlog(p, stats)
    data.first_unix_s = first_ts / 1e6 if first_ts is not None else None
    data.last_unix_s = last_ts / 1e6
    _vehicles(data, reader.sessions, kept)
    clock = _Clock(kept)
    data.time_base = clock.base
    data.segments = clock.segments
    _Builder(data, clock).run(kept)
    return data


def _vehicles(data: FlightData, sessions: list[SessionSpan], kept: list[_Kept]) -> None:
    """Each kept message's ``own`` (from its session's vehicle, module notes), and the
    log's vehicle: the first session's that has one."""
    vehicles = [s.presumed_vehicle for s in sessions]
    for k in kept:
        k.own = k.src == vehicles[k.session]
    data.sessions = len(sessions)
    data.vehicle = next((v for v in vehicles if v is not None), None)
    named = next((s for s in sessions if s.vehicle is not None), None)
    if named is not None:
        data.autopilot, data.vehicle_type = named.autopilot, named.vehicle_type


#: an obstacle track being collected: its source type, times, centres, radius, half height
_TrackRows = tuple[str, list[float], list[tuple[float, float, float]], float, float]
_Row8 = tuple[float, int, float, float, float, float, float, float]


class _Builder:
    """One pass over the kept messages in file order, each message to the handler of its
    type (:data:`_HANDLERS`), then :meth:`finish` makes the arrays (module notes)."""

    def __init__(self, data: FlightData, clock: _Clock) -> None:
        self.data = data
        self.clock = clock
        self.lpn: list[_Row8] = []
        self.gpi: list[_Row8] = []
        self.att: list[tuple[float, float, float, float]] = []
        self.wind: list[tuple[float, float, float, float]] = []
        self.wind_kind: Counter[str] = Counter()
        self.gains: dict[str, list[tuple[float, float]]] = {}
        self.sp_v: list[tuple[float, float, float, float]] = []
        self.sp_a: list[tuple[float, float, float, float]] = []
        self.origin: tuple[float, float, float] | None = None
        self.origin_kind: str | None = None
        self.home_origin: tuple[float, float, float] | None = None
        self.home_down_m = 0.0
        self.parser = MavlinkObstacleParser(
            config=MavlinkObstacleConfig(point_radius_m=1e-3, adsb_radius_by_emitter_m={"uav": 1.0})
        )
        self.tracks: dict[str, _TrackRows] = {}
        self.reports: Counter[str] = Counter()
        self.pose_p: tuple[float, float, float] | None = None
        self.pose_rpy = (0.0, 0.0, 0.0)
        self.last_lpn_t = -math.inf
        self.record = ObstacleRecordReader()
        self.snaps: list[tuple[float, ObstacleSet | None]] = []  # None: a daemon session starts
        self.obn_t = 0.0
        self.last_sent_t = -math.inf

    def run(self, kept: list[_Kept]) -> None:
        clock = self.clock
        handlers = _HANDLERS
        for k in kept:
            clock.seek(k)
            t = clock.time(k)
            if k.link == LINK_SENT and t > self.last_sent_t:
                self.last_sent_t = t
            handlers[k.name](self, k, t)
        self.finish()

    # ------------------------------------------------------------ the vehicle's state
    def local_position(self, k: _Kept, t: float) -> None:
        m = k.msg
        if not k.own:
            return
        x, y, z, vx, vy, vz = (float(m.x), float(m.y), float(m.z), m.vx, m.vy, m.vz)
        if not _finite(x, y, z, vx, vy, vz) or t <= self.last_lpn_t:
            return  # a repeated stamp (demo's metrics skip it too)
        self.last_lpn_t = t
        self.lpn.append((t, k.index, x, y, z, float(vx), float(vy), float(vz)))
        self.pose_p = (x, y, z)

    def global_position(self, k: _Kept, t: float) -> None:
        m = k.msg
        if not k.own or (int(m.lat) == 0 and int(m.lon) == 0):
            return
        self.gpi.append(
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

    def attitude(self, k: _Kept, t: float) -> None:
        m = k.msg
        if k.own and _finite(m.roll, m.pitch, m.yaw):
            rpy = (float(m.roll), float(m.pitch), float(m.yaw))
            self.att.append((t, *rpy))
            self.pose_rpy = rpy

    def gps_global_origin(self, k: _Kept, _t: float) -> None:
        m = k.msg
        if k.own and self.origin_kind != "GPS_GLOBAL_ORIGIN":
            self.origin = (int(m.latitude) / 1e7, int(m.longitude) / 1e7, int(m.altitude) / 1e3)
            self.origin_kind = "GPS_GLOBAL_ORIGIN"

    def home_position(self, k: _Kept, _t: float) -> None:
        m = k.msg
        if not k.own:
            return
        home = (int(m.latitude) / 1e7, int(m.longitude) / 1e7, int(m.altitude) / 1000.0)
        hx, hy, hz = float(m.x), float(m.y), float(m.z)
        if _finite(hx, hy, hz) and not (home[0] == 0.0 and home[1] == 0.0):
            self.data.home_wgs84 = home
            self.home_down_m = hz
            self.home_origin = ned_to_global(-hx, -hy, -hz, *home)
            if self.origin_kind is None:
                self.origin, self.origin_kind = self.home_origin, "HOME_POSITION"

    def wind_cov(self, k: _Kept, t: float) -> None:
        m = k.msg
        if k.own and _finite(m.wind_x, m.wind_y, m.wind_z):
            self.wind.append((t, float(m.wind_x), float(m.wind_y), float(m.wind_z)))
            self.wind_kind["WIND_COV"] += 1

    def ardupilot_wind(self, k: _Kept, t: float) -> None:
        m = k.msg
        if k.own and _finite(m.direction, m.speed, m.speed_z):
            # ArduPilot: the direction the wind comes FROM (deg), as companion/link does
            d = math.radians(float(m.direction))
            s = float(m.speed)
            self.wind.append((t, -s * math.cos(d), -s * math.sin(d), float(m.speed_z)))
            self.wind_kind["WIND"] += 1

    # ------------------------------------------------------------ the companion's output
    def named_value_float(self, k: _Kept, t: float) -> None:
        m = k.msg
        label = str(m.name).rstrip("\x00")
        if label in DIAGNOSTIC_NAMES and math.isfinite(m.value):
            self.gains.setdefault(label, []).append((t, float(m.value)))

    def setpoint(self, k: _Kept, t: float) -> None:
        m = k.msg
        data = self.data
        data.setpoints += 1
        if k.link == LINK_SENT:
            data.companion_setpoints += 1
            if data.first_companion_setpoint_record is None:
                data.first_companion_setpoint_record = k.index
        mask = int(m.type_mask)
        if not mask & _MASK_VEL and _finite(m.vx, m.vy, m.vz):
            self.sp_v.append((t, float(m.vx), float(m.vy), float(m.vz)))
        if not mask & (_MASK_ACC | _MASK_FORCE) and _finite(m.afx, m.afy, m.afz):
            self.sp_a.append((t, float(m.afx), float(m.afy), float(m.afz)))

    # ------------------------------------------------------------ obstacles
    def obstacle(self, k: _Kept, t: float) -> None:
        """OBSTACLE_DISTANCE_3D, ADSB_VEHICLE: through the daemon's parser (module notes)."""
        name = k.name
        self.reports[name] += 1
        p = self.pose_p
        pose = VehiclePose.from_euler(p, *self.pose_rpy) if p is not None else None
        update = self.parser.parse(k.msg, pose=pose, home_wgs84=self.home_origin)
        if update is None:
            return
        obs = update.obstacles
        point = name == "OBSTACLE_DISTANCE_3D"
        for i, oid in enumerate(obs.ids):
            c = obs.center_ned_m[i]
            r = 0.0 if point else float(obs.radius_m[i])
            hh = float(obs.half_height_m[i])
            tr = self.tracks.setdefault(oid, (name, [], [], r, hh))
            tr[1].append(t)
            tr[2].append((float(c[0]), float(c[1]), float(c[2])))

    # ------------------------------------------------------------ the recorder's records
    def record_status(self, k: _Kept, t: float) -> None:
        """STATUSTEXT: the mission record (a daemon session starts), or an obstacle's id."""
        name = mission_name(k.msg)
        if name is None:
            self._record(k.msg)
            return
        if self.data.missions or self.snaps:
            self.snaps.append((t, None))
        self.data.missions.append(name)

    def record_count(self, k: _Kept, t: float) -> None:
        """NAMED_VALUE_INT: the count that opens an obstacle snapshot."""
        if mavlink_text(k.msg.name) == OBSTACLE_COUNT_NAME:
            self.obn_t = t
        self._record(k.msg)

    def record_vector(self, k: _Kept, _t: float) -> None:
        """DEBUG_VECT: an obstacle's centre, velocity or size."""
        self._record(k.msg)

    def _record(self, msg: Any) -> None:
        snap = self.record.feed(msg)
        if snap is not None:
            self.snaps.append((self.obn_t, snap.obstacles))

    # ------------------------------------------------------------ the arrays
    def finish(self) -> None:
        data = self.data
        data.attitude = _series(self.att)
        data.wind = _series(self.wind)
        data.wind_message = self.wind_kind.most_common(1)[0][0] if self.wind_kind else None
        data.gains = {n: _series(v) for n, v in self.gains.items() if v}
        data.setpoint_velocity = _series(self.sp_v)
        data.setpoint_accel = _series(self.sp_a)
        _positions(data, self.lpn, self.gpi, self.origin, self.origin_kind, self.home_down_m)
        data.obstacle_reports = dict(self.reports)
        data.obstacle_tracks = [
            _log_track(oid, src, ts, cs, r, hh, data)
            for oid, (src, ts, cs, r, hh) in self.tracks.items()
        ]
        reader = self.record
        reader.finish()
        data.record_snapshots = len(reader.snapshots)
        data.record_incomplete = reader.incomplete
        if data.record_snapshots and data.has_position:
            self.snaps.append((float(np.nextafter(self.last_sent_t, math.inf)), None))
            data.record_tracks = record_tracks(self.snaps, data.position.t, data.position.values)


#: The dispatch table: message type -> its handler. A type not in it is not kept.
_HANDLERS: Final[dict[str, Callable[[_Builder, _Kept, float], None]]] = {
    "LOCAL_POSITION_NED": _Builder.local_position,
    "GLOBAL_POSITION_INT": _Builder.global_position,
    "ATTITUDE": _Builder.attitude,
    "GPS_GLOBAL_ORIGIN": _Builder.gps_global_origin,
    "HOME_POSITION": _Builder.home_position,
    "WIND_COV": _Builder.wind_cov,
    "WIND": _Builder.ardupilot_wind,
    "NAMED_VALUE_FLOAT": _Builder.named_value_float,
    "SET_POSITION_TARGET_LOCAL_NED": _Builder.setpoint,
    "OBSTACLE_DISTANCE_3D": _Builder.obstacle,
    "ADSB_VEHICLE": _Builder.obstacle,
    # the recorder's own (kept only from its component)
    "STATUSTEXT": _Builder.record_status,
    "NAMED_VALUE_INT": _Builder.record_count,
    "DEBUG_VECT": _Builder.record_vector,
}
#: kept from any source
_KEPT_TYPES: Final = frozenset(_HANDLERS) - _RECORD_TYPES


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
