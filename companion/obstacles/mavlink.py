"""MAVLink obstacle messages -> obstacles for the store (pure, sans-IO).

Theory of operation
-------------------
A :class:`MavlinkObstacleParser` takes decoded pymavlink messages (any dialect that has
them) and returns an :class:`ObstacleUpdate` (an :class:`~companion.planner.types.ObstacleSet`
plus, for a whole scan, its ``scan`` key) to hand to
:meth:`~companion.obstacles.store.ObstacleStore.upsert`, or ``None``. It reads no clock and
no socket: the vehicle's pose (:class:`VehiclePose`, from the latest LOCAL_POSITION_NED and
ATTITUDE) and the home position are arguments. Messages of other types return ``None``
uncounted; obstacle messages that are unusable return ``None`` and are counted in
:class:`ParserStats` (``bad`` by reason: the sender broke a rule; ``ignored`` by reason:
valid but not usable here). No input raises: every value that comes out is finite.

``OBSTACLE_DISTANCE_3D`` (one obstacle per message)
    ``MAV_FRAME_LOCAL_NED``: the point x, y, z is a local position. ``MAV_FRAME_BODY_FRD``:
    it is the vector from the vehicle to the point in body axes, rotated by the attitude
    (``R_frd2ned`` from the pose's quaternion) and offset by the position; without a pose
    the message is ignored. Other frames are ignored. The point becomes a sphere of
    ``point_radius_m`` (the message has no size). When the distance from the vehicle is
    known (BODY_FRD always, LOCAL_NED with a pose) it must lie within ``[min_distance,
    max_distance]`` (1 mm slack), else the reading is ignored (``beyond_range``). Id:
    ``mav3d:SYS.COMP:N`` for ``obstacle_id`` N; UINT16_MAX ("unknown") gets a per-scan id
    ``mav3d:SYS.COMP:tMS:K`` (K counting within one ``time_boot_ms``) so that it is never
    confused with a tracked one: it simply expires.
    Velocity (the message has none): for a tracked id, from successive reports by the
    sender's ``time_boot_ms``: the finite difference, smoothed (``track_smoothing`` is the
    newest difference's weight). A track restarts at zero velocity when the reports are more
    than ``track_max_gap_s`` apart, when time goes backwards (a reboot), or when the
    difference is faster than ``track_max_speed_mps`` (a jump: another object, or a bad
    fix); a repeated report (same time) keeps the velocity. Anonymous points stay at zero.

``OBSTACLE_DISTANCE`` (a horizontal scan; replaces the sensor's previous scan)
    Element ``j`` looks along ``angle_offset + j * increment`` degrees (``increment_f``
    when it is positive, else ``increment``), clockwise from north for ``MAV_FRAME_GLOBAL``
    and ``MAV_FRAME_LOCAL_NED`` (both north aligned), from the nose for
    ``MAV_FRAME_BODY_FRD`` (then rotated by the vehicle's yaw; the sensor is taken as
    levelled). A reading ``d`` (cm) is valid when ``min_distance <= d <= max_distance``;
    ``max_distance + 1`` ("no obstacle") and UINT16_MAX ("unknown") are never readings.
    Each valid reading becomes a sphere on the sector's centre ray at the vehicle's
    altitude whose near surface is at the measured range ``d``: with ``sector_radius =
    "wedge"`` the sphere inscribed in the wedge (tangent to both edges: ``r = d s / (1 - s)``,
    ``s = sin(w / 2)``), at least ``sector_radius_m`` and at most ``sector_max_radius_m``;
    with ``"fixed"`` always ``sector_radius_m``. Id ``mavod:SYS.COMP.SENSOR:j``; the update
    carries the scan key ``mavod:SYS.COMP.SENSOR`` so that sectors now empty are removed.
    The message needs a pose (the vehicle's position) and a sane header (``0 <
    min_distance < max_distance``, an increment in (0, 90] degrees), else it is dropped.

``ADSB_VEHICLE`` (one aircraft per message)
    Needs ``ADSB_FLAGS_VALID_COORDS`` and ``ADSB_FLAGS_VALID_ALTITUDE`` (else ignored) and
    the home position; ``tslc`` over ``adsb_max_tslc_s`` is stale. The position goes to
    local NED with :func:`companion.geo.global_to_ned` around home (altitude taken as AMSL
    whatever ``altitude_type``). Horizontal velocity from ``heading`` and ``hor_velocity``
    when both VALID_VELOCITY and VALID_HEADING are set (zero otherwise: the direction is
    unknown), vertical from ``ver_velocity`` (positive up) when VERTICAL_VELOCITY_VALID.
    Radius from the emitter type (``adsb_radius_by_emitter_m``) or ``adsb_radius_m``. Id:
    the callsign (upper-case letters and digits) when VALID_CALLSIGN and non-empty and
    ``adsb_id = "callsign"``, else ``ICAO-XXXXXX`` (hex); a callsign id merges, by design,
    with an MQTT obstacle of the same id in the store (the newest report wins).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final, Literal, Self

import numpy as np
from pydantic import Field, field_validator, model_validator

from companion.config import StrictModel
from companion.geo import global_to_ned
from companion.obstacles.schema import ObstacleFeedError
from companion.obstacles.store import MAX_ABS_COORD_M
from companion.planner.types import ObstacleSet

__all__ = [
    "EMITTER_TYPES",
    "MavlinkObstacleConfig",
    "MavlinkObstacleError",
    "MavlinkObstacleParser",
    "ObstacleUpdate",
    "ParserStats",
    "VehiclePose",
]

UINT16_MAX: Final = 65535
_FRAME_GLOBAL: Final = 0
_FRAME_LOCAL_NED: Final = 1
_FRAME_BODY_FRD: Final = 12
_FLAG_COORDS: Final = 1
_FLAG_ALTITUDE: Final = 2
_FLAG_HEADING: Final = 4
_FLAG_VELOCITY: Final = 8
_FLAG_CALLSIGN: Final = 16
_FLAG_VERTICAL: Final = 128
_SLACK_M: Final = 1e-3
_MAX_TRACKS: Final = 4096  # the oldest track is forgotten beyond this
_MAX_RADIUS_M: Final = 1.0e3

#: ADSB_EMITTER_TYPE values by name (MAVLink common.xml).
EMITTER_TYPES: Final = {
    "no_info": 0, "light": 1, "small": 2, "large": 3, "high_vortex_large": 4, "heavy": 5,
    "highly_manuv": 6, "rotorcraft": 7, "glider": 9, "lighter_air": 10, "parachute": 11,
    "ultra_light": 12, "uav": 14, "space": 15, "emergency_surface": 17,
    "service_surface": 18, "point_obstacle": 19,
}  # fmt: skip

Vec3 = tuple[float, float, float]


class MavlinkObstacleError(ObstacleFeedError):
    """The parser was misused (bad configuration): never raised for a message's content."""


