"""The SITL world's obstacles as broadcasts: MAVLink messages and the MQTT payload (sans-IO).

Theory of operation
-------------------
An :class:`ObstacleBroadcaster` is driven by one call, ``step(t_s, obstacles, position,
quaternion)``: the world's :class:`~companion.planner.types.ObstacleSet` at simulated time
``t_s`` and the vehicle's true position and attitude. It returns a :class:`BroadcastOutput`:
the pymavlink message objects due now (``pymavlink.dialects.v20.ardupilotmega``, ready for
the codec) and, when due, the MQTT payload bytes (:mod:`companion.obstacles.schema`). Each
kind has its own enable flag and rate in simulated time (:class:`BroadcastConfig`); a kind
is due when ``t_s`` reaches its next slot, and slots advance by whole periods from t = 0 so
the long-run rate is exact whatever the tick, and a late tick sends once (no burst), as
:class:`~sim_bridge.autopilot.telemetry.Schedule` does for telemetry. Time never goes back.
No socket, no clock, no logging: the edges send, publish and log.

Each kind goes out from its own MAVLink component, as a real sensor's would, on the
autopilot's system id: OBSTACLE_DISTANCE and OBSTACLE_DISTANCE_3D from
MAV_COMP_ID_OBSTACLE_AVOIDANCE (196), ADSB_VEHICLE from MAV_COMP_ID_ADSB (156); each
``component_id`` is configurable. (The session frames them; see :meth:`BroadcastConfig.
components`.)

The kinds:

``OBSTACLE_DISTANCE`` (a 360-degree horizontal range sensor on the vehicle)
    72 sectors of 5 degrees. Frame ``MAV_FRAME_BODY_FRD`` by default: element ``j`` is the
    wedge centred ``j * 5`` degrees clockwise of the vehicle's nose (``angle_offset`` 0,
    ``increment`` 5 and ``increment_f`` 5.0), which is how ArduPilot's AP_Proximity_MAV reads
    the message (it takes ``j * increment + angle_offset`` as element ``j``'s direction from
    the nose and ignores ``frame``) and what PX4's collision prevention accepts as BODY_FRD.
    ``local_ned`` makes element 0 face north instead (``MAV_FRAME_LOCAL_NED``). The scan
    plane is horizontal at the vehicle's altitude (a levelled sensor: only yaw turns it).
    Each element is the distance, in cm, to the nearest obstacle surface over *all* rays of
    its wedge (a thin pole between two ray directions is not missed), floored to the cm and
    held within [max(min, 1), max] cm: nearer readings saturate at the minimum range rather
    than vanish (ArduPilot drops 0 and anything under ``min_distance``), and the vehicle
    inside an obstacle reads the minimum everywhere. A sector with nothing within the
    maximum range reads ``max_distance + 1`` ("no obstacle", per the message definition);
    ``no_obstacle = "uint16_max"`` sends UINT16_MAX ("unknown") instead, which PX4 treats as
    "no data" (it then refuses to fly that way when CP_GO_NO_DATA is 0).

    The geometry (:func:`sector_distances`, vectorised over obstacles x sectors): the
    capsule's axis runs from ``z_c - h`` to ``z_c + h``; at the vehicle's altitude ``z`` the
    vertical gap to the axis is ``g = |z - clip(z, z_c - h, z_c + h)|``, so the plane cuts
    a disc of radius ``rho = sqrt(r^2 - g^2)`` (nothing when ``g >= r``: a capsule wholly
    above or below the plane is not seen). For a disc at horizontal distance ``D > rho`` and
    bearing ``beta``, the ray at bearing ``theta`` (``delta = theta - beta``) meets the
    circle where ``t^2 - 2 t D cos(delta) + D^2 - rho^2 = 0``; the near root
    ``t = D cos(delta) - sqrt(rho^2 - D^2 sin^2(delta))`` exists for
    ``|delta| <= asin(rho / D)``. ``dt/d|delta| = D sin|delta| (D cos(delta) /
    sqrt(rho^2 - D^2 sin^2(delta)) - 1) >= 0`` because ``D >= rho``, so over a wedge the
    nearest hit is on the ray with the smallest ``|delta|``: ``delta* = max(|delta_c| - w/2,
    0)`` for the wedge centred at ``delta_c`` of width ``w``. When the wedge contains the
    bearing that is ``D - rho``. ``D <= rho`` (the vehicle inside the cross-section) reads 0.

``OBSTACLE_DISTANCE_3D`` (one message per obstacle)
    ``obstacle_id`` is stable per obstacle id for the broadcaster's life (0, 1, 2, ... in
    order of first appearance; UINT16_MAX once 65,535 ids are used). The point is, by
    default, the obstacle's surface point closest to the vehicle (what a sensor sees, and
    what ArduPilot expects: it takes the vector's length as the obstacle's distance), or
    its centre (``point = "centre"``: the message has no radius field, so the receiver
    must know the sizes). Frame ``MAV_FRAME_LOCAL_NED`` (x, y, z are the point's local
    position) by default, or ``MAV_FRAME_BODY_FRD`` (the vector from the vehicle to the
    point in body axes: the only frame ArduPilot accepts). ``min_distance`` and
    ``max_distance`` are the configured sensor range (m); with ``in_range_only`` obstacles
    whose surface is beyond the maximum range are not sent. All messages of one step carry
    the same ``time_boot_ms`` (ArduPilot groups them into one scan by it).

``ADSB_VEHICLE`` (moving obstacles with ``transponder = true``)
    The centre's latitude, longitude (``companion.geo.ned_to_global`` around the home point)
    and geometric altitude AMSL; course over ground, horizontal speed and vertical speed
    (positive up) from the velocity; callsign from the id (upper-case letters and digits,
    8 at most); a 24-bit ICAO address from a hash of the id (stable across runs, probed
    past collisions); emitter type from the config (UAV by default); flags: coordinates,
    altitude, velocity, vertical velocity and callsign valid, heading valid when the
    horizontal speed is at least ``min_heading_speed_mps``, and SIMULATED unless turned off.

MQTT payload
    The whole snapshot as one :class:`~companion.obstacles.schema.ObstacleFeed` (frame
    LOCAL_NED, ``t_s`` = simulated time, ``seq`` = 0, 1, 2, ... per payload, ``ttl_s`` from
    the config). A snapshot that cannot be encoded (over the size limit) is counted in
    :attr:`BroadcastStats.payload_errors` and skipped; the error is kept in
    :attr:`ObstacleBroadcaster.last_error`.
"""

