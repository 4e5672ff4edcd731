"""The SITL autopilot's shared machinery (sans-IO): links, telemetry, commands, navigation.

Theory of operation
-------------------
An :class:`Autopilot` is driven from outside by two calls and read by one:

* ``receive(link, msg)`` - a decoded MAVLink message arrived on link ``link`` (a small int
  naming an endpoint; the caller owns the transport);
* ``advance(t_s)`` - simulated time moves to ``t_s`` (boot = 0): the vehicle, its wind and
  the world's obstacles are integrated in ticks of ``tick_s``, the personality runs its
  mode logic and failsafes, and every message due on each link's schedule is queued;
* ``drain()`` - the queued messages as ``(link, msg)`` pairs in order, ready for the codec:
  a message for every link is expanded to each known link, and a STATUSTEXT goes only to
  links that have sent a GCS heartbeat (unless the personality says every link).

Nothing here reads a clock or touches a socket, so the same object runs in real time
behind UDP, as fast as possible, in lockstep, and inside unit tests with no I/O at all.

The personality (:mod:`sim_bridge.autopilot.px4`, :mod:`sim_bridge.autopilot.ardupilot`)
decides what a PX4 or an ArduPilot would do: its HEARTBEAT, mode numbers, command answers,
setpoint rules, failsafes and default telemetry. This module provides what both share:
per-link schedules (SET_MESSAGE_INTERVAL / REQUEST_MESSAGE), the parameter and (empty)
mission protocols, TIMESYNC and SYSTEM_TIME, the navigator that turns a mode into the
flight controller's target (hold, takeoff, land, return, setpoint), and the telemetry
messages built from the vehicle's true state.

Rules this file keeps: messages addressed to another system are ignored; STATUSTEXT goes
only to links that have sent a GCS heartbeat (as PX4 does; ArduPilot's personality sends it
to every link); every COMMAND_LONG is
answered (the personality decides how); the vehicle is integrated only in ``advance``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import Field
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.config import StrictModel
from companion.geo import ned_to_global
from sim_bridge.autopilot.params import ParamStore
from sim_bridge.autopilot.telemetry import Schedule
from sim_bridge.plant import NAN3, Plant, PlantState, TargetLocalNed, WindModel

__all__ = [
    "Autopilot",
    "HomeConfig",
    "NavMode",
    "Navigator",
    "Outgoing",
    "Personality",
    "SitlConfig",
]

MAV_RESULT_ACCEPTED: int = int(mav.MAV_RESULT_ACCEPTED)
MAV_RESULT_TEMPORARILY_REJECTED: int = int(mav.MAV_RESULT_TEMPORARILY_REJECTED)
MAV_RESULT_DENIED: int = int(mav.MAV_RESULT_DENIED)
MAV_RESULT_UNSUPPORTED: int = int(mav.MAV_RESULT_UNSUPPORTED)
MAV_RESULT_FAILED: int = int(mav.MAV_RESULT_FAILED)

GCS_TYPES = frozenset({mav.MAV_TYPE_GCS})


class HomeConfig(StrictModel):
    """Where the local origin (and home) is on the Earth."""

    latitude_deg: float = Field(47.397742, ge=-90, le=90, description="deg")
    longitude_deg: float = Field(8.545594, ge=-180, le=180, description="deg")
    altitude_amsl_m: float = Field(488.0, description="m above mean sea level")


class SitlConfig(StrictModel):
    system_id: int = Field(1, ge=1, le=255)
    component_id: int = Field(1, ge=1, le=255)
    tick_s: float = Field(0.01, gt=0, le=0.1, description="simulation tick, s")
    home: HomeConfig = HomeConfig()
    prearm_delay_s: float = Field(
        4.0, ge=0, description="pre-arm checks pass this long after boot, s"
    )


@dataclass(slots=True)
class Outgoing:
    """A message to send: ``link`` None means every link."""

    msg: Any
    link: int | None = None
    gcs_only: bool = False


class NavMode(enum.Enum):
    IDLE = "idle"  # on the ground, motors as armed/disarmed say
    HOLD = "hold"  # hold the position where the mode began
    TAKEOFF = "takeoff"  # climb vertically to the takeoff altitude, then hold
    LAND = "land"  # descend at land speed to touchdown
    RETURN = "return"  # climb to the return altitude, fly home, land
    SETPOINT = "setpoint"  # follow the external setpoint (OFFBOARD / GUIDED)
    BRAKE = "brake"  # stop and hold where it stops


@dataclass(slots=True)
class Navigator:
    """Turns the active navigation mode into the flight controller's target."""

    mode: NavMode = NavMode.IDLE
    hold_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    takeoff_down_m: float = -2.5
    return_down_m: float = -30.0
    land_speed_mps: float = 0.7
    return_speed_mps: float = 5.0
    setpoint: TargetLocalNed = field(default_factory=lambda: TargetLocalNed(hold=True))
    return_phase: int = 0  # 0 climb, 1 cruise, 2 land
    home_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # where RETURN goes
    mode_started_s: float = 0.0
    # the last hold/takeoff target and what it was made from: it is asked for every tick
    # and changes only with the mode (targets are values: nobody writes into them)
    _fixed_key: tuple[object, ...] | None = None
    _fixed: TargetLocalNed | None = None

    def enter(self, mode: NavMode, state: PlantState, t_s: float) -> None:
        self.mode = mode
        self.mode_started_s = t_s
        p = state.position_ned_m
        self.hold_ned_m = (float(p[0]), float(p[1]), float(p[2]))
        self.return_phase = 0

    def target(self, state: PlantState) -> TargetLocalNed:
        p = state.position_ned_m
        px, py, pz = float(p[0]), float(p[1]), float(p[2])
        m = self.mode
        if m is NavMode.SETPOINT:
            return self.setpoint
        if m in (NavMode.HOLD, NavMode.BRAKE, NavMode.IDLE):
            key: tuple[object, ...] = (NavMode.HOLD, self.hold_ned_m)
            if key != self._fixed_key or self._fixed is None:
                self._fixed_key = key
                self._fixed = TargetLocalNed(position_m=np.array(self.hold_ned_m))
            return self._fixed
        if m is NavMode.TAKEOFF:
            key = (NavMode.TAKEOFF, self.hold_ned_m, self.takeoff_down_m)
            if key != self._fixed_key or self._fixed is None:
                hx, hy, _ = self.hold_ned_m
                self._fixed_key = key
                self._fixed = TargetLocalNed(position_m=np.array((hx, hy, self.takeoff_down_m)))
            return self._fixed
        if m is NavMode.LAND:
            hx, hy, _ = self.hold_ned_m
            return TargetLocalNed(
                position_m=np.array((hx, hy, math.nan)),
                velocity_mps=np.array((math.nan, math.nan, self.land_speed_mps)),
            )
        # RETURN: climb (if lower than the return altitude), cruise home, land
        if self.return_phase == 0:
            hx, hy, _ = self.hold_ned_m
            if pz <= self.return_down_m + 0.5:
                self.return_phase = 1
            else:
                return TargetLocalNed(position_m=np.array((hx, hy, min(pz, self.return_down_m))))
        hx, hy, _ = self.home_ned_m
        if self.return_phase == 1:
            dx, dy = px - hx, py - hy
            d = math.hypot(dx, dy)
            if d < 1.0:
                self.return_phase = 2
            else:
                # a position target that runs toward home at the return speed
                step = min(d, self.return_speed_mps)
                tx, ty = px - dx / d * step, py - dy / d * step
                return TargetLocalNed(
                    position_m=np.array((tx, ty, min(pz, self.return_down_m))),
                )
        return TargetLocalNed(
            position_m=np.array((hx, hy, math.nan)),
            velocity_mps=np.array((math.nan, math.nan, self.land_speed_mps)),
        )