class MavlinkObstacleConfig(StrictModel):
    point_radius_m: float = Field(0.5, gt=0, le=100, description="OBSTACLE_DISTANCE_3D, m")
    sector_radius: Literal["wedge", "fixed"] = "wedge"
    sector_radius_m: float = Field(
        0.25, gt=0, le=100, description="m: the fixed radius, or the wedge radius' minimum"
    )
    sector_max_radius_m: float = Field(10.0, gt=0, le=100, description="m")
    sector_half_height_m: float = Field(0.0, ge=0, le=1000, description="m")
    adsb_radius_m: float = Field(5.0, gt=0, le=1000, description="m, unlisted emitters")
    adsb_radius_by_emitter_m: dict[str, float] = Field(
        default_factory=lambda: {
            "uav": 1.0,
            "rotorcraft": 10.0,
            "light": 10.0,
            "small": 15.0,
            "large": 40.0,
            "high_vortex_large": 40.0,
            "heavy": 60.0,
            "glider": 15.0,
            "lighter_air": 20.0,
            "parachute": 5.0,
            "ultra_light": 8.0,
            "point_obstacle": 2.0,
        },
        description="m by emitter type name",
    )
    adsb_half_height_m: float = Field(0.0, ge=0, le=1000, description="m")
    adsb_max_tslc_s: int = Field(10, ge=0, le=255, description="s; older reports ignored")
    adsb_id: Literal["callsign", "icao"] = "callsign"
    track_velocity: bool = Field(True, description="OBSTACLE_DISTANCE_3D velocity by tracking")
    track_max_gap_s: float = Field(2.0, gt=0, le=60, description="s; a longer gap restarts")
    track_smoothing: float = Field(0.5, gt=0, le=1, description="weight of the newest estimate")
    track_max_speed_mps: float = Field(60.0, gt=0, le=400, description="faster: a jump")

    @field_validator("adsb_radius_by_emitter_m")
    @classmethod
    def _emitters(cls, v: dict[str, float]) -> dict[str, float]:
        for name, r in v.items():
            if name not in EMITTER_TYPES:
                raise ValueError(f"unknown emitter type {name!r} ({', '.join(EMITTER_TYPES)})")
            if not (math.isfinite(r) and 0.0 < r <= _MAX_RADIUS_M):
                raise ValueError(f"{name}: radius {r!r} must be in (0, {_MAX_RADIUS_M:g}] m")
        return v

    @model_validator(mode="after")
    def _sector(self) -> Self:
        if self.sector_radius_m > self.sector_max_radius_m:
            raise ValueError("sector_radius_m is above sector_max_radius_m")
        return self