from __future__ import annotations

import functools
import hashlib
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Literal, Protocol, Self, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, model_validator
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.config import StrictModel
from companion.geo import ned_to_global
from companion.mission.models import ObstacleConfig
from companion.obstacles.schema import ObstacleFeed, PayloadError, encode_payload
from companion.planner.types import FloatArray, ObstacleSet
from sim_bridge.autopilot.core import HomeConfig
from sim_bridge.autopilot.telemetry import Schedule

__all__ = [
    "SECTOR_COUNT",
    "SECTOR_WIDTH_DEG",
    "UINT16_MAX",
    "AdsbConfig",
    "BroadcastConfig",
    "BroadcastError",
    "BroadcastOutput",
    "BroadcastStats",
    "MqttFeedConfig",
    "Obstacle3dConfig",
    "ObstacleBroadcaster",
    "SectorScanConfig",
    "sector_distances",
]

SECTOR_COUNT: Final = 72
SECTOR_WIDTH_DEG: Final = 5.0
UINT16_MAX: Final = 65535
_ICAO_MASK: Final = 0xFFFFFF
_MQTT_KEY: Final = -1  # the payload's slot in the schedule (not a MAVLink message id)
_TWO_PI: Final = 2.0 * math.pi

SensorType = Literal["laser", "ultrasound", "infrared", "radar", "unknown"]
_SENSOR_TYPES: Final = {
    "laser": mav.MAV_DISTANCE_SENSOR_LASER,
    "ultrasound": mav.MAV_DISTANCE_SENSOR_ULTRASOUND,
    "infrared": mav.MAV_DISTANCE_SENSOR_INFRARED,
    "radar": mav.MAV_DISTANCE_SENSOR_RADAR,
    "unknown": mav.MAV_DISTANCE_SENSOR_UNKNOWN,
}
EmitterType = Literal[
    "no_info", "light", "small", "rotorcraft", "glider", "lighter_air", "parachute",
    "ultra_light", "uav", "point_obstacle",
]  # fmt: skip
_EMITTER_TYPES: Final = {
    "no_info": mav.ADSB_EMITTER_TYPE_NO_INFO,
    "light": mav.ADSB_EMITTER_TYPE_LIGHT,
    "small": mav.ADSB_EMITTER_TYPE_SMALL,
    "rotorcraft": mav.ADSB_EMITTER_TYPE_ROTOCRAFT,
    "glider": mav.ADSB_EMITTER_TYPE_GLIDER,
    "lighter_air": mav.ADSB_EMITTER_TYPE_LIGHTER_AIR,
    "parachute": mav.ADSB_EMITTER_TYPE_PARACHUTE,
    "ultra_light": mav.ADSB_EMITTER_TYPE_ULTRA_LIGHT,
    "uav": mav.ADSB_EMITTER_TYPE_UAV,
    "point_obstacle": mav.ADSB_EMITTER_TYPE_POINT_OBSTACLE,
}
_ADSB_ALWAYS: Final = (
    mav.ADSB_FLAGS_VALID_COORDS
    | mav.ADSB_FLAGS_VALID_ALTITUDE
    | mav.ADSB_FLAGS_VALID_VELOCITY
    | mav.ADSB_FLAGS_VERTICAL_VELOCITY_VALID
    | mav.ADSB_FLAGS_VALID_CALLSIGN
)


