"""What the companion knows of its autopilot, from the messages it receives (pure, sans-IO).

Theory of operation
-------------------
A :class:`VehicleTracker` is fed every received message with ``handle(msg, now_s)``, where
``now_s`` is the companion's own clock (the caller's, never read here). It keeps the latest
value of each *part* of the vehicle's state (:class:`Part`) together with the time it was
received, so that every consumer can ask ``age_s(part, now_s)`` and declare a part stale by
its own rule.

Rules this file keeps:

* The autopilot is the first system whose HEARTBEAT comes from a flight controller: a
  vehicle ``type`` (not a GCS, an onboard controller, a gimbal, a camera, ...) and an
  ``autopilot`` other than MAV_AUTOPILOT_INVALID. The companion's own ids are never taken.
  From then on only messages from that system and component are read; anything else
  (a GCS, another vehicle, a camera) is ignored and counted in ``ignored``.
* Values are stored as received, in SI units and MAVLink ``LOCAL_NED``; ``time_boot_ms``
  is the vehicle's clock and is kept beside the position (the planner's ``t_s``).
* The mode is decoded per autopilot (:data:`COMPANION_MODES`): PX4's
  ``custom_mode = main << 16 | sub << 24`` (OFFBOARD is main 6); ArduCopter's mode number
  (GUIDED is 4).
* Readiness for offboard control is a table per autopilot (:data:`READINESS`): a fresh local
  position and a home position for PX4; for ArduPilot also EKF flags with absolute horizontal
  and vertical position (not in constant-position mode) and a 3D GPS fix.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, Final

import numpy as np

from companion.link.codec import MavMessage, dialect
from companion.planner.types import VehicleState

__all__ = [
    "COMPANION_MODES",
    "NOT_AUTOPILOT_TYPES",
    "READINESS",
    "AutopilotKind",
    "Battery",
    "Ekf",
    "GlobalPosition",
    "GpsFix",
    "Home",
    "LocalPosition",
    "ModeInfo",
    "Part",
    "ReadinessRule",
    "VehicleTracker",
    "Wind",
    "decode_mode",
]

_SAFETY_ARMED: Final = int(dialect.MAV_MODE_FLAG_SAFETY_ARMED)


class AutopilotKind(enum.Enum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"
    UNKNOWN = "unknown"


_KIND_BY_AUTOPILOT: Final[dict[int, AutopilotKind]] = {
    int(dialect.MAV_AUTOPILOT_PX4): AutopilotKind.PX4,
    int(dialect.MAV_AUTOPILOT_ARDUPILOTMEGA): AutopilotKind.ARDUPILOT,
}

#: HEARTBEAT types that are never the flight controller.
NOT_AUTOPILOT_TYPES: Final = frozenset(
    int(getattr(dialect, name))
    for name in (
        "MAV_TYPE_GCS",
        "MAV_TYPE_ONBOARD_CONTROLLER",
        "MAV_TYPE_GIMBAL",
        "MAV_TYPE_CAMERA",
        "MAV_TYPE_ADSB",
        "MAV_TYPE_ANTENNA_TRACKER",
        "MAV_TYPE_SERVO",
        "MAV_TYPE_ODID",
        "MAV_TYPE_BATTERY",
        "MAV_TYPE_CHARGING_STATION",
        "MAV_TYPE_FLARM",
        "MAV_TYPE_IMU",
        "MAV_TYPE_GPS",
        "MAV_TYPE_WINCH",
        "MAV_TYPE_GENERIC",
        "MAV_TYPE_LOG",
        "MAV_TYPE_OSD",
    )
    if hasattr(dialect, name)
)


class Part(enum.Enum):
    """One piece of the vehicle's state, with its own receive time."""

    HEARTBEAT = "heartbeat"
    LANDED_STATE = "landed_state"  # EXTENDED_SYS_STATE
    LOCAL_POSITION = "local_position"  # LOCAL_POSITION_NED
    ATTITUDE = "attitude"  # ATTITUDE
    HOME = "home"  # HOME_POSITION
    GLOBAL_POSITION = "global_position"  # GLOBAL_POSITION_INT
    GPS = "gps"  # GPS_RAW_INT
    EKF = "ekf"  # EKF_STATUS_REPORT (ArduPilot)
    WIND = "wind"  # WIND_COV or WIND
    BATTERY = "battery"  # SYS_STATUS or BATTERY_STATUS