class Personality:
    """What makes a SITL behave like one autopilot. Subclasses override the hooks."""

    name = "base"
    autopilot_type = mav.MAV_AUTOPILOT_GENERIC
    # STATUSTEXT only to links that have sent a GCS heartbeat (PX4); False: every link
    # (ArduPilot sends to every active channel)
    statustext_gcs_only = True

    def __init__(self, ap: Autopilot) -> None:
        self.ap = ap

    def params(self) -> ParamStore:
        raise NotImplementedError

    def default_streams(self) -> dict[int, float]:
        """Message id -> default interval (s) on a new link."""
        raise NotImplementedError

    def heartbeat(self) -> Any:
        raise NotImplementedError

    def handle_command(self, link: int, msg: Any) -> None:
        """Answer a COMMAND_LONG (or COMMAND_INT): queue the COMMAND_ACK(s)."""
        raise NotImplementedError

    def handle_setpoint(self, link: int, msg: Any) -> None:
        raise NotImplementedError

    def update(self, t_s: float) -> None:
        """Mode logic and failsafes, once per tick, before the vehicle moves."""

    def position_target(self) -> Any | None:
        """POSITION_TARGET_LOCAL_NED to report, or None when not in a setpoint mode."""
        return None

    def telemetry_allowed(self, msg_id: int) -> bool:  # noqa: ARG002
        return True

    def handle_message(self, link: int, msg: Any) -> None:
        """Every message addressed to this system, before the core handles it.

        For what the core does not know (SET_MODE, REQUEST_DATA_STREAM) or only counts
        (a GCS heartbeat feeding a failsafe). The default ignores it.
        """

    def telemetry_builders(self) -> dict[int, Callable[[], Any | None]]:
        """Message id -> builder, added to (or replacing) the core's builders."""
        return {}