class BroadcastError(ValueError):
    """The broadcaster was misused (time went back, arrays of the wrong shape)."""


# -- configuration --------------------------------------------------------------------------


class _SensorRange(Protocol):
    min_range_m: float
    max_range_m: float


_R = TypeVar("_R", bound=_SensorRange)


def _range_in_order(model: _R) -> _R:
    """A sensor's range limits: the minimum below the maximum."""
    if model.min_range_m >= model.max_range_m:
        raise ValueError(
            f"min_range_m ({model.min_range_m}) must be below max_range_m ({model.max_range_m})"
        )
    return model


class SectorScanConfig(StrictModel):
    """OBSTACLE_DISTANCE: a horizontal 360-degree range sensor, 72 sectors of 5 degrees."""

    enabled: bool = True
    component_id: int = Field(
        mav.MAV_COMP_ID_OBSTACLE_AVOIDANCE,
        ge=1,
        le=255,
        description="MAVLink component it is sent from (the range sensor's, as a real one is)",
    )
    rate_hz: float = Field(10.0, gt=0, le=1000, description="Hz, simulated time")
    frame: Literal["body_frd", "local_ned"] = Field(
        "body_frd", description="element 0 faces the nose (body_frd) or north (local_ned)"
    )
    min_range_m: float = Field(0.2, ge=0, description="m; nearer readings saturate here")
    max_range_m: float = Field(40.0, gt=0, le=655.0, description="m (at most 65,500 cm)")
    no_obstacle: Literal["max_plus_one", "uint16_max"] = Field(
        "max_plus_one", description="what a sector with nothing in range reads"
    )
    sensor_type: SensorType = "laser"

    _range = model_validator(mode="after")(_range_in_order)