@dataclass(frozen=True, slots=True)
class VehiclePose:
    """Where the vehicle is: LOCAL_NED position (m) and attitude (unit quaternion w, x, y, z)."""

    position_ned_m: Vec3
    q_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_euler(
        cls, position_ned_m: Vec3, roll_rad: float, pitch_rad: float, yaw_rad: float
    ) -> VehiclePose:
        """From ATTITUDE's roll, pitch, yaw (aerospace z-y-x order)."""
        cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
        cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
        cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
        q = (
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        )
        return cls(position_ned_m, q)


@dataclass(frozen=True, slots=True)
class ObstacleUpdate:
    """What one message yields: obstacles, and the scan key when they are a whole scan."""

    obstacles: ObstacleSet
    scan: str | None = None


@dataclass(slots=True)
class ParserStats:
    messages: int = 0  # obstacle messages offered (of the three types)
    obstacles: int = 0  # obstacles produced
    bad: dict[str, int] = field(default_factory=dict)  # the sender broke a rule, by reason
    ignored: dict[str, int] = field(default_factory=dict)  # valid but unusable, by reason


class _Drop(Exception):  # noqa: N818 - internal control flow, never escapes
    def __init__(self, bad: bool, reason: str) -> None:
        self.bad = bad
        self.reason = reason


def _bad(reason: str) -> _Drop:
    return _Drop(True, reason)


def _ignored(reason: str) -> _Drop:
    return _Drop(False, reason)


def _num(v: Any) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError, OverflowError):
        raise _bad("non_numeric") from None
    if not math.isfinite(x):
        raise _bad("non_finite")
    return x


def _int(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _bad("non_numeric")
    return v


def _pose(pose: VehiclePose | None) -> tuple[Vec3, tuple[float, float, float, float]]:
    if pose is None:
        raise _ignored("no_pose")
    try:
        px, py, pz = (_num(c) for c in pose.position_ned_m)
        w, x, y, z = (_num(c) for c in pose.q_wxyz)
    except (_Drop, TypeError, ValueError):
        raise _bad("bad_pose") from None
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (1e-6 < n < 1e6) or max(abs(px), abs(py), abs(pz)) > MAX_ABS_COORD_M:
        raise _bad("bad_pose")
    return (px, py, pz), (w / n, x / n, y / n, z / n)


def _frd_to_ned(q: tuple[float, float, float, float], v: Vec3) -> Vec3:
    w, x, y, z = q
    a, b, c = v
    return (
        (1 - 2 * (y * y + z * z)) * a + 2 * (x * y - w * z) * b + 2 * (x * z + w * y) * c,
        2 * (x * y + w * z) * a + (1 - 2 * (x * x + z * z)) * b + 2 * (y * z - w * x) * c,
        2 * (x * z - w * y) * a + 2 * (y * z + w * x) * b + (1 - 2 * (x * x + y * y)) * c,
    )


def _yaw(q: tuple[float, float, float, float]) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _in_bounds(p: Vec3) -> Vec3:
    if not all(math.isfinite(c) and abs(c) <= MAX_ABS_COORD_M for c in p):
        raise _bad("out_of_bounds")
    return p


def _callsign(raw: Any) -> str:
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes | bytearray) else str(raw)
    return "".join(ch for ch in text.upper() if "A" <= ch <= "Z" or "0" <= ch <= "9")[:8]