@dataclass(slots=True)
class LinkState:
    schedule: Schedule
    gcs: bool = False  # has sent a GCS heartbeat
    last_rx_s: float = -math.inf


class Autopilot:
    """The SITL vehicle: plant + wind + personality, driven by messages and time."""

    def __init__(
        self,
        config: SitlConfig,
        plant: Plant,
        wind: WindModel,
        personality: Callable[[Autopilot], Personality],
        *,
        world_step: Callable[[float], None] | None = None,
        extra_telemetry: Callable[[float], list[Outgoing]] | None = None,
    ) -> None:
        self.config = config
        self.plant = plant
        self.wind = wind
        self._t_us = 0  # simulated time as whole microseconds: no drift over long runs
        self.armed = False
        p0 = plant.state.position_ned_m
        # home is where the vehicle boots (on the ground below it when it boots airborne)
        self.nav = Navigator(home_ned_m=(float(p0[0]), float(p0[1]), 0.0))
        self._out: list[Outgoing] = []
        self.links: dict[int, LinkState] = {}
        self._world_step = world_step
        self._extra = extra_telemetry
        self.rx_counts: dict[str, int] = {}
        self._statustext_id = 0
        self.personality = personality(self)
        self.param_store = self.personality.params()
        self._builders: dict[int, Callable[[], Any | None]] = self._telemetry_builders()

    # ------------------------------------------------------------------ API
    @property
    def t_s(self) -> float:
        """Simulated seconds since boot."""
        return self._t_us * 1e-6

    @property
    def time_boot_ms(self) -> int:
        return self._t_us // 1000

    @property
    def state(self) -> PlantState:
        return self.plant.state

    def link(self, link: int) -> LinkState:
        ls = self.links.get(link)
        if ls is None:
            ls = LinkState(Schedule(dict(self.personality.default_streams())))
            self.links[link] = ls
        return ls

    def drain(self) -> list[tuple[int, Any]]:
        out, self._out = self._out, []
        pairs: list[tuple[int, Any]] = []
        for o in out:
            if o.link is not None:
                if not o.gcs_only or self.link(o.link).gcs:
                    pairs.append((o.link, o.msg))
                continue
            pairs.extend((lid, o.msg) for lid, ls in self.links.items() if ls.gcs or not o.gcs_only)
        return pairs

    def send(self, msg: Any, link: int | None = None) -> None:
        self._out.append(Outgoing(msg, link))

    def statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT to every link that has shown a GCS heartbeat (or to every link).

        Longer than the 50-character field, the text goes in chunks sharing a non-zero id
        (MAVLink's STATUSTEXT chunking, as PX4 sends it).
        """
        raw = text.encode()
        if len(raw) <= 50:
            chunks, msg_id = [raw], 0
        else:
            chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
            self._statustext_id = self._statustext_id % 65535 + 1
            msg_id = self._statustext_id
        for seq, chunk in enumerate(chunks):
            self._out.append(
                Outgoing(
                    mav.MAVLink_statustext_message(severity, chunk, msg_id, seq),
                    None,
                    self.personality.statustext_gcs_only,
                )
            )

    def ack(self, link: int, msg: Any, result: int, *, progress: int = 0) -> None:
        self.send(
            mav.MAVLink_command_ack_message(
                msg.command, result, progress, 0, msg.get_srcSystem(), msg.get_srcComponent()
            ),
            link,
        )

    def receive(self, link: int, msg: Any) -> None:
        ls = self.link(link)
        ls.last_rx_s = self.t_s
        name = msg.get_type()
        self.rx_counts[name] = self.rx_counts.get(name, 0) + 1
        target_sys = getattr(msg, "target_system", None)
        if target_sys not in (None, 0, self.config.system_id):
            return
        self.personality.handle_message(link, msg)
        if name == "HEARTBEAT":
            if msg.type in GCS_TYPES:
                ls.gcs = True
        elif name in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_component not in (0, self.config.component_id):
                return
            if not self._common_command(link, msg):
                self.personality.handle_command(link, msg)
        elif name == "SET_POSITION_TARGET_LOCAL_NED":
            self.personality.handle_setpoint(link, msg)
        elif name == "PARAM_REQUEST_LIST":
            for i in range(len(self.param_store)):
                self._param_value(link, self.param_store.name_at(i) or "")
        elif name == "PARAM_REQUEST_READ":
            pname = (
                self.param_store.name_at(msg.param_index)
                if msg.param_index >= 0
                else _param_id(msg.param_id)
            )
            if pname is not None and pname in self.param_store:
                self._param_value(link, pname)
        elif name == "PARAM_SET":
            pname = _param_id(msg.param_id)
            if pname in self.param_store:
                self.param_store.set_from_wire(pname, msg.param_value, msg.param_type)
                self._param_value(link, pname)  # the current value, changed or not
        elif name == "MISSION_REQUEST_LIST":
            self.send(
                mav.MAVLink_mission_count_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
                ),
                link,
            )
        elif name == "TIMESYNC":
            if msg.tc1 == 0:  # a request: answer with our time
                self.send(mav.MAVLink_timesync_message(int(self.t_s * 1e9), msg.ts1), link)
        elif name == "REQUEST_DATA_STREAM":
            self.request_data_stream(link, msg)

    def advance(self, t_s: float) -> None:
        """Integrate to ``t_s`` in ticks of ``tick_s`` (the last tick may be shorter)."""
        tick_us = max(1, round(self.config.tick_s * 1e6))
        target_us = round(t_s * 1e6)
        while self._t_us < target_us:
            self._tick(min(tick_us, target_us - self._t_us))

    # ------------------------------------------------------------- internals
    def _tick(self, dt_us: int) -> None:
        dt = dt_us * 1e-6
        self.personality.update(self.t_s)
        st = self.plant.state
        target = self.nav.target(st)
        motors = getattr(self.plant, "set_motors_enabled", None)
        if motors is not None:
            # on the ground the rotors idle until the target asks to leave it (an autopilot
            # runs no position control while landed: it would tip over in the wind)
            motors(self.armed and (not st.landed or _asks_to_climb(target, st)))
        self.plant.step(target, dt, self.wind)
        self._t_us += dt_us
        if self._world_step is not None:
            self._world_step(self.t_s)
        self._emit_due()

    def request_data_stream(self, link: int, msg: Any) -> None:
        """REQUEST_DATA_STREAM (ArduPilot's older stream API); ignored unless overridden."""

    def _emit_due(self) -> None:
        for link_id, ls in self.links.items():
            for msg_id in ls.schedule.due(self.t_s):
                if not self.personality.telemetry_allowed(msg_id):
                    continue
                build = self._builders.get(msg_id)
                if build is None:
                    continue
                m = build()
                if m is not None:
                    self._out.append(Outgoing(m, link_id))
        if self._extra is not None:
            self._out.extend(self._extra(self.t_s))

    def _common_command(self, link: int, msg: Any) -> bool:
        """Commands every personality answers alike. True if handled."""
        cmd = msg.command
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(msg.param1)
            if msg_id not in self._builders:
                self.ack(link, msg, MAV_RESULT_UNSUPPORTED)
                return True
            ok = self.link(link).schedule.set_interval_us(msg_id, msg.param2, self.t_s)
            self.ack(link, msg, MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED)
            return True
        if cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(msg.param1)
            build = self._builders.get(msg_id)
            if build is None:
                self.ack(link, msg, MAV_RESULT_UNSUPPORTED)
                return True
            self.ack(link, msg, MAV_RESULT_ACCEPTED)
            m = build()
            if m is not None:
                self.send(m, link)
            return True
        if cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.ack(link, msg, MAV_RESULT_ACCEPTED)
            self.send(self._builders[mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION](), link)
            return True
        return False

    def _param_value(self, link: int, name: str) -> None:
        value, ptype = self.param_store.wire(name)
        self.send(
            mav.MAVLink_param_value_message(
                name.encode(), value, ptype, len(self.param_store), self.param_store.index(name)
            ),
            link,
        )

    # --------------------------------------------------------------- telemetry
    def autopilot_version(self) -> Any:
        caps = (
            mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
            | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        )
        caps |= (
            mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            if self.param_store.encoding == "bytewise"
            else mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )
        return mav.MAVLink_autopilot_version_message(
            caps,
            self.flight_sw_version(),
            0,
            0,
            0,
            bytes(8),
            bytes(8),
            bytes(8),
            0,
            0,
            0x5349_4D00 + self.config.system_id,
            bytes(18),
        )

    def flight_sw_version(self) -> int:
        """The personality's firmware version word (MAVLink's major.minor.patch.type)."""
        version = getattr(self.personality, "flight_sw_version", None)
        return int(version()) if callable(version) else 0

    def global_position(self) -> tuple[float, float, float]:
        px, py, pz = self.state.position_ned_m.tolist()
        h = self.config.home
        return ned_to_global(
            float(px),
            float(py),
            float(pz),
            h.latitude_deg,
            h.longitude_deg,
            h.altitude_amsl_m,
        )

    def euler(self) -> tuple[float, float, float]:
        w, x, y, z = self.state.quaternion_wxyz.tolist()
        roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        return roll, pitch, yaw

    def _telemetry_builders(self) -> dict[int, Callable[[], Any | None]]:
        builders: dict[int, Callable[[], Any | None]] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self.personality.heartbeat,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mav.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self.home_position,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mav.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            mav.MAVLINK_MSG_ID_ALTITUDE: self._altitude,
            mav.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self.personality.position_target,
            mav.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
            mav.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            mav.MAVLINK_MSG_ID_WIND_COV: self._wind_cov,
            mav.MAVLINK_MSG_ID_WIND: self._wind,
            mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT: self._ekf_status,
            mav.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
        }
        builders.update(self.personality.telemetry_builders())
        return builders

    def battery(self) -> tuple[float, float, int]:
        """(voltage V, current A, remaining %): from the plant when it models a battery."""
        v = getattr(self.plant, "battery_voltage_v", None)
        i = getattr(self.plant, "battery_current_a", None)
        rem = getattr(self.plant, "battery_remaining", None)
        return (
            float(v) if v is not None else 16.2,
            float(i) if i is not None else (12.0 if self.armed else 0.3),
            int(rem * 100) if rem is not None else 95,
        )

    def _sys_status(self) -> Any:
        sensors = (
            mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
            | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_GPS
        )
        # a geofence that is not present reports healthy (not breached), as autopilots do
        health = sensors | mav.MAV_SYS_STATUS_GEOFENCE
        v, i, rem = self.battery()
        return mav.MAVLink_sys_status_message(
            sensors, sensors, health, 200, int(v * 1000), int(i * 100), rem, 0, 0, 0, 0, 0, 0
        )

    def _attitude(self) -> Any:
        r, p, y = self.euler()
        return mav.MAVLink_attitude_message(self.time_boot_ms, r, p, y, 0.0, 0.0, 0.0)

    def _attitude_quaternion(self) -> Any:
        w, x, y, z = self.state.quaternion_wxyz.tolist()  # floats: the state is float64
        return mav.MAVLink_attitude_quaternion_message(
            self.time_boot_ms, w, x, y, z, 0.0, 0.0, 0.0, [0.0, 0.0, 0.0, 0.0]
        )

    def local_position(self) -> Any:
        st = self.state
        px, py, pz = st.position_ned_m.tolist()
        vx, vy, vz = st.velocity_ned_mps.tolist()
        return mav.MAVLink_local_position_ned_message(
            self.time_boot_ms, float(px), float(py), float(pz), float(vx), float(vy), float(vz)
        )

    def _global_position_int(self) -> Any:
        lat, lon, alt = self.global_position()
        st = self.state
        v = st.velocity_ned_mps
        hdg = int((math.degrees(self.euler()[2]) % 360.0) * 100)
        return mav.MAVLink_global_position_int_message(
            self.time_boot_ms,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000),
            round(-float(st.position_ned_m[2]) * 1000),
            round(float(v[0]) * 100),
            round(float(v[1]) * 100),
            round(float(v[2]) * 100),
            hdg,
        )

    def home_position(self) -> Any:
        h = self.config.home
        hx, hy, hz = self.nav.home_ned_m
        lat, lon, alt = ned_to_global(
            hx, hy, hz, h.latitude_deg, h.longitude_deg, h.altitude_amsl_m
        )
        return mav.MAVLink_home_position_message(
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000),
            hx,
            hy,
            hz,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            int(self.t_s * 1e6),
        )

    def _extended_sys_state(self) -> Any:
        st = self.state
        if st.landed:
            landed = mav.MAV_LANDED_STATE_ON_GROUND
        elif self.nav.mode is NavMode.TAKEOFF:
            landed = mav.MAV_LANDED_STATE_TAKEOFF
        elif self.nav.mode is NavMode.LAND:
            landed = mav.MAV_LANDED_STATE_LANDING
        else:
            landed = mav.MAV_LANDED_STATE_IN_AIR
        return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, landed)

    def _vfr_hud(self) -> Any:
        st = self.state
        v = st.velocity_ned_mps
        air = v - st.wind_ned_mps
        _, _, yaw = self.euler()
        _, _, alt = self.global_position()
        return mav.MAVLink_vfr_hud_message(
            float(np.linalg.norm(air)),
            float(math.hypot(v[0], v[1])),
            int(math.degrees(yaw) % 360),
            50 if self.armed else 0,
            alt,
            -float(v[2]),
        )

    def _altitude(self) -> Any:
        _, _, amsl = self.global_position()
        rel = -float(self.state.position_ned_m[2])
        return mav.MAVLink_altitude_message(
            int(self.t_s * 1e6), amsl, amsl, rel, rel, math.nan, rel
        )

    def _gps_raw_int(self) -> Any:
        lat, lon, alt = self.global_position()
        v = self.state.velocity_ned_mps
        cog = int((math.degrees(math.atan2(v[1], v[0])) % 360) * 100)
        return mav.MAVLink_gps_raw_int_message(
            int(self.t_s * 1e6),
            mav.GPS_FIX_TYPE_3D_FIX,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000),
            80,
            120,
            round(float(math.hypot(v[0], v[1])) * 100),
            cog,
            14,
        )

    def _battery_status(self) -> Any:
        v, i, rem = self.battery()
        cells = [round(v * 1000 / 4)] * 4 + [65535] * 6
        return mav.MAVLink_battery_status_message(
            0,
            mav.MAV_BATTERY_FUNCTION_ALL,
            mav.MAV_BATTERY_TYPE_LIPO,
            2500,
            cells,
            int(i * 100),
            -1,
            -1,
            rem,
        )

    def _wind_cov(self) -> Any:
        w = self.state.wind_ned_mps
        return mav.MAVLink_wind_cov_message(
            int(self.t_s * 1e6),
            float(w[0]),
            float(w[1]),
            float(w[2]),
            0.0,
            0.0,
            -float(self.state.position_ned_m[2]),
            0.0,
            0.0,
        )

    def _wind(self) -> Any:
        # ArduPilot's WIND: direction the wind comes FROM (deg), speed, vertical speed
        w = self.state.wind_ned_mps
        speed = float(math.hypot(w[0], w[1]))
        direction = (math.degrees(math.atan2(-w[1], -w[0])) + 360.0) % 360.0
        return mav.MAVLink_wind_message(direction, speed, float(w[2]))

    def _ekf_status(self) -> Any:
        flags = (
            mav.EKF_ATTITUDE
            | mav.EKF_VELOCITY_HORIZ
            | mav.EKF_VELOCITY_VERT
            | mav.EKF_POS_HORIZ_REL
            | mav.EKF_POS_HORIZ_ABS
            | mav.EKF_POS_VERT_ABS
            | mav.EKF_PRED_POS_HORIZ_REL
            | mav.EKF_PRED_POS_HORIZ_ABS
        )
        return mav.MAVLink_ekf_status_report_message(flags, 0.02, 0.02, 0.02, 0.02, 0.0, 0.0)

    def _system_time(self) -> Any:
        return mav.MAVLink_system_time_message(0, self.time_boot_ms)

    @staticmethod
    def nan_target() -> TargetLocalNed:
        return TargetLocalNed(NAN3.copy(), NAN3.copy(), NAN3.copy())


def _asks_to_climb(target: TargetLocalNed, state: PlantState) -> bool:
    """Does ``target`` ask a landed vehicle to lift off (a higher position, or upward)?"""
    if target.hold:
        return False
    z = float(state.position_ned_m[2])
    pz, vz, az = (
        float(target.position_m[2]),
        float(target.velocity_mps[2]),
        float(target.accel_mps2[2]),
    )
    return (
        (not math.isnan(pz) and pz < z - 0.2)
        or (not math.isnan(vz) and vz < -0.1)
        or (not math.isnan(az) and az < -0.5)
    )


def _param_id(raw: bytes | str) -> str:
    s = raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)
    return s.split("\x00", 1)[0]