@dataclass(frozen=True, slots=True)
class ModeInfo:
    """The decoded HEARTBEAT ``custom_mode``.

    PX4: ``main``/``sub`` are the main and sub mode; ArduPilot: ``main`` is the mode number
    and ``sub`` is 0.
    """

    custom_mode: int
    main: int
    sub: int


#: The mode the companion flies in, per autopilot: (main, sub or None for any).
COMPANION_MODES: Final[dict[AutopilotKind, tuple[int, int | None]]] = {
    AutopilotKind.PX4: (6, None),  # OFFBOARD: custom_mode 6 << 16
    AutopilotKind.ARDUPILOT: (4, None),  # GUIDED
}


def decode_mode(kind: AutopilotKind, custom_mode: int) -> ModeInfo:
    """Decode a HEARTBEAT ``custom_mode`` for ``kind``."""
    cm = int(custom_mode) & 0xFFFF_FFFF
    if kind is AutopilotKind.PX4:
        return ModeInfo(cm, (cm >> 16) & 0xFF, (cm >> 24) & 0xFF)
    return ModeInfo(cm, cm, 0)


@dataclass(frozen=True, slots=True)
class LocalPosition:
    time_boot_ms: int
    position_ned_m: tuple[float, float, float]
    velocity_ned_mps: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Home:
    latitude_deg: float
    longitude_deg: float
    altitude_amsl_m: float
    position_ned_m: tuple[float, float, float]  # the home's local x, y, z


@dataclass(frozen=True, slots=True)
class GlobalPosition:
    time_boot_ms: int
    latitude_deg: float
    longitude_deg: float
    altitude_amsl_m: float
    relative_altitude_m: float


@dataclass(frozen=True, slots=True)
class GpsFix:
    fix_type: int  # GPS_FIX_TYPE
    satellites: int  # 255: unknown


@dataclass(frozen=True, slots=True)
class Ekf:
    flags: int  # EKF_STATUS_FLAGS

    def has(self, mask: int) -> bool:
        return self.flags & mask == mask


@dataclass(frozen=True, slots=True)
class Wind:
    """The wind the autopilot estimates, as the velocity of the air in NED (m/s)."""

    velocity_ned_mps: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Battery:
    voltage_v: float  # NaN: unknown
    current_a: float  # NaN: unknown
    remaining_pct: int  # -1: unknown


@dataclass(frozen=True, slots=True)
class ReadinessRule:
    """What an autopilot needs before offboard control can begin."""

    parts: tuple[Part, ...]  # each fresher than the tracker's ``fresh_s`` (HOME: ever seen)
    ekf_flags: int = 0  # all of these in EKF_STATUS_REPORT
    ekf_forbidden: int = 0  # none of these
    min_gps_fix: int = 0  # GPS_FIX_TYPE at least this


_EKF_POS: Final = int(dialect.EKF_POS_HORIZ_ABS | dialect.EKF_POS_VERT_ABS)

#: Readiness per autopilot. Real ArduCopter SITL takes ~40 s of its own time for the EKF to
#: use the GPS; this SITL takes ``prearm_delay_s``.
READINESS: Final[dict[AutopilotKind, ReadinessRule]] = {
    AutopilotKind.PX4: ReadinessRule((Part.LOCAL_POSITION, Part.HOME)),
    AutopilotKind.ARDUPILOT: ReadinessRule(
        (Part.LOCAL_POSITION, Part.HOME, Part.EKF, Part.GPS),
        ekf_flags=_EKF_POS,
        ekf_forbidden=int(dialect.EKF_CONST_POS_MODE),
        min_gps_fix=int(dialect.GPS_FIX_TYPE_3D_FIX),
    ),
}