class Obstacle3dConfig(StrictModel):
    """OBSTACLE_DISTANCE_3D: one message per obstacle."""

    enabled: bool = True
    component_id: int = Field(
        mav.MAV_COMP_ID_OBSTACLE_AVOIDANCE,
        ge=1,
        le=255,
        description="MAVLink component it is sent from (the obstacle sensor's, as a real one is)",
    )
    rate_hz: float = Field(10.0, gt=0, le=1000, description="Hz, simulated time")
    frame: Literal["local_ned", "body_frd"] = Field(
        "local_ned", description="local position of the point, or vehicle-to-point in FRD"
    )
    point: Literal["closest", "centre"] = Field(
        "closest", description="the surface point closest to the vehicle, or the centre"
    )
    min_range_m: float = Field(0.0, ge=0, description="m, sent as min_distance")
    max_range_m: float = Field(100.0, gt=0, le=1.0e6, description="m, sent as max_distance")
    in_range_only: bool = Field(False, description="skip obstacles beyond max_range_m")
    sensor_type: SensorType = "unknown"

    _range = model_validator(mode="after")(_range_in_order)


class AdsbConfig(StrictModel):
    """ADSB_VEHICLE for moving obstacles that carry a transponder."""

    enabled: bool = True
    component_id: int = Field(
        mav.MAV_COMP_ID_ADSB,
        ge=1,
        le=255,
        description="MAVLink component it is sent from (the ADS-B receiver's, as a real one is)",
    )
    rate_hz: float = Field(2.0, gt=0, le=100, description="Hz, simulated time")
    emitter_type: EmitterType = "uav"
    simulated: bool = Field(True, description="set ADSB_FLAGS_SIMULATED")
    min_heading_speed_mps: float = Field(
        0.2, ge=0, description="m/s; slower, the course is flagged invalid"
    )


class MqttFeedConfig(StrictModel):
    """The MQTT payload (the publisher edge sends it; this only builds it)."""

    enabled: bool = True
    rate_hz: float = Field(10.0, gt=0, le=1000, description="Hz, simulated time")
    ttl_s: float | None = Field(1.0, gt=0, le=3600, description="per-obstacle TTL, s")
    source: str | None = Field("sim_bridge", min_length=1, max_length=64)


class BroadcastConfig(StrictModel):
    obstacle_distance: SectorScanConfig = SectorScanConfig()
    obstacle_distance_3d: Obstacle3dConfig = Obstacle3dConfig()
    adsb: AdsbConfig = AdsbConfig()
    mqtt: MqttFeedConfig = MqttFeedConfig()

    def components(self) -> dict[int, int]:
        """MAVLink message id -> the component id it is sent from."""
        return {
            mav.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: self.obstacle_distance.component_id,
            mav.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D: self.obstacle_distance_3d.component_id,
            mav.MAVLINK_MSG_ID_ADSB_VEHICLE: self.adsb.component_id,
        }


# -- results --------------------------------------------------------------------------------


@dataclass(slots=True)
class BroadcastStats:
    obstacle_distance: int = 0  # OBSTACLE_DISTANCE messages built
    obstacle_distance_3d: int = 0
    adsb_vehicle: int = 0
    payloads: int = 0  # MQTT payloads built
    payload_errors: int = 0  # snapshots that could not be encoded (too large)
    ids_exhausted: int = 0  # 3D messages sent with UINT16_MAX: more than 65,535 ids seen


@dataclass(frozen=True, slots=True)
class BroadcastOutput:
    """What one step produced: MAVLink messages (in order) and the MQTT payload, if due."""

    messages: list[Any] = field(default_factory=list)
    payload: bytes | None = None


# -- geometry -------------------------------------------------------------------------------


@functools.cache
def _arange(count: int) -> NDArray[np.int_]:
    a = np.arange(count)
    a.flags.writeable = False
    return a