def _home_wgs84(home: tuple[float, float, float] | None) -> Vec3:
    """The home position (latitude, longitude in degrees, altitude AMSL in m), checked."""
    if home is None:
        raise _ignored("no_home")
    try:
        lat0, lon0, alt0 = (_num(c) for c in home)
    except (_Drop, TypeError, ValueError):
        raise _bad("bad_home") from None
    if not (abs(lat0) <= 90.0 and abs(lon0) <= 180.0 and abs(alt0) <= 1e5):
        raise _bad("bad_home")
    return lat0, lon0, alt0


def _adsb_velocity(msg: Any, flags: int) -> Vec3:
    """An ADSB_VEHICLE's velocity in NED, m/s, from the fields its flags mark as valid."""
    vn = ve = vd = 0.0
    if flags & _FLAG_VELOCITY and flags & _FLAG_HEADING:
        heading = _int(msg.heading)
        if not 0 <= heading <= 36000:
            raise _bad("bad_heading")
        speed = _int(msg.hor_velocity) / 100.0
        h = math.radians(heading / 100.0)
        vn, ve = speed * math.cos(h), speed * math.sin(h)
    if flags & _FLAG_VERTICAL:
        vd = -_int(msg.ver_velocity) / 100.0
    if max(abs(vn), abs(ve), abs(vd)) > 1e3:
        raise _bad("out_of_bounds")
    return vn, ve, vd


def _one(oid: str, c: Vec3, r: float, v: Vec3 = (0.0, 0.0, 0.0), hh: float = 0.0) -> ObstacleSet:
    return ObstacleSet(
        (oid,),
        np.array((c,), dtype=np.float64),
        np.array((v,), dtype=np.float64),
        np.array((r,), dtype=np.float64),
        np.array((hh,), dtype=np.float64),
    )