#: Parts that are facts once known (not a stream that goes stale for readiness).
_STICKY_PARTS: Final = frozenset({Part.HOME})


def _f(x: object) -> float:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan
    return v


class VehicleTracker:
    """The autopilot's latest state, part by part, with receive times (module docstring).

    ``fresh_s``: a part older than this is not fresh for :meth:`ready_for_offboard`.
    """

    def __init__(
        self,
        *,
        companion_system_id: int,
        companion_component_id: int,
        fresh_s: float = 1.0,
    ) -> None:
        if not 1 <= companion_system_id <= 255 or not 0 <= companion_component_id <= 255:
            raise ValueError(
                f"companion ids ({companion_system_id}, {companion_component_id}): "
                "system 1..255, component 0..255"
            )
        if not fresh_s > 0:
            raise ValueError(f"fresh_s = {fresh_s!r}: must be > 0")
        self.companion_system_id = companion_system_id
        self.companion_component_id = companion_component_id
        self.fresh_s = fresh_s
        self.system_id: int | None = None
        self.component_id: int | None = None
        self.kind = AutopilotKind.UNKNOWN
        self.vehicle_type: int | None = None
        self.armed = False
        self.mode: ModeInfo | None = None
        self.system_status: int | None = None
        self.landed_state: int | None = None  # MAV_LANDED_STATE
        self.local: LocalPosition | None = None
        self.attitude_rad: tuple[float, float, float] | None = None  # roll, pitch, yaw
        self.home: Home | None = None
        self.global_position: GlobalPosition | None = None
        self.gps: GpsFix | None = None
        self.ekf: Ekf | None = None
        self.wind: Wind | None = None
        self.battery: Battery | None = None
        self.heartbeats = 0
        self.ignored = 0
        self._rx: dict[Part, float] = {}
        self._rx_by_name: dict[str, float] = {}
        self._rx_any: float | None = None  # the last message of any kind from the autopilot

    # -------------------------------------------------------------- queries
    @property
    def known(self) -> bool:
        """Has an autopilot's HEARTBEAT been seen?"""
        return self.system_id is not None

    def age_s(self, part: Part, now_s: float) -> float:
        """Seconds since ``part`` was last received (inf: never)."""
        t = self._rx.get(part)
        return math.inf if t is None else now_s - t

    def message_age_s(self, name: str, now_s: float) -> float:
        """Seconds since a message of type ``name`` last came from the autopilot (inf: never)."""
        t = self._rx_by_name.get(name)
        return math.inf if t is None else now_s - t

    def link_age_s(self, now_s: float) -> float:
        """Seconds since anything (a HEARTBEAT or any other message) last came from the
        autopilot (inf: never). The link's liveness: after an outage the first message back
        proves the link is back, while the next HEARTBEAT may be up to a second away (a 2 s
        outage leaves a HEARTBEAT gap of about 3 s, the default link timeout)."""
        t = self._rx_any
        return math.inf if t is None else now_s - t

    def fresh(self, part: Part, now_s: float) -> bool:
        return self.age_s(part, now_s) <= self.fresh_s

    @property
    def in_companion_mode(self) -> bool:
        """Is the autopilot in the mode the companion flies in (OFFBOARD / GUIDED)?"""
        want = COMPANION_MODES.get(self.kind)
        if want is None or self.mode is None:
            return False
        main, sub = want
        return self.mode.main == main and (sub is None or self.mode.sub == sub)

    @property
    def airborne(self) -> bool:
        """In the air, as EXTENDED_SYS_STATE says (IN_AIR; TAKEOFF and LANDING are not)."""
        return self.landed_state == int(dialect.MAV_LANDED_STATE_IN_AIR)

    @property
    def on_ground(self) -> bool:
        return self.landed_state == int(dialect.MAV_LANDED_STATE_ON_GROUND)

    @property
    def yaw_rad(self) -> float:
        return self.attitude_rad[2] if self.attitude_rad is not None else 0.0

    def relative_altitude_m(self) -> float | None:
        """Height above home from the local position and the home's local z (m)."""
        if self.local is None or self.home is None:
            return None
        return self.home.position_ned_m[2] - self.local.position_ned_m[2]

    def to_vehicle_state(self, now_s: float) -> VehicleState | None:  # noqa: ARG002
        """The planner's input: the latest local position; None without one.

        ``t_s`` is the vehicle's ``time_boot_ms`` of that position (its clock, not ours);
        staleness is the caller's decision (:meth:`age_s` with ``Part.LOCAL_POSITION``).
        """
        lp = self.local
        if lp is None:
            return None
        return VehicleState(
            t_s=lp.time_boot_ms / 1000.0,
            position_ned_m=np.array(lp.position_ned_m, dtype=np.float64),
            velocity_ned_mps=np.array(lp.velocity_ned_mps, dtype=np.float64),
            yaw_rad=self.yaw_rad,
        )

    def ready_for_offboard(self, now_s: float) -> bool:
        """Does the autopilot have what offboard control needs (:data:`READINESS`)?"""
        return not self.not_ready_reasons(now_s)

    def not_ready_reasons(self, now_s: float) -> list[str]:
        """Why :meth:`ready_for_offboard` is false (empty when ready)."""
        rule = READINESS.get(self.kind)
        if rule is None:
            return [f"autopilot {self.kind.value} not supported"]
        out: list[str] = []
        for part in rule.parts:
            seen = part in self._rx
            if not seen:
                out.append(f"no {part.value}")
            elif part not in _STICKY_PARTS and not self.fresh(part, now_s):
                out.append(f"{part.value} stale ({self.age_s(part, now_s):.1f} s)")
        if rule.ekf_flags or rule.ekf_forbidden:
            ekf = self.ekf
            if ekf is not None and not ekf.has(rule.ekf_flags):
                out.append(f"EKF flags 0x{ekf.flags:x} lack position (0x{rule.ekf_flags:x})")
            if ekf is not None and ekf.flags & rule.ekf_forbidden:
                out.append("EKF in constant-position mode")
        if rule.min_gps_fix and self.gps is not None and self.gps.fix_type < rule.min_gps_fix:
            out.append(f"GPS fix {self.gps.fix_type} < {rule.min_gps_fix}")
        return out

    # -------------------------------------------------------------- input
    def handle(self, msg: MavMessage, now_s: float) -> None:
        """Take in one received message (any message; the irrelevant are ignored)."""
        name = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if name == "HEARTBEAT" and self.system_id is None:
            self._discover(msg, src)
        if self.system_id is None or src != (self.system_id, self.component_id):
            self.ignored += 1
            return
        self._rx_any = now_s
        handler = self._HANDLERS.get(name)
        if handler is None:
            return
        self._rx_by_name[name] = now_s
        part = handler(self, msg)
        if part is not None:
            self._rx[part] = now_s

    def _discover(self, msg: MavMessage, src: tuple[int, int]) -> None:
        if src == (self.companion_system_id, self.companion_component_id):
            return
        if int(msg.autopilot) == int(dialect.MAV_AUTOPILOT_INVALID):
            return
        if int(msg.type) in NOT_AUTOPILOT_TYPES:
            return
        self.system_id, self.component_id = src
        self.kind = _KIND_BY_AUTOPILOT.get(int(msg.autopilot), AutopilotKind.UNKNOWN)

    # -------------------------------------------------------------- per message
    def _heartbeat(self, msg: MavMessage) -> Part | None:
        if int(msg.autopilot) == int(dialect.MAV_AUTOPILOT_INVALID):
            return None  # another component's heartbeat with the autopilot's ids
        self.heartbeats += 1
        self.vehicle_type = int(msg.type)
        self.armed = bool(int(msg.base_mode) & _SAFETY_ARMED)
        self.mode = decode_mode(self.kind, int(msg.custom_mode))
        self.system_status = int(msg.system_status)
        return Part.HEARTBEAT

    def _extended_sys_state(self, msg: MavMessage) -> Part:
        self.landed_state = int(msg.landed_state)
        return Part.LANDED_STATE

    def _local_position(self, msg: MavMessage) -> Part | None:
        p = (_f(msg.x), _f(msg.y), _f(msg.z))
        v = (_f(msg.vx), _f(msg.vy), _f(msg.vz))
        if not all(math.isfinite(c) for c in (*p, *v)):
            return None  # a broken estimate is no position: the part goes stale
        self.local = LocalPosition(int(msg.time_boot_ms), p, v)
        return Part.LOCAL_POSITION

    def _attitude(self, msg: MavMessage) -> Part | None:
        a = (_f(msg.roll), _f(msg.pitch), _f(msg.yaw))
        if not all(math.isfinite(c) for c in a):
            return None
        self.attitude_rad = a
        return Part.ATTITUDE

    def _home_position(self, msg: MavMessage) -> Part:
        self.home = Home(
            int(msg.latitude) * 1e-7,
            int(msg.longitude) * 1e-7,
            int(msg.altitude) * 1e-3,
            (_f(msg.x), _f(msg.y), _f(msg.z)),
        )
        return Part.HOME

    def _global_position_int(self, msg: MavMessage) -> Part:
        self.global_position = GlobalPosition(
            int(msg.time_boot_ms),
            int(msg.lat) * 1e-7,
            int(msg.lon) * 1e-7,
            int(msg.alt) * 1e-3,
            int(msg.relative_alt) * 1e-3,
        )
        return Part.GLOBAL_POSITION

    def _gps_raw_int(self, msg: MavMessage) -> Part:
        self.gps = GpsFix(int(msg.fix_type), int(msg.satellites_visible))
        return Part.GPS

    def _ekf_status(self, msg: MavMessage) -> Part:
        self.ekf = Ekf(int(msg.flags))
        return Part.EKF

    def _wind_cov(self, msg: MavMessage) -> Part:
        self.wind = Wind((_f(msg.wind_x), _f(msg.wind_y), _f(msg.wind_z)))
        return Part.WIND

    def _wind(self, msg: MavMessage) -> Part:
        # ArduPilot's WIND: the direction the wind comes FROM (deg) and its speed
        d = math.radians(_f(msg.direction))
        s = _f(msg.speed)
        self.wind = Wind((-s * math.cos(d), -s * math.sin(d), _f(msg.speed_z)))
        return Part.WIND

    def _sys_status(self, msg: MavMessage) -> Part:
        mv, ca = int(msg.voltage_battery), int(msg.current_battery)
        self.battery = Battery(
            math.nan if mv == 0xFFFF else mv / 1000.0,
            math.nan if ca == -1 else ca / 100.0,
            int(msg.battery_remaining),
        )
        return Part.BATTERY

    def _battery_status(self, msg: MavMessage) -> Part:
        cells = [int(c) for c in msg.voltages if int(c) != 0xFFFF]
        ca = int(msg.current_battery)
        self.battery = Battery(
            sum(cells) / 1000.0 if cells else math.nan,
            math.nan if ca == -1 else ca / 100.0,
            int(msg.battery_remaining),
        )
        return Part.BATTERY

    #: Message name -> the method that reads it (returns the part it updated).
    _HANDLERS: ClassVar[dict[str, Callable[[VehicleTracker, MavMessage], Part | None]]] = {
        "HEARTBEAT": _heartbeat,
        "EXTENDED_SYS_STATE": _extended_sys_state,
        "LOCAL_POSITION_NED": _local_position,
        "ATTITUDE": _attitude,
        "HOME_POSITION": _home_position,
        "GLOBAL_POSITION_INT": _global_position_int,
        "GPS_RAW_INT": _gps_raw_int,
        "EKF_STATUS_REPORT": _ekf_status,
        "WIND_COV": _wind_cov,
        "WIND": _wind,
        "SYS_STATUS": _sys_status,
        "BATTERY_STATUS": _battery_status,
    }