def sector_distances(
    centers_ned_m: FloatArray,
    radii_m: FloatArray,
    half_heights_m: FloatArray,
    position_ned_m: FloatArray,
    *,
    first_bearing_rad: float,
    increment_rad: float,
    count: int = SECTOR_COUNT,
) -> FloatArray:
    """Nearest obstacle surface (m) in each horizontal wedge at the position's altitude.

    Wedge ``j`` is centred on the bearing ``first_bearing_rad + j * increment_rad``
    (clockwise from north) and is ``|increment_rad|`` wide. ``inf`` where nothing is seen.
    See the module notes for the derivation.
    """
    out = np.full(count, np.inf)
    if radii_m.shape[0] == 0:
        return out
    px, py, pz = (float(c) for c in position_ned_m)
    cz = centers_ned_m[:, 2]
    gap = np.abs(pz - np.clip(pz, cz - half_heights_m, cz + half_heights_m))
    rho2 = radii_m * radii_m - gap * gap
    cut = rho2 > 0.0
    if not cut.any():
        return out
    rho = np.sqrt(rho2[cut])
    dn = centers_ned_m[cut, 0] - px
    de = centers_ned_m[cut, 1] - py
    dist = np.hypot(dn, de)
    bearing = np.arctan2(de, dn)
    theta = first_bearing_rad + increment_rad * _arange(count)
    delta = np.remainder(theta[None, :] - bearing[:, None] + math.pi, _TWO_PI) - math.pi
    dstar = np.maximum(np.abs(delta) - 0.5 * abs(increment_rad), 0.0)
    d = dist[:, None]
    off = d * np.sin(dstar)  # the disc centre's distance from the nearest ray of the wedge
    r = rho[:, None]
    hit = (dstar < 0.5 * math.pi) & (off <= r)
    t = d * np.cos(dstar) - np.sqrt(np.maximum(r * r - off * off, 0.0))
    t = np.where(hit, np.maximum(t, 0.0), np.inf)
    t[dist <= rho, :] = 0.0
    result: FloatArray = t.min(axis=0)
    return result