class MavlinkObstacleParser:
    """OBSTACLE_DISTANCE_3D, OBSTACLE_DISTANCE, ADSB_VEHICLE -> obstacles (module notes)."""

    def __init__(self, *, config: MavlinkObstacleConfig | None = None) -> None:
        cfg = MavlinkObstacleConfig() if config is None else config
        if not isinstance(cfg, MavlinkObstacleConfig):
            raise MavlinkObstacleError(
                f"config: must be a MavlinkObstacleConfig, got {type(cfg).__name__}"
            )
        self.config = cfg
        self.stats = ParserStats()
        self._emitter_radius = {
            EMITTER_TYPES[name]: r for name, r in cfg.adsb_radius_by_emitter_m.items()
        }
        self._anon_key: tuple[int, int, int] | None = None
        self._anon_count = 0
        # OBSTACLE_DISTANCE_3D tracks: id -> (time_boot_ms, centre, velocity, estimated)
        self._tracks: dict[str, tuple[int, Vec3, Vec3, bool]] = {}

    def parse(
        self,
        msg: Any,
        *,
        pose: VehiclePose | None = None,
        home_wgs84: tuple[float, float, float] | None = None,
    ) -> ObstacleUpdate | None:
        """The obstacles in ``msg``, or None (counted unless it is another message type)."""
        try:
            kind = msg.get_type()
        except Exception:  # noqa: BLE001 - anything that is not a message is not ours
            return None
        handler: Callable[
            [Any, VehiclePose | None, tuple[float, float, float] | None], ObstacleUpdate
        ]
        if kind == "OBSTACLE_DISTANCE_3D":
            handler = self._obstacle_3d
        elif kind == "OBSTACLE_DISTANCE":
            handler = self._sectors
        elif kind == "ADSB_VEHICLE":
            handler = self._adsb
        else:
            return None
        s = self.stats
        s.messages += 1
        try:
            update = handler(msg, pose, home_wgs84)
        except _Drop as drop:
            counts = s.bad if drop.bad else s.ignored
            counts[drop.reason] = counts.get(drop.reason, 0) + 1
            return None
        except (AttributeError, TypeError, ValueError, OverflowError, IndexError):
            s.bad["malformed"] = s.bad.get("malformed", 0) + 1
            return None
        s.obstacles += update.obstacles.count
        return update

    # -- OBSTACLE_DISTANCE_3D -----------------------------------------------------------------

    def _obstacle_3d(
        self, msg: Any, pose: VehiclePose | None, _home: tuple[float, float, float] | None
    ) -> ObstacleUpdate:
        frame = _int(msg.frame)
        point = (_num(msg.x), _num(msg.y), _num(msg.z))
        lo, hi = _num(msg.min_distance), _num(msg.max_distance)
        if not 0.0 <= lo < hi:
            raise _bad("bad_range_limits")
        if frame == _FRAME_LOCAL_NED:
            centre = _in_bounds(point)
            dist = None
            if pose is not None:
                p, _ = _pose(pose)
                dist = math.dist(p, centre)
        elif frame == _FRAME_BODY_FRD:
            p, q = _pose(pose)
            if max(abs(c) for c in point) > MAX_ABS_COORD_M:
                raise _bad("out_of_bounds")
            off = _frd_to_ned(q, point)
            centre = _in_bounds((p[0] + off[0], p[1] + off[1], p[2] + off[2]))
            dist = math.sqrt(point[0] ** 2 + point[1] ** 2 + point[2] ** 2)
        else:
            raise _ignored("frame")
        if dist is not None and not lo - _SLACK_M <= dist <= hi + _SLACK_M:
            raise _ignored("beyond_range")
        sys_id, comp_id = self._src(msg)
        n = _int(msg.obstacle_id)
        if n == UINT16_MAX:
            key = (sys_id, comp_id, _int(msg.time_boot_ms))
            if key != self._anon_key:
                self._anon_key, self._anon_count = key, 0
            oid = f"mav3d:{sys_id}.{comp_id}:t{key[2]}:{self._anon_count}"
            self._anon_count += 1
            vel: Vec3 = (0.0, 0.0, 0.0)
        else:
            oid = f"mav3d:{sys_id}.{comp_id}:{n}"
            vel = self._track(oid, _int(msg.time_boot_ms), centre)
        return ObstacleUpdate(_one(oid, centre, self.config.point_radius_m, vel))

    def _track(self, oid: str, t_ms: int, c: Vec3) -> Vec3:
        """The velocity of a tracked point from its previous report (see module notes)."""
        cfg = self.config
        v: Vec3 = (0.0, 0.0, 0.0)
        if not cfg.track_velocity:
            return v
        tracks = self._tracks
        prev = tracks.pop(oid, None)  # re-inserted last: the dict stays oldest-first
        estimated = False
        if prev is not None:
            t0, c0, v0, had = prev
            dt = (t_ms - t0) / 1000.0
            if dt == 0.0:
                v, estimated = v0, had
            elif 0.0 < dt <= cfg.track_max_gap_s:
                rx, ry, rz = (c[0] - c0[0]) / dt, (c[1] - c0[1]) / dt, (c[2] - c0[2]) / dt
                if math.sqrt(rx * rx + ry * ry + rz * rz) <= cfg.track_max_speed_mps:
                    a = cfg.track_smoothing if had else 1.0
                    b = 1.0 - a
                    v = (a * rx + b * v0[0], a * ry + b * v0[1], a * rz + b * v0[2])
                    estimated = True
        tracks[oid] = (t_ms, c, v, estimated)
        if len(tracks) > _MAX_TRACKS:
            del tracks[next(iter(tracks))]
        return v

    # -- OBSTACLE_DISTANCE --------------------------------------------------------------------

    def _sectors(
        self, msg: Any, pose: VehiclePose | None, _home: tuple[float, float, float] | None
    ) -> ObstacleUpdate:
        cfg = self.config
        frame = _int(msg.frame)
        if frame not in (_FRAME_GLOBAL, _FRAME_LOCAL_NED, _FRAME_BODY_FRD):
            raise _ignored("frame")
        lo, hi = _int(msg.min_distance), _int(msg.max_distance)
        if not 0 < lo < hi:
            raise _bad("bad_range_limits")
        inc_f = _num(msg.increment_f)
        inc = inc_f if inc_f > 0.0 else float(_int(msg.increment))
        if not 0.0 < inc <= 90.0:
            raise _bad("bad_increment")
        offset = _num(msg.angle_offset)
        if abs(offset) > 360.0:
            raise _bad("bad_angle_offset")
        distances = list(msg.distances)
        (px, py, pz), q = _pose(pose)
        base = math.radians(offset) + (_yaw(q) if frame == _FRAME_BODY_FRD else 0.0)
        s = math.sin(math.radians(inc) / 2.0)
        sys_id, comp_id = self._src(msg)
        prefix = f"mavod:{sys_id}.{comp_id}.{_int(msg.sensor_type)}"
        ids: list[str] = []
        centres: list[Vec3] = []
        radii: list[float] = []
        if any(isinstance(d, bool) or not isinstance(d, int) for d in distances):
            raise _bad("non_numeric")
        no_obstacle = (UINT16_MAX, hi + 1)
        # 72 sectors, most of them empty: the ones in range picked in one pass
        for j, d_cm in [
            (j, d) for j, d in enumerate(distances) if lo <= d <= hi and d not in no_obstacle
        ]:
            d = d_cm / 100.0
            if cfg.sector_radius == "wedge":
                r = min(max(d * s / (1.0 - s), cfg.sector_radius_m), cfg.sector_max_radius_m)
            else:
                r = cfg.sector_radius_m
            bearing = base + math.radians(inc) * j
            rng = d + r
            ids.append(f"{prefix}:{j}")
            centres.append(
                _in_bounds((px + rng * math.cos(bearing), py + rng * math.sin(bearing), pz))
            )
            radii.append(r)
        n = len(ids)
        obstacles = ObstacleSet(
            tuple(ids),
            np.array(centres, dtype=np.float64).reshape(n, 3),
            np.zeros((n, 3)),
            np.array(radii, dtype=np.float64).reshape(n),
            np.full(n, cfg.sector_half_height_m),
        )
        return ObstacleUpdate(obstacles, scan=prefix)

    # -- ADSB_VEHICLE -------------------------------------------------------------------------

    def _adsb(
        self, msg: Any, _unused_pose: VehiclePose | None, home: tuple[float, float, float] | None
    ) -> ObstacleUpdate:
        cfg = self.config
        flags = _int(msg.flags)
        if flags & (_FLAG_COORDS | _FLAG_ALTITUDE) != (_FLAG_COORDS | _FLAG_ALTITUDE):
            raise _ignored("flags")
        lat0, lon0, alt0 = _home_wgs84(home)
        if _int(msg.tslc) > cfg.adsb_max_tslc_s:
            raise _ignored("stale")
        lat, lon = _int(msg.lat) / 1e7, _int(msg.lon) / 1e7
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0):
            raise _bad("bad_coords")
        alt = _int(msg.altitude) / 1000.0
        centre = _in_bounds(global_to_ned(lat, lon, alt, lat0, lon0, alt0))
        velocity = _adsb_velocity(msg, flags)
        icao = _int(msg.ICAO_address) & 0xFFFFFFFF
        oid = f"ICAO-{icao:06X}"
        if cfg.adsb_id == "callsign" and flags & _FLAG_CALLSIGN:
            oid = _callsign(msg.callsign) or oid
        radius = self._emitter_radius.get(_int(msg.emitter_type), cfg.adsb_radius_m)
        return ObstacleUpdate(_one(oid, centre, radius, velocity, cfg.adsb_half_height_m))

    @staticmethod
    def _src(msg: Any) -> tuple[int, int]:
        try:
            return int(msg.get_srcSystem()), int(msg.get_srcComponent())
        except Exception:  # noqa: BLE001 - a message built in memory may lack a header
            return 0, 0
