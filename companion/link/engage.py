"""Offboard engagement, per autopilot, sans-IO: from first HEARTBEAT to OFFBOARD / GUIDED.

Theory of operation
-------------------
An :class:`Engagement` is driven by ``handle(msg, now_s)`` (every received message),
``tick(now_s)`` (often: each control tick) and a few API calls; it never reads a clock or
touches a socket. What it wants sent is queued as pymavlink message objects and taken with
:meth:`~Engagement.drain`. It owns a :class:`~companion.link.vehicle.VehicleTracker`
(``.vehicle``) that every received message also feeds.

States (:class:`EngageState`) and transitions::

    DISCOVERING -- autopilot HEARTBEAT --> CONFIGURING  (SET_MESSAGE_INTERVAL, one by one)
    CONFIGURING -- every request ACKed or refused --> WAITING_READY
    WAITING_READY -- vehicle.ready_for_offboard --> the autopilot's SEQUENCE, or
                                                    WAITING_PILOT (may not arm/take off)
    WAITING_PILOT -- pilot has armed and taken off (IN_AIR) --> the SEQUENCE's later steps
    SEQUENCE (PX4):       ARMING -> TAKEOFF -> STREAMING_PRE -> REQUESTING_MODE -> ENGAGED
    SEQUENCE (ArduPilot): REQUESTING_MODE -> ARMING -> TAKEOFF -> ENGAGED
        (a step whose goal already holds -- armed, airborne, in the mode -- is skipped)
    ENGAGED -- mode left OFFBOARD/GUIDED, disarmed, or link lost --> HELD
    HELD -- HEARTBEAT shows the companion's mode again, armed, IN_AIR --> ENGAGED
    HELD, FAILED -- resume() --> WAITING_READY (the sequence runs again, mode request included)
    any step -- DENIED / FAILED / UNSUPPORTED, retries spent, takeoff timeout --> FAILED
    any state but HELD/FAILED -- autopilot lost (silent for link_timeout_s) --> DISCOVERING

Rules this file keeps:

* The companion's HEARTBEAT goes out at ``heartbeat_rate_hz`` from the first tick
  (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID).
* Commands go one at a time (MAVLink's command protocol cannot tell two in-flight commands
  with the same id apart, and SET_MESSAGE_INTERVAL is sent once per message). Each waits
  ``command_timeout_s`` for a COMMAND_ACK with its command id, from the autopilot, addressed
  to us (or broadcast); no ACK: re-sent up to ``command_retries`` times with ``confirmation``
  incremented. TEMPORARILY_REJECTED: re-sent (confirmation 0, a new attempt) after a back-off
  that doubles from ``rejected_backoff_s`` to ``rejected_backoff_max_s``, at most
  ``rejected_retries`` times. IN_PROGRESS: keep waiting. DENIED, FAILED, UNSUPPORTED: the
  attempt ends with the result as reason.
* A mode change is judged by the HEARTBEAT, not the ACK: PX4 answers DO_SET_MODE twice (an
  immediate ACCEPTED from its MAVLink receiver, then the commander's real result), so an
  ACCEPTED only starts a wait (``mode_confirm_timeout_s``) for a HEARTBEAT in the mode; a
  later rejection ends it. A HEARTBEAT in the mode completes the step even if every ACK
  was lost.
* Telemetry is asked for with SET_MESSAGE_INTERVAL (ArduPilot sends nothing but HEARTBEAT
  until asked). A request the autopilot ignores is retried every ``telemetry_retry_s``; one it
  refuses (UNSUPPORTED/DENIED/FAILED) is given up with an event. A stream that was flowing and
  stops (silent for ``telemetry_stale_periods`` periods, at least ``telemetry_stale_min_s``)
  is asked for again, at most once per ``telemetry_retry_s``.
* Arming and takeoff: only with ``allow_arm`` / ``allow_takeoff``. The companion arms only to
  take off (a vehicle armed on the ground and left idle is a hazard, and autopilots disarm it),
  so a landed vehicle needs ``allow_takeoff`` and, when disarmed, ``allow_arm``; otherwise the
  machine waits in WAITING_PILOT for the pilot to arm and take off (to any height; then it
  goes on with the mode request). Its own takeoff is NAV_TAKEOFF to ``takeoff_altitude``
  (:meth:`set_takeoff_altitude`, e.g. the path's altitude) and ends when the vehicle is within
  ``takeoff_tolerance_m`` of it. PX4 takes off in AUTO.TAKEOFF before OFFBOARD; ArduPilot
  takes off inside GUIDED (its setpoints would abandon the takeoff: none are streamed then).
* Streaming (:meth:`should_stream`): PX4 needs setpoints *before* OFFBOARD (proof of life),
  so from STREAMING_PRE on; ArduPilot only when ENGAGED. Never in HELD or FAILED.
* Takeover: in ENGAGED (and while ArduPilot arms and takes off inside GUIDED) a HEARTBEAT
  out of the companion's mode, or disarmed, is the pilot's or a failsafe's: streaming stops at
  once, queued commands are dropped, and the machine holds. It never asks for the mode
  again by itself. Re-engagement means one of two things: the pilot (or GCS) switches the
  autopilot back to OFFBOARD/GUIDED -- the machine follows it, airborne and armed -- or the
  daemon calls :meth:`resume` (an operator's explicit request), which runs the sequence
  again. PX4 refuses a switch to OFFBOARD without fresh setpoints, so while HELD on PX4 the
  machine keeps BRAKE_HOLD setpoints flowing (:meth:`keepalive`, ``px4_keepalive_in_held``):
  PX4 ignores them outside OFFBOARD, and when the pilot switches back the vehicle brakes and
  holds until the next HEARTBEAT shows OFFBOARD and the planner's setpoints resume. With the
  keep-alive off, :meth:`resume` is the only way back on PX4.
* The daemon calls :meth:`setpoint` every control tick with the planner's setpoint; it
  returns the message queued (the setpoint, a BRAKE_HOLD in its place, or None).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from pydantic import Field, field_validator

from companion.config import StrictModel
from companion.link.codec import MavMessage, build_message, dialect, message_names
from companion.link.vehicle import AutopilotKind, VehicleTracker
from companion.planner.types import Setpoint, SetpointMode

__all__ = [
    "BRAKE_HOLD_TYPE_MASK",
    "DEFAULT_TELEMETRY_RATES_HZ",
    "MODE_REQUEST",
    "SEQUENCES",
    "STREAMING_STATES",
    "TELEMETRY_NOT_FOR",
    "TYPE_MASK_POSITION_IGNORE",
    "EngageConfig",
    "EngageEvent",
    "EngageState",
    "Engagement",
    "setpoint_message",
]

_D = dialect
_MSG_COMMAND_ACK = int(dialect.MAVLINK_MSG_ID_COMMAND_ACK)
MAV_RESULT_ACCEPTED: Final = int(_D.MAV_RESULT_ACCEPTED)
MAV_RESULT_TEMPORARILY_REJECTED: Final = int(_D.MAV_RESULT_TEMPORARILY_REJECTED)
MAV_RESULT_IN_PROGRESS: Final = int(_D.MAV_RESULT_IN_PROGRESS)
_RESULT_NAMES: Final = {int(k): str(e.name) for k, e in _D.enums["MAV_RESULT"].items()}

CMD_SET_MESSAGE_INTERVAL: Final = int(_D.MAV_CMD_SET_MESSAGE_INTERVAL)
CMD_DO_SET_MODE: Final = int(_D.MAV_CMD_DO_SET_MODE)
CMD_ARM_DISARM: Final = int(_D.MAV_CMD_COMPONENT_ARM_DISARM)
CMD_NAV_TAKEOFF: Final = int(_D.MAV_CMD_NAV_TAKEOFF)
_WATCHDOG_PERIOD_S: Final = 0.1  # the telemetry watchdog looks at most this often, s


class EngageState(enum.StrEnum):
    DISCOVERING = "discovering"  # no autopilot HEARTBEAT (yet, or any more)
    CONFIGURING = "configuring"  # asking for telemetry
    WAITING_READY = "waiting_ready"  # position, home (ArduPilot: EKF, GPS) not there yet
    WAITING_PILOT = "waiting_pilot"  # may not arm / take off: the pilot must fly it up
    ARMING = "arming"
    TAKEOFF = "takeoff"
    STREAMING_PRE = "streaming_pre"  # PX4: setpoints flowing before OFFBOARD (proof of life)
    REQUESTING_MODE = "requesting_mode"  # DO_SET_MODE OFFBOARD / GUIDED
    ENGAGED = "engaged"
    HELD = "held"  # taken over (pilot, GCS, failsafe): not commanding, waiting
    FAILED = "failed"  # a step failed for good: not commanding, waiting for resume()


_S = EngageState

#: The engagement steps per autopilot, in order (each skipped when its goal already holds).
SEQUENCES: Final[dict[AutopilotKind, tuple[EngageState, ...]]] = {
    AutopilotKind.PX4: (_S.ARMING, _S.TAKEOFF, _S.STREAMING_PRE, _S.REQUESTING_MODE),
    AutopilotKind.ARDUPILOT: (_S.REQUESTING_MODE, _S.ARMING, _S.TAKEOFF),
}

#: States in which the daemon streams setpoints, per autopilot.
STREAMING_STATES: Final[dict[AutopilotKind, frozenset[EngageState]]] = {
    AutopilotKind.PX4: frozenset({_S.STREAMING_PRE, _S.REQUESTING_MODE, _S.ENGAGED}),
    AutopilotKind.ARDUPILOT: frozenset({_S.ENGAGED}),
}

#: States in which leaving the companion's mode is a takeover, per autopilot.
_GUARDED_STATES: Final[dict[AutopilotKind, frozenset[EngageState]]] = {
    AutopilotKind.PX4: frozenset({_S.ENGAGED}),
    AutopilotKind.ARDUPILOT: frozenset({_S.ARMING, _S.TAKEOFF, _S.ENGAGED}),
}

#: DO_SET_MODE (param1 base mode, param2 custom main mode, param3 custom sub mode) per autopilot.
MODE_REQUEST: Final[dict[AutopilotKind, tuple[float, float, float]]] = {
    AutopilotKind.PX4: (float(_D.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 6.0, 0.0),  # OFFBOARD
    AutopilotKind.ARDUPILOT: (float(_D.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 4.0, 0.0),  # GUIDED
}

#: Requested telemetry an autopilot does not have (PX4 has no ardupilotmega WIND or
#: EKF_STATUS_REPORT; ArduPilot reports WIND, not WIND_COV).
TELEMETRY_NOT_FOR: Final[dict[AutopilotKind, frozenset[str]]] = {
    AutopilotKind.PX4: frozenset({"WIND", "EKF_STATUS_REPORT"}),
    AutopilotKind.ARDUPILOT: frozenset({"WIND_COV"}),
}

#: Message -> rate (Hz) asked for. Why these rates:
#: LOCAL_POSITION_NED 50: the planner's input; one per 50 Hz control tick, and the
#: lockstep clock (every setpoint answers one position). ATTITUDE 10: yaw for the state and
#: logs; the control loop does not close on it. GLOBAL_POSITION_INT 5: WGS84 obstacle feeds
#: and logs. EXTENDED_SYS_STATE 2: the landed state gates takeoff and engagement (a 0.5 s
#: lag is fine). GPS_RAW_INT 2, EKF_STATUS_REPORT 2: readiness (ArduPilot) and health.
#: HOME_POSITION 1: changes rarely; its age shows it is still known. WIND/WIND_COV 1,
#: SYS_STATUS 1, BATTERY_STATUS 1: slow, for the logs and battery checks. About 75 msg/s,
#: some 3 kB/s: fine on a 57600 baud radio (5.7 kB/s) as on UDP.
DEFAULT_TELEMETRY_RATES_HZ: Final[dict[str, float]] = {
    "LOCAL_POSITION_NED": 50.0,
    "ATTITUDE": 10.0,
    "HOME_POSITION": 1.0,
    "EXTENDED_SYS_STATE": 2.0,
    "GLOBAL_POSITION_INT": 5.0,
    "GPS_RAW_INT": 2.0,
    "EKF_STATUS_REPORT": 2.0,
    "WIND_COV": 1.0,
    "WIND": 1.0,
    "SYS_STATUS": 1.0,
    "BATTERY_STATUS": 1.0,
}


class EngageConfig(StrictModel):
    """How the companion engages (see the module docstring)."""

    allow_arm: bool = Field(False, description="may arm a disarmed vehicle to take off")
    allow_takeoff: bool = Field(False, description="may take off a landed vehicle")
    takeoff_altitude_m: float = Field(2.5, gt=0, le=120, description="m above home")
    takeoff_tolerance_m: float = Field(0.5, gt=0, le=5, description="takeoff reached within, m")
    takeoff_timeout_s: float = Field(45.0, gt=0, description="takeoff must end within, s")
    command_timeout_s: float = Field(1.0, gt=0, le=30, description="wait for a COMMAND_ACK, s")
    command_retries: int = Field(3, ge=0, le=20, description="re-sends without an ACK")
    rejected_retries: int = Field(5, ge=0, le=50, description="re-tries after TEMP_REJECTED")
    rejected_backoff_s: float = Field(1.0, gt=0, le=60, description="first back-off, s")
    rejected_backoff_max_s: float = Field(8.0, gt=0, le=300, description="largest back-off, s")
    mode_confirm_timeout_s: float = Field(
        3.0, gt=0, le=30, description="after an ACCEPTED, wait this long for the HEARTBEAT, s"
    )
    heartbeat_rate_hz: float = Field(1.0, ge=0.2, le=10, description="companion HEARTBEAT, Hz")
    telemetry_rates_hz: dict[str, float] = Field(
        default_factory=lambda: dict(DEFAULT_TELEMETRY_RATES_HZ),
        description="message name -> rate asked for, Hz",
    )
    telemetry_retry_s: float = Field(5.0, gt=0, description="re-ask an unanswered stream, s")
    telemetry_stale_periods: float = Field(5.0, ge=1, description="stream stopped after, periods")
    telemetry_stale_min_s: float = Field(2.0, gt=0, description="stream stopped after, s")
    link_timeout_s: float = Field(
        3.0, gt=0, description="autopilot lost after this long with nothing from it, s"
    )
    pre_stream_s: float = Field(1.0, ge=0, description="PX4: setpoints before OFFBOARD, s")
    px4_keepalive_in_held: bool = Field(
        True, description="PX4, HELD: keep BRAKE_HOLD setpoints flowing (proof of life only)"
    )

    @field_validator("telemetry_rates_hz")
    @classmethod
    def _check_rates(cls, v: dict[str, float]) -> dict[str, float]:
        known = message_names()
        for name, rate in v.items():
            if name not in known:
                raise ValueError(f"{name!r} is not a MAVLink message")
            if not 0 < rate <= 1000:
                raise ValueError(f"{name} = {rate!r} Hz: must be in (0, 1000]")
        return v


@dataclass(frozen=True, slots=True)
class EngageEvent:
    """One thing worth a log line: when (companion clock), in which state, what."""

    t_s: float
    state: EngageState
    text: str


# --------------------------------------------------------------------------- setpoints

_TM = "POSITION_TARGET_TYPEMASK_"
#: x, y, z ignored: the companion commands velocity + acceleration, never position.
TYPE_MASK_POSITION_IGNORE: Final = int(
    getattr(_D, _TM + "X_IGNORE") | getattr(_D, _TM + "Y_IGNORE") | getattr(_D, _TM + "Z_IGNORE")
)
_YAW_IGNORE: Final = int(getattr(_D, _TM + "YAW_IGNORE"))
_YAW_RATE_IGNORE: Final = int(getattr(_D, _TM + "YAW_RATE_IGNORE"))
#: Brake and hold: zero velocity and zero acceleration, position, yaw and yaw rate ignored
#: (0b1100_0000_0111 = 3079). ArduCopter reads exactly this (VelAccel with zero targets, no
#: yaw) as ModeGuided::init's "stop": brake to a standstill and hold there; PX4 runs its
#: velocity controller to zero with the heading held.
BRAKE_HOLD_TYPE_MASK: Final = TYPE_MASK_POSITION_IGNORE | _YAW_IGNORE | _YAW_RATE_IGNORE

_FRAME_LOCAL_NED: Final = int(_D.MAV_FRAME_LOCAL_NED)
_BRAKE: Final = SetpointMode.BRAKE_HOLD
#: Beyond these a value is garbage, not a command (ArduCopter refuses |v| > 1000 m/s).
_MAX_VELOCITY_MPS: Final = 1000.0
_MAX_ACCEL_MPS2: Final = 1000.0
_MAX_YAW_RATE_RPS: Final = 100.0


def _sane(values: tuple[float, ...], limit: float) -> bool:
    return all(math.isfinite(v) and abs(v) <= limit for v in values)


def setpoint_message(
    sp: Setpoint, time_boot_ms: int, target_system: int, target_component: int
) -> MavMessage:
    """SET_POSITION_TARGET_LOCAL_NED for ``sp``, valid for PX4 and ArduPilot alike.

    MAV_FRAME_LOCAL_NED, velocity + acceleration, position ignored. The type_mask keeps the
    velocity and acceleration groups whole (ArduPilot ignores a group when any of its bits is
    set; PX4 reads each axis): 1031 = position and yaw ignored (yaw rate commanded), 2055 =
    position and yaw rate ignored (yaw commanded), 3079 = both ignored; both commanded: 7.
    ``time_boot_ms`` is the vehicle time of the position ``sp`` was planned from (the lockstep
    handshake of sim-bridge; uint32, so it wraps). Every field is finite: a BRAKE_HOLD
    setpoint, or one with a non-finite or absurd velocity or acceleration, is sent as brake
    and hold (:data:`BRAKE_HOLD_TYPE_MASK`); a non-finite yaw or yaw rate is not commanded.
    """
    vel = tuple(float(v) for v in sp.velocity_ned_mps)
    acc = tuple(float(a) for a in sp.accel_ned_mps2)
    yaw, rate = float(sp.yaw_rad), float(sp.yaw_rate_rps)
    brake = (
        sp.mode is SetpointMode.BRAKE_HOLD
        or len(vel) != 3
        or len(acc) != 3
        or not _sane(vel, _MAX_VELOCITY_MPS)
        or not _sane(acc, _MAX_ACCEL_MPS2)
    )
    if brake:
        vel, acc = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        mask = BRAKE_HOLD_TYPE_MASK
        yaw = rate = 0.0
    else:
        mask = TYPE_MASK_POSITION_IGNORE
        if math.isfinite(yaw):
            yaw = math.remainder(yaw, math.tau)
        else:
            mask |= _YAW_IGNORE
            yaw = 0.0
        if not _sane((rate,), _MAX_YAW_RATE_RPS):
            mask |= _YAW_RATE_IGNORE
            rate = 0.0
    return build_message(
        "SET_POSITION_TARGET_LOCAL_NED",
        time_boot_ms=int(time_boot_ms) & 0xFFFF_FFFF,
        target_system=target_system,
        target_component=target_component,
        coordinate_frame=_FRAME_LOCAL_NED,
        type_mask=mask,
        x=0.0,
        y=0.0,
        z=0.0,
        vx=vel[0],
        vy=vel[1],
        vz=vel[2],
        afx=acc[0],
        afy=acc[1],
        afz=acc[2],
        yaw=yaw,
        yaw_rate=rate,
    )


# --------------------------------------------------------------------------- commands


@dataclass(slots=True)
class _Command:
    """One command in the queue or in flight."""

    purpose: str  # "arm", "takeoff", "mode", "interval LOCAL_POSITION_NED"
    command: int
    params: tuple[float, float, float, float, float, float, float]
    confirm: Callable[[], bool] | None = None  # after ACCEPTED, wait until this holds
    on_done: Callable[[bool, str, float], None] | None = None  # (ok, reason, now_s)
    not_before_s: float = -math.inf
    sends: int = 0  # transmissions of this attempt (confirmation = sends - 1)
    rejections: int = 0
    deadline_s: float = math.inf  # in flight: ACK (or confirmation) due by
    accepted: bool = False


@dataclass(slots=True)
class _Stream:
    name: str
    msg_id: int
    rate_hz: float
    acked: bool = False
    refused: bool = False
    requested_s: float = -math.inf
    queued: bool = False


@dataclass(slots=True)
class _Flags:
    """What the running sequence has achieved (reset when it starts)."""

    armed: bool = False
    took_off: bool = False
    mode: bool = False  # a HEARTBEAT has shown the companion's mode
    seen_armed: bool = False  # a HEARTBEAT has shown the vehicle armed
    takeoff_sent_s: float = math.nan  # NaN: the companion has not sent a takeoff


@dataclass(slots=True)
class _Streaming:
    first_s: float = math.nan  # first setpoint of the current run of setpoints
    last_s: float = -math.inf
    count: int = 0


class Engagement:
    """The engagement state machine (module docstring). One per autopilot link."""

    def __init__(
        self,
        config: EngageConfig | None = None,
        *,
        companion_system_id: int,
        companion_component_id: int,
    ) -> None:
        self.config = config or EngageConfig()
        self.vehicle = VehicleTracker(
            companion_system_id=companion_system_id,
            companion_component_id=companion_component_id,
        )
        self.system_id = companion_system_id
        self.component_id = companion_component_id
        self.state = EngageState.DISCOVERING
        self.reason = "waiting for an autopilot HEARTBEAT"
        self.events: list[EngageEvent] = []
        self.takeoff_altitude_m = self.config.takeoff_altitude_m
        self._out: list[MavMessage] = []
        self._next_heartbeat_s = -math.inf
        self._cmd: _Command | None = None
        self._queue: deque[_Command] = deque()
        self._streams: dict[str, _Stream] = {}
        self._watchdog_s = -math.inf  # when the telemetry watchdog last looked
        self._flags = _Flags()
        self._sp = _Streaming()
        self._link_ok = False
        self.commands_sent = 0

    # ------------------------------------------------------------------ queries
    @property
    def engaged(self) -> bool:
        return self.state is EngageState.ENGAGED

    def should_stream(self) -> bool:
        """Should the daemon send setpoints now? (PX4 from STREAMING_PRE on; ArduPilot ENGAGED)."""
        return self.state in STREAMING_STATES.get(self.vehicle.kind, frozenset())

    def drain(self) -> list[MavMessage]:
        """The messages to send, in order (built, not yet encoded)."""
        out, self._out = self._out, []
        return out

    def drain_events(self) -> list[EngageEvent]:
        out, self.events = self.events, []
        return out

    # ------------------------------------------------------------------ API
    def set_takeoff_altitude(self, altitude_m: float) -> None:
        """The altitude (m above home) of the companion's own takeoff: the path's."""
        if not (math.isfinite(altitude_m) and 0 < altitude_m <= 120):
            raise ValueError(f"takeoff altitude {altitude_m!r} m: must be in (0, 120]")
        self.takeoff_altitude_m = float(altitude_m)

    def resume(self, now_s: float) -> None:
        """Engage again after a takeover or a failure (an operator's explicit request)."""
        if self.state in (EngageState.HELD, EngageState.FAILED):
            self._goto(EngageState.WAITING_READY, now_s, "resume requested")
            self._step(now_s)

    def keepalive(self) -> bool:
        """PX4 in HELD: send BRAKE_HOLD setpoints instead of the planner's (proof of life).

        PX4 ignores setpoints outside OFFBOARD, but refuses a switch to OFFBOARD without them
        (and fails over to RTL when they stop in OFFBOARD): with these flowing, the pilot can
        hand the vehicle back by switching to OFFBOARD, and it brakes and holds until the
        companion has seen the switch and the planner's setpoints take over again.
        """
        v = self.vehicle
        return (
            self.state is EngageState.HELD
            and v.kind is AutopilotKind.PX4
            and self.config.px4_keepalive_in_held
            and self._link_ok
            and v.armed
        )

    def setpoint(self, sp: Setpoint, time_boot_ms: int, now_s: float) -> MavMessage | None:
        """Queue what goes out for ``sp`` this tick; the message, or None when nothing does.

        The daemon calls this every control tick. While :meth:`should_stream`, ``sp`` itself
        (see :func:`setpoint_message`); while :meth:`keepalive`, a BRAKE_HOLD in its place;
        otherwise nothing.
        """
        if not self.should_stream():
            if not self.keepalive():
                return None
            sp = Setpoint(sp.t_s, sp.velocity_ned_mps, sp.accel_ned_mps2, mode=_BRAKE)
        v = self.vehicle
        assert v.system_id is not None
        assert v.component_id is not None
        msg = setpoint_message(sp, time_boot_ms, v.system_id, v.component_id)
        self._out.append(msg)
        self.note_setpoint_sent(now_s)
        return msg

    def note_setpoint_sent(self, now_s: float) -> None:
        """Tell the machine a setpoint went out (for daemons that encode their own)."""
        sp = self._sp
        if now_s - sp.last_s > 0.5:  # a new run of setpoints (PX4 wants > 2 Hz)
            sp.first_s = now_s
        sp.last_s = now_s
        sp.count += 1

    # ------------------------------------------------------------------ input
    def handle(self, msg: MavMessage, now_s: float, *, step: bool = True) -> None:
        """Take in one received message. ``step`` False: the state logic waits for
        :meth:`step` (a caller taking in a datagram's messages steps once, after them)."""
        v = self.vehicle
        v.handle(msg, now_s)
        if msg.get_msgId() == _MSG_COMMAND_ACK and self._ack_for_us(msg):
            self._on_ack(msg, now_s)
        if step:
            self._step(now_s)

    def step(self, now_s: float) -> None:
        """The state logic on what has been taken in (no timers: that is :meth:`tick`)."""
        self._step(now_s)

    def tick(self, now_s: float) -> None:
        """Time passes: heartbeat, command timers, stream watchdog, state logic."""
        if now_s >= self._next_heartbeat_s:
            self._out.append(
                build_message(
                    "HEARTBEAT",
                    type=int(_D.MAV_TYPE_ONBOARD_CONTROLLER),
                    autopilot=int(_D.MAV_AUTOPILOT_INVALID),
                    base_mode=0,
                    custom_mode=0,
                    system_status=int(_D.MAV_STATE_ACTIVE),
                    mavlink_version=3,
                )
            )
            period = 1.0 / self.config.heartbeat_rate_hz
            nxt = self._next_heartbeat_s + period
            self._next_heartbeat_s = nxt if nxt > now_s else now_s + period
        self._step(now_s)
        self._command_timers(now_s)

    # ------------------------------------------------------------------ state logic
    def _goto(self, state: EngageState, now_s: float, text: str) -> None:
        self.state = state
        self.reason = text
        self.events.append(EngageEvent(now_s, state, text))

    def _event(self, now_s: float, text: str) -> None:
        self.reason = text
        self.events.append(EngageEvent(now_s, self.state, text))

    def _step(self, now_s: float) -> None:
        v = self.vehicle
        s = self.state
        link_fresh = v.link_age_s(now_s) <= self.config.link_timeout_s
        if s is EngageState.DISCOVERING:
            if v.known and link_fresh:
                if v.kind is AutopilotKind.UNKNOWN:
                    self.reason = "autopilot is neither PX4 nor ArduPilot: not engaging"
                    return
                self._goto(EngageState.CONFIGURING, now_s, f"{v.kind.value} autopilot found")
                self._link_ok = True
                self._request_telemetry(now_s)
            return
        if not link_fresh:
            if self._link_ok:
                self._link_lost(now_s)
            return
        if not self._link_ok:  # the link is back (HELD, FAILED): ask for telemetry again
            self._link_ok = True
            self._event(now_s, "autopilot link back")
            self._request_telemetry(now_s)
        self._telemetry_watchdog(now_s)
        if v.armed:
            self._flags.seen_armed = True
        cmd = self._cmd
        if cmd is not None and cmd.confirm is not None and cmd.sends > 0 and cmd.confirm():
            self._cmd = None  # confirmed (an ACK may have been lost: the HEARTBEAT decides)
            self._finish(cmd, ok=True, reason="confirmed", now_s=now_s)
        if (
            s in _GUARDED_STATES.get(v.kind, frozenset())
            and self._flags.mode
            and self._taken_over(now_s)
        ):
            return
        if s is EngageState.HELD:
            if v.in_companion_mode and v.armed and v.airborne:
                self._flags.mode = True
                self._goto(EngageState.ENGAGED, now_s, "re-engaged: back in the companion's mode")
            return
        if s is EngageState.CONFIGURING:
            if all(st.acked or st.refused for st in self._streams.values()):
                self._goto(EngageState.WAITING_READY, now_s, "telemetry configured")
            else:
                return
        if self.state is EngageState.WAITING_READY:
            reasons = v.not_ready_reasons(now_s)
            if reasons:
                self.reason = "not ready: " + ", ".join(reasons)
                return
            self._flags = _Flags()
            self._event(now_s, "vehicle ready")
            self._next_step(now_s)
            return
        if self.state is EngageState.WAITING_PILOT:
            if v.armed and v.airborne:
                self._event(now_s, "the pilot has armed and taken off")
                self._next_step(now_s)
            return
        if self.state in _STEP_STATES:
            self._run_step(now_s)

    def _link_lost(self, now_s: float) -> None:
        self._link_ok = False
        self._cmd = None
        self._queue.clear()
        for st in self._streams.values():
            st.acked = st.refused = st.queued = False
        lost = f"autopilot link lost (nothing from it for {self.config.link_timeout_s:g} s)"
        if self.state is EngageState.ENGAGED:
            self._goto(EngageState.HELD, now_s, f"{lost} while engaged")
        elif self.state in (EngageState.HELD, EngageState.FAILED):
            self._event(now_s, lost)
        else:
            self._goto(EngageState.DISCOVERING, now_s, lost)

    def _taken_over(self, now_s: float) -> bool:
        v = self.vehicle
        why = None
        if not v.in_companion_mode:
            mode = v.mode.custom_mode if v.mode is not None else None
            why = f"mode changed to {mode} by the pilot, a GCS or a failsafe"
        elif not v.armed and self._flags.seen_armed:
            why = "vehicle disarmed"
        if why is None:
            return False
        self._drop_commands()
        self._goto(EngageState.HELD, now_s, f"taken over: {why}; holding off")
        return True

    def _feasible(self) -> str | None:
        """None if the companion may fly the vehicle up itself, else why it waits."""
        v = self.vehicle
        if v.airborne and v.armed:
            return None
        if not self.config.allow_takeoff:
            return "allow_takeoff is off: waiting for the pilot to arm and take off"
        if not v.armed and not self.config.allow_arm:
            return "allow_arm is off: waiting for the pilot to arm and take off"
        return None

    def _goal_met(self, step: EngageState, now_s: float) -> bool:
        v, f = self.vehicle, self._flags
        if step is EngageState.ARMING:
            return v.armed or f.armed
        if step is EngageState.TAKEOFF:  # the pilot's, or ours once it is reached
            return f.took_off or (v.airborne and math.isnan(f.takeoff_sent_s))
        if step is EngageState.STREAMING_PRE:
            sp = self._sp
            return now_s - sp.last_s <= 0.5 and now_s - sp.first_s >= self.config.pre_stream_s
        if step is EngageState.REQUESTING_MODE:
            return f.mode or v.in_companion_mode
        return True

    def _next_step(self, now_s: float) -> None:
        """Enter the first step of the sequence whose goal does not hold (or ENGAGED)."""
        why = self._feasible()
        if why is not None:
            if self.state is not EngageState.WAITING_PILOT:
                self._goto(EngageState.WAITING_PILOT, now_s, why)
            return
        for step in SEQUENCES[self.vehicle.kind]:
            if not self._goal_met(step, now_s):
                if step is not self.state:
                    self._goto(step, now_s, _STEP_TEXT[step])
                    self._start_step(step, now_s)
                return
        if self.vehicle.in_companion_mode:
            self._flags.mode = True
        self._goto(EngageState.ENGAGED, now_s, "engaged")

    def _start_step(self, step: EngageState, now_s: float) -> None:
        v = self.vehicle
        kind = v.kind
        if step is EngageState.ARMING:
            self._push(
                _Command("arm", CMD_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0), on_done=self._arm_done),
                now_s,
            )
        elif step is EngageState.TAKEOFF:
            alt = self.takeoff_altitude_m
            if kind is AutopilotKind.PX4:  # param7 is AMSL; NaN: PX4's defaults
                amsl = v.home.altitude_amsl_m + alt if v.home is not None else math.nan
                nan = math.nan
                params = (nan, nan, nan, nan, nan, nan, amsl)
            else:  # ArduPilot: param7 m above home, param3 0 = navigate horizontally
                params = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt)
            self._flags.takeoff_sent_s = now_s
            self._push(
                _Command("takeoff", CMD_NAV_TAKEOFF, params, on_done=self._takeoff_done), now_s
            )
        elif step is EngageState.REQUESTING_MODE:
            p1, p2, p3 = MODE_REQUEST[kind]
            self._push(
                _Command(
                    "mode",
                    CMD_DO_SET_MODE,
                    (p1, p2, p3, 0.0, 0.0, 0.0, 0.0),
                    confirm=lambda: self.vehicle.in_companion_mode,
                    on_done=self._mode_done,
                ),
                now_s,
            )

    def _run_step(self, now_s: float) -> None:
        step = self.state
        if step is EngageState.TAKEOFF and not self._flags.took_off:
            if self._takeoff_reached() and self._cmd is None:
                self._flags.took_off = True
                self._event(now_s, f"takeoff reached {self.vehicle.relative_altitude_m():.1f} m")
            elif now_s - self._flags.takeoff_sent_s > self.config.takeoff_timeout_s:
                self._fail(now_s, f"takeoff did not reach {self.takeoff_altitude_m:.1f} m")
                return
        if self._goal_met(step, now_s):
            self._next_step(now_s)

    def _takeoff_reached(self) -> bool:
        alt = self.vehicle.relative_altitude_m()
        return alt is not None and alt >= self.takeoff_altitude_m - self.config.takeoff_tolerance_m

    # ------------------------------------------------------------------ step results
    def _arm_done(self, ok: bool, reason: str, now_s: float) -> None:
        if ok:
            self._flags.armed = True
            self._event(now_s, "armed")
        else:
            self._fail(now_s, f"arming failed: {reason}")

    def _takeoff_done(self, ok: bool, reason: str, now_s: float) -> None:
        if ok:
            self._event(now_s, f"takeoff to {self.takeoff_altitude_m:.1f} m accepted")
        else:
            self._fail(now_s, f"takeoff failed: {reason}")

    def _mode_done(self, ok: bool, reason: str, now_s: float) -> None:
        if ok:
            self._flags.mode = True
            self._event(now_s, "mode confirmed by HEARTBEAT")
        else:
            self._fail(now_s, f"mode request failed: {reason}")

    def _fail(self, now_s: float, why: str) -> None:
        self._drop_commands()
        self._goto(EngageState.FAILED, now_s, why)

    # ------------------------------------------------------------------ telemetry
    def _request_telemetry(self, now_s: float) -> None:
        skip = TELEMETRY_NOT_FOR.get(self.vehicle.kind, frozenset())
        for name, rate in self.config.telemetry_rates_hz.items():
            if name in skip:
                continue
            msg_id = int(getattr(_D, "MAVLINK_MSG_ID_" + name))
            st = self._streams.get(name)
            if st is None:
                st = _Stream(name, msg_id, rate)
                self._streams[name] = st
            self._queue_stream(st, now_s)

    def _queue_stream(self, st: _Stream, now_s: float, *, not_before_s: float = -math.inf) -> None:
        if st.queued:
            return
        st.queued = True
        st.requested_s = now_s

        def done(ok: bool, reason: str, t: float) -> None:
            st.queued = False
            if ok:
                st.acked = True
            elif reason.startswith("no ACK"):
                self._event(
                    t, f"{st.name}: {reason}; asking again in {self.config.telemetry_retry_s:g} s"
                )
                self._queue_stream(st, t, not_before_s=t + self.config.telemetry_retry_s)
            else:
                st.refused = True
                self._event(t, f"{st.name} refused by the autopilot: {reason}")

        interval_us = 1e6 / st.rate_hz
        self._queue.append(
            _Command(
                f"interval {st.name}",
                CMD_SET_MESSAGE_INTERVAL,
                (float(st.msg_id), interval_us, 0.0, 0.0, 0.0, 0.0, 0.0),
                on_done=done,
                not_before_s=not_before_s,
            )
        )
        self._command_timers(now_s)

    def _telemetry_watchdog(self, now_s: float) -> None:
        # it judges silences of seconds: looking at 10 Hz is enough (it ran per message)
        if 0.0 <= now_s - self._watchdog_s < _WATCHDOG_PERIOD_S:
            return
        self._watchdog_s = now_s
        cfg = self.config
        for st in self._streams.values():
            if not st.acked or st.queued:
                continue
            age = self.vehicle.message_age_s(st.name, now_s)
            if math.isinf(age):
                continue  # never flowed (e.g. ArduPilot's position before its EKF is ready)
            limit = max(cfg.telemetry_stale_periods / st.rate_hz, cfg.telemetry_stale_min_s)
            if age > limit and now_s - st.requested_s > cfg.telemetry_retry_s:
                self._event(now_s, f"{st.name} stopped ({age:.1f} s): asking again")
                st.acked = False
                self._queue_stream(st, now_s)

    # ------------------------------------------------------------------ command machinery
    def _push(self, cmd: _Command, now_s: float) -> None:
        """Queue an engagement command ahead of telemetry requests."""
        self._queue.appendleft(cmd)
        self._command_timers(now_s)

    def _drop_commands(self) -> None:
        """Forget every engagement command (telemetry requests stay queued)."""
        if self._cmd is not None and not self._cmd.purpose.startswith("interval"):
            self._cmd = None
        self._queue = deque(c for c in self._queue if c.purpose.startswith("interval"))

    def _transmit(self, cmd: _Command, now_s: float) -> None:
        v = self.vehicle
        assert v.system_id is not None
        assert v.component_id is not None
        self._out.append(
            build_message(
                "COMMAND_LONG",
                target_system=v.system_id,
                target_component=v.component_id,
                command=cmd.command,
                confirmation=min(cmd.sends, 255),
                param1=cmd.params[0],
                param2=cmd.params[1],
                param3=cmd.params[2],
                param4=cmd.params[3],
                param5=cmd.params[4],
                param6=cmd.params[5],
                param7=cmd.params[6],
            )
        )
        cmd.sends += 1
        cmd.deadline_s = now_s + self.config.command_timeout_s
        self.commands_sent += 1

    def _command_timers(self, now_s: float) -> None:
        cmd = self._cmd
        if cmd is not None and now_s >= cmd.deadline_s:
            if cmd.accepted:  # ACCEPTED but never confirmed: start over
                cmd.accepted = False
                self._event(now_s, f"{cmd.purpose}: ACCEPTED but not confirmed; re-sending")
            if cmd.sends > self.config.command_retries:
                self._cmd = None
                self._finish(cmd, ok=False, reason=f"no ACK after {cmd.sends} sends", now_s=now_s)
            else:
                self._transmit(cmd, now_s)
            return
        if cmd is None and self._queue:
            for i, c in enumerate(self._queue):
                if now_s >= c.not_before_s:
                    del self._queue[i]
                    self._cmd = c
                    self._transmit(c, now_s)
                    return

    def _ack_for_us(self, msg: MavMessage) -> bool:
        v = self.vehicle
        if (msg.get_srcSystem(), msg.get_srcComponent()) != (v.system_id, v.component_id):
            return False
        ts, tc = int(msg.target_system or 0), int(msg.target_component or 0)
        return ts in (0, self.system_id) and tc in (0, self.component_id)

    def _on_ack(self, msg: MavMessage, now_s: float) -> None:
        cmd = self._cmd
        if cmd is None or int(msg.command) != cmd.command or cmd.sends == 0:
            return
        result = int(msg.result)
        cfg = self.config
        if result == MAV_RESULT_ACCEPTED:
            if cmd.confirm is None or cmd.confirm():
                self._cmd = None
                self._finish(cmd, ok=True, reason="accepted", now_s=now_s)
            elif not cmd.accepted:
                cmd.accepted = True
                cmd.deadline_s = now_s + cfg.mode_confirm_timeout_s
            return
        if result == MAV_RESULT_IN_PROGRESS:
            cmd.deadline_s = now_s + cfg.command_timeout_s
            return
        name = _RESULT_NAMES.get(result, str(result))
        if result == MAV_RESULT_TEMPORARILY_REJECTED and cmd.rejections < cfg.rejected_retries:
            backoff = min(cfg.rejected_backoff_s * 2.0**cmd.rejections, cfg.rejected_backoff_max_s)
            cmd.rejections += 1
            cmd.sends = 0
            cmd.accepted = False
            cmd.not_before_s = now_s + backoff
            cmd.deadline_s = math.inf
            self._cmd = None
            self._queue.appendleft(cmd)
            self._event(now_s, f"{cmd.purpose}: {name}; retry {cmd.rejections} in {backoff:g} s")
            return
        self._cmd = None
        why = (
            name
            if result != MAV_RESULT_TEMPORARILY_REJECTED
            else f"{name} {cmd.rejections + 1} times"
        )
        self._finish(cmd, ok=False, reason=why, now_s=now_s)

    def _finish(self, cmd: _Command, *, ok: bool, reason: str, now_s: float) -> None:
        if cmd.on_done is not None:
            cmd.on_done(ok, reason, now_s)
        self._command_timers(now_s)


_STEP_STATES: Final = frozenset(
    {
        EngageState.ARMING,
        EngageState.TAKEOFF,
        EngageState.STREAMING_PRE,
        EngageState.REQUESTING_MODE,
    }
)
_STEP_TEXT: Final = {
    EngageState.ARMING: "arming",
    EngageState.TAKEOFF: "taking off",
    EngageState.STREAMING_PRE: "streaming setpoints before the mode request",
    EngageState.REQUESTING_MODE: "requesting the companion's mode",
}