def _closest_points(obstacles: ObstacleSet, p: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Each obstacle's surface point nearest ``p`` (N, 3), and ``p``'s distance to it (N,)."""
    c = obstacles.center_ned_m
    hh = obstacles.half_height_m
    axis = c.copy()
    axis[:, 2] = np.clip(p[2], c[:, 2] - hh, c[:, 2] + hh)
    w = p[None, :] - axis
    norm = np.sqrt(np.einsum("ij,ij->i", w, w))
    safe = norm > 1e-12
    unit = np.zeros_like(w)
    unit[safe] = w[safe] / norm[safe, None]
    unit[~safe] = (1.0, 0.0, 0.0)  # on the axis: every direction is as near; take north
    r = obstacles.radius_m
    points = axis + unit * r[:, None]
    return points, np.abs(norm - r)


def _rotation_body_to_ned(q_wxyz: FloatArray) -> FloatArray:
    w, x, y, z = (float(c) for c in q_wxyz / np.linalg.norm(q_wxyz))
    return np.array(
        (
            (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
        )
    )


def _vector(v: ArrayLike, n: int) -> FloatArray | None:
    """``v`` as a float64 array of shape ``(n,)``, or None unless it is one and finite.

    Called every frame with the plant's own arrays: those are checked with plain floats
    (a few numpy calls on 3 elements cost more than the rest of a frame's broadcasts).
    """
    a = v if isinstance(v, np.ndarray) and v.dtype == np.float64 else np.asarray(v, np.float64)
    if a.shape != (n,):
        return None
    isfinite = math.isfinite
    for c in a.tolist():
        if not isfinite(c):
            return None
    return a


def _callsign(obstacle_id: str, icao: int) -> bytes:
    s = "".join(ch for ch in obstacle_id.upper() if "A" <= ch <= "Z" or "0" <= ch <= "9")
    return (s[:8] or f"OBS{icao:05X}"[:8]).encode("ascii")


# -- the broadcaster ------------------------------------------------------------------------


class ObstacleBroadcaster:
    """Builds the world's obstacle broadcasts each step (see the module notes)."""

    def __init__(
        self,
        *,
        config: BroadcastConfig | None = None,
        home: HomeConfig | None = None,
        transponder_ids: Iterable[str] = (),
    ) -> None:
        cfg = BroadcastConfig() if config is None else config
        if not isinstance(cfg, BroadcastConfig):
            raise BroadcastError(f"config: must be a BroadcastConfig, got {type(cfg).__name__}")
        h = HomeConfig() if home is None else home
        if not isinstance(h, HomeConfig):
            raise BroadcastError(f"home: must be a HomeConfig, got {type(h).__name__}")
        if isinstance(transponder_ids, str):
            raise BroadcastError("transponder_ids: an iterable of ids, not one string")
        self.config = cfg
        self.home = h
        self.transponder_ids = frozenset(transponder_ids)
        self.stats = BroadcastStats()
        self.last_error: PayloadError | None = None
        intervals: dict[int, float] = {}
        for key, kind in (
            (mav.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, cfg.obstacle_distance),
            (mav.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D, cfg.obstacle_distance_3d),
            (mav.MAVLINK_MSG_ID_ADSB_VEHICLE, cfg.adsb),
            (_MQTT_KEY, cfg.mqtt),
        ):
            if kind.enabled:
                intervals[key] = 1.0 / kind.rate_hz
        self._schedule = Schedule(intervals)
        self._t_s = -math.inf
        self._seq = 0
        self._ids3d: dict[str, int] = {}
        self._icao: dict[str, int] = {}
        self._icao_used: set[int] = set()

    @classmethod
    def for_obstacles(
        cls,
        obstacles: Sequence[ObstacleConfig],
        *,
        config: BroadcastConfig | None = None,
        home: HomeConfig | None = None,
    ) -> Self:
        """A broadcaster for a scenario's obstacles: ADS-B for the moving transponders."""
        ids = [o.id for o in obstacles if o.transponder and o.moving]
        return cls(config=config, home=home, transponder_ids=ids)

    # -- stable identifiers -------------------------------------------------------------------

    def obstacle_id(self, obstacle_id: str) -> int:
        """The OBSTACLE_DISTANCE_3D ``obstacle_id`` of an obstacle (assigned on first use)."""
        n = self._ids3d.get(obstacle_id)
        if n is None:
            if len(self._ids3d) >= UINT16_MAX:
                return UINT16_MAX
            n = len(self._ids3d)
            self._ids3d[obstacle_id] = n
        return n

    def icao_address(self, obstacle_id: str) -> int:
        """The 24-bit ICAO address of an obstacle: a hash of its id, probed past collisions."""
        a = self._icao.get(obstacle_id)
        if a is None:
            digest = hashlib.blake2s(obstacle_id.encode(), digest_size=3).digest()
            a = int.from_bytes(digest, "big") or 1
            while a in self._icao_used:
                a = (a % _ICAO_MASK) + 1  # 1 .. 0xFFFFFF, never 0
            self._icao[obstacle_id] = a
            self._icao_used.add(a)
        return a

    # -- the step -----------------------------------------------------------------------------

    def idle_at(self, t_s: float) -> bool:
        """True when :meth:`step` at ``t_s`` would send and build nothing (so the caller
        need not bring the world and the pose up to date for it)."""
        return t_s >= self._t_s and not self._schedule.may_be_due(t_s)

    def step(
        self,
        t_s: float,
        obstacles: ObstacleSet,
        position_ned_m: ArrayLike,
        quaternion_wxyz: ArrayLike,
    ) -> BroadcastOutput:
        """Everything due at simulated time ``t_s`` (boot = 0), for the vehicle's true pose."""
        p, q = self._checked_step(t_s, position_ned_m, quaternion_wxyz)
        self._t_s = t_s
        due = self._schedule.due(t_s)
        if not due:  # most frames: nothing more to do
            return BroadcastOutput()
        msgs: list[Any] = []
        payload: bytes | None = None
        for key in due:
            if key == mav.MAVLINK_MSG_ID_OBSTACLE_DISTANCE:
                msgs.append(self.obstacle_distance(t_s, obstacles, p, q))
            elif key == mav.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D:
                msgs.extend(self.obstacle_distance_3d(t_s, obstacles, p, q))
            elif key == mav.MAVLINK_MSG_ID_ADSB_VEHICLE:
                msgs.extend(self.adsb_vehicles(obstacles))
            elif key == _MQTT_KEY:
                payload = self.payload(t_s, obstacles)
        return BroadcastOutput(msgs, payload)

    def _checked_step(
        self, t_s: float, position_ned_m: ArrayLike, quaternion_wxyz: ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`step`'s arguments checked (:class:`BroadcastError` naming the first bad
        one): the position and attitude as float64 arrays."""
        if not math.isfinite(t_s) or t_s < 0.0:
            raise BroadcastError(f"t_s = {t_s!r}: must be finite and >= 0")
        if t_s < self._t_s:
            raise BroadcastError(f"time went back: {t_s} < {self._t_s}")
        p = _vector(position_ned_m, 3)
        if p is None:
            raise BroadcastError(f"position_ned_m: a finite 3-vector, got {position_ned_m!r}")
        q = _vector(quaternion_wxyz, 4)
        if q is None or not math.sqrt(sum(c * c for c in q.tolist())) > 1e-9:
            raise BroadcastError(
                f"quaternion_wxyz: a finite non-zero 4-vector, got {quaternion_wxyz!r}"
            )
        return p, q

    # -- the kinds (each callable on its own; none touches the schedule) ----------------------

    def obstacle_distance(
        self, t_s: float, obstacles: ObstacleSet, position_ned_m: FloatArray, q_wxyz: FloatArray
    ) -> Any:
        """OBSTACLE_DISTANCE of the horizontal scan at the vehicle's pose."""
        cfg = self.config.obstacle_distance
        first = 0.0
        if cfg.frame == "body_frd":
            w, x, y, z = (float(c) for c in q_wxyz)
            first = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        dist_m = sector_distances(
            obstacles.center_ned_m,
            obstacles.radius_m,
            obstacles.half_height_m,
            position_ned_m,
            first_bearing_rad=first,
            increment_rad=math.radians(SECTOR_WIDTH_DEG),
        )
        min_cm = round(cfg.min_range_m * 100.0)
        max_cm = round(cfg.max_range_m * 100.0)
        none = max_cm + 1 if cfg.no_obstacle == "max_plus_one" else UINT16_MAX
        seen = dist_m <= cfg.max_range_m
        # floored to the cm (never reports farther than the truth), with 1e-6 cm of slack
        # so that rounding noise does not take an exact 9.2 m down to 919 cm
        cm = np.floor(np.where(seen, dist_m, 0.0) * 100.0 + 1e-6)
        cm = np.clip(cm, max(min_cm, 1), max_cm)
        distances = np.where(seen, cm, none).astype(np.int64).tolist()
        frame = mav.MAV_FRAME_BODY_FRD if cfg.frame == "body_frd" else mav.MAV_FRAME_LOCAL_NED
        self.stats.obstacle_distance += 1
        return mav.MAVLink_obstacle_distance_message(
            round(t_s * 1e6),
            _SENSOR_TYPES[cfg.sensor_type],
            distances,
            int(SECTOR_WIDTH_DEG),
            min_cm,
            max_cm,
            SECTOR_WIDTH_DEG,
            0.0,
            frame,
        )

    def obstacle_distance_3d(
        self, t_s: float, obstacles: ObstacleSet, position_ned_m: FloatArray, q_wxyz: FloatArray
    ) -> list[Any]:
        """One OBSTACLE_DISTANCE_3D per obstacle (those in range, if so configured)."""
        cfg = self.config.obstacle_distance_3d
        if obstacles.count == 0:
            return []
        closest, dist = _closest_points(obstacles, position_ned_m)
        points = closest if cfg.point == "closest" else obstacles.center_ned_m
        if cfg.frame == "body_frd":
            rot = _rotation_body_to_ned(q_wxyz)
            points = (points - position_ned_m[None, :]) @ rot  # rows: R^T (point - p)
            frame = mav.MAV_FRAME_BODY_FRD
        else:
            frame = mav.MAV_FRAME_LOCAL_NED
        keep = dist <= cfg.max_range_m if cfg.in_range_only else np.ones(obstacles.count, bool)
        time_ms = round(t_s * 1000.0) & 0xFFFFFFFF
        sensor = _SENSOR_TYPES[cfg.sensor_type]
        out: list[Any] = []
        for oid, (x, y, z), k in zip(obstacles.ids, points.tolist(), keep.tolist(), strict=True):
            if not k:
                continue
            n = self.obstacle_id(oid)
            if n == UINT16_MAX:
                self.stats.ids_exhausted += 1
            out.append(
                mav.MAVLink_obstacle_distance_3d_message(
                    time_ms, sensor, frame, n, x, y, z, cfg.min_range_m, cfg.max_range_m
                )
            )
        self.stats.obstacle_distance_3d += len(out)
        return out

    def adsb_vehicles(self, obstacles: ObstacleSet) -> list[Any]:
        """ADSB_VEHICLE for each obstacle in the set that carries a transponder."""
        cfg = self.config.adsb
        if not self.transponder_ids:
            return []
        h = self.home
        emitter = _EMITTER_TYPES[cfg.emitter_type]
        out: list[Any] = []
        centres = obstacles.center_ned_m.tolist()
        vels = obstacles.velocity_ned_mps.tolist()
        for oid, (n, e, d), (vn, ve, vd) in zip(obstacles.ids, centres, vels, strict=True):
            if oid not in self.transponder_ids:
                continue
            lat, lon, alt = ned_to_global(
                n, e, d, h.latitude_deg, h.longitude_deg, h.altitude_amsl_m
            )
            hspeed = math.hypot(vn, ve)
            flags = _ADSB_ALWAYS
            heading_cdeg = 0
            if hspeed >= cfg.min_heading_speed_mps and hspeed > 0.0:
                flags |= mav.ADSB_FLAGS_VALID_HEADING
                heading_cdeg = round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0) % 36000
            if cfg.simulated:
                flags |= mav.ADSB_FLAGS_SIMULATED
            icao = self.icao_address(oid)
            out.append(
                mav.MAVLink_adsb_vehicle_message(
                    icao,
                    round(lat * 1e7),
                    round(lon * 1e7),
                    mav.ADSB_ALTITUDE_TYPE_GEOMETRIC,
                    round(alt * 1000.0),
                    heading_cdeg,
                    min(round(hspeed * 100.0), UINT16_MAX),
                    max(-32768, min(32767, round(-vd * 100.0))),
                    _callsign(oid, icao),
                    emitter,
                    0,  # tslc: the report is fresh
                    flags,
                    0,  # squawk: not simulated (and not flagged valid)
                )
            )
        self.stats.adsb_vehicle += len(out)
        return out

    def payload(self, t_s: float, obstacles: ObstacleSet) -> bytes | None:
        """The MQTT payload of the snapshot, or None (counted) if it cannot be encoded."""
        cfg = self.config.mqtt
        try:
            feed = ObstacleFeed.from_obstacle_set(
                obstacles, seq=self._seq, t_s=t_s, ttl_s=cfg.ttl_s, source=cfg.source
            )
            raw = encode_payload(feed)
        except PayloadError as exc:
            self.stats.payload_errors += 1
            self.last_error = exc
            return None
        self._seq += 1
        self.stats.payloads += 1
        return raw
