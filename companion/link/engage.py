"""Offboard engagement, per autopilot, sans-IO: from first HEARTBEAT to OFFBOARD / GUIDED.

Theory of operation
-------------------
An :class:`Engagement` is driven by ``handle(msg, now_s)`` (every received message),
``tick(now_s)`` (often: each control tick) and a few API calls; it never reads a clock or
touches a socket. What it wants sent is queued as pymavlink message objects and taken with
:meth:`~Engagement.drain`. It owns a :class:`~companion.link.vehicle.VehicleTracker`
(``.vehicle``) that every received message also feeds, a
:class:`~companion.link.commands.CommandClient` (``.commands``: COMMAND_LONG out, COMMAND_ACK
in) and the :class:`~companion.link.streams.TelemetryStreams` (``.streams``) that ask for
telemetry through it. What happens is recorded as typed :class:`EngageEvent` values (a
:class:`EngageEventKind` and the text of a log line), taken with :meth:`drain_events`.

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

The state logic is data: each state has its handler (a state -> bound method table), run
after the rules every state but DISCOVERING keeps first (link lost or back, the telemetry
watchdog, a pending confirmation, a takeover). Each step of a SEQUENCE has a goal (a table)
and may have a start (a table: the command it sends).

Rules this file keeps:

* The companion's HEARTBEAT goes out at ``heartbeat_rate_hz`` from the first tick
  (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID).
* Commands go one at a time through the command client (:mod:`companion.link.commands`:
  ACK matching, ``command_timeout_s``, re-sends, the TEMPORARILY_REJECTED back-off,
  IN_PROGRESS). The engagement's own commands (arm, takeoff, mode) go ahead of telemetry
  requests; a takeover or a failure drops them, never the telemetry requests; a lost link
  drops everything.
* A mode change is judged by the HEARTBEAT, not the ACK: PX4 answers DO_SET_MODE twice (an
  immediate ACCEPTED from its MAVLink receiver, then the commander's real result), so the
  mode request is a command whose confirmation is a HEARTBEAT in the mode: an ACCEPTED only
  starts a wait (``mode_confirm_timeout_s``) for it; a later rejection ends it. A HEARTBEAT
  in the mode completes the step even if every ACK was lost.
* Telemetry is asked for with SET_MESSAGE_INTERVAL (:mod:`companion.link.streams`: the
  retry every ``telemetry_retry_s``, the give-up on refusal, the stale-stream watchdog);
  CONFIGURING ends when every request is ACKed or refused.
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
  returns the message queued (the setpoint, a BRAKE_HOLD in its place, or None), encoded by
  :func:`~companion.link.setpoints.setpoint_message`.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from pydantic import Field, field_validator

from companion.config import StrictModel
from companion.link.codec import MavMessage, build_message, dialect, message_names
from companion.link.commands import (
    Command,
    CommandClient,
    CommandKind,
    CommandNote,
    CommandNoteKind,
    CommandResult,
)
from companion.link.setpoints import (
    BRAKE_HOLD_TYPE_MASK,
    TYPE_MASK_POSITION_IGNORE,
    setpoint_message,
)
from companion.link.streams import (
    DEFAULT_TELEMETRY_RATES_HZ,
    TELEMETRY_NOT_FOR,
    StreamNote,
    StreamNoteKind,
    TelemetryStreams,
)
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
    "EngageEventKind",
    "EngageState",
    "Engagement",
    "setpoint_message",
]

_D = dialect
_BRAKE: Final = SetpointMode.BRAKE_HOLD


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

#: The event text of entering each step.
_STEP_TEXT: Final = {
    _S.ARMING: "arming",
    _S.TAKEOFF: "taking off",
    _S.STREAMING_PRE: "streaming setpoints before the mode request",
    _S.REQUESTING_MODE: "requesting the companion's mode",
}

#: The engagement's own commands: dropped on a takeover or a failure (telemetry requests stay).
_ENGAGEMENT_COMMANDS: Final = frozenset({CommandKind.ARM, CommandKind.TAKEOFF, CommandKind.MODE})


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


class EngageEventKind(enum.StrEnum):
    """What an :class:`EngageEvent` reports."""

    AUTOPILOT_FOUND = "autopilot_found"  # -> CONFIGURING
    TELEMETRY_CONFIGURED = "telemetry_configured"  # -> WAITING_READY
    VEHICLE_READY = "vehicle_ready"
    WAITING_FOR_PILOT = "waiting_for_pilot"  # -> WAITING_PILOT
    PILOT_FLEW_UP = "pilot_flew_up"  # the pilot has armed and taken off
    STEP_STARTED = "step_started"  # -> a step of the SEQUENCE
    ARMED = "armed"
    TAKEOFF_ACCEPTED = "takeoff_accepted"
    TAKEOFF_REACHED = "takeoff_reached"
    MODE_CONFIRMED = "mode_confirmed"
    ENGAGED = "engaged"  # -> ENGAGED, through the SEQUENCE
    TAKEN_OVER = "taken_over"  # -> HELD
    RE_ENGAGED = "re_engaged"  # HELD -> ENGAGED, following the pilot
    RESUME_REQUESTED = "resume_requested"  # -> WAITING_READY
    FAILED = "failed"  # -> FAILED
    LINK_LOST = "link_lost"  # -> DISCOVERING, HELD, or noted in HELD / FAILED
    LINK_BACK = "link_back"
    COMMAND_UNCONFIRMED = "command_unconfirmed"  # ACCEPTED, not confirmed: re-sent
    COMMAND_BACKING_OFF = "command_backing_off"  # TEMPORARILY_REJECTED: retried later
    STREAM_UNANSWERED = "stream_unanswered"  # a telemetry request got no ACK: asked again
    STREAM_REFUSED = "stream_refused"  # a telemetry request refused: given up
    STREAM_STOPPED = "stream_stopped"  # a stream stopped: asked for again


_E = EngageEventKind
_FROM_COMMAND_NOTE: Final = {
    CommandNoteKind.UNCONFIRMED: _E.COMMAND_UNCONFIRMED,
    CommandNoteKind.BACKING_OFF: _E.COMMAND_BACKING_OFF,
}
_FROM_STREAM_NOTE: Final = {
    StreamNoteKind.UNANSWERED: _E.STREAM_UNANSWERED,
    StreamNoteKind.REFUSED: _E.STREAM_REFUSED,
    StreamNoteKind.STOPPED: _E.STREAM_STOPPED,
}


@dataclass(frozen=True, slots=True)
class EngageEvent:
    """One thing worth a log line: when (companion clock), in which state, what (``kind``),
    in words (``text``). ``str()`` gives the log line (without the kind, as it always has)."""

    t_s: float
    state: EngageState
    text: str
    kind: EngageEventKind

    def __str__(self) -> str:
        return f"EngageEvent(t_s={self.t_s!r}, state={self.state!r}, text={self.text!r})"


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
        cfg = config or EngageConfig()
        self._config = cfg
        self.vehicle = VehicleTracker(
            companion_system_id=companion_system_id,
            companion_component_id=companion_component_id,
        )
        self.system_id = companion_system_id
        self.component_id = companion_component_id
        self.state = EngageState.DISCOVERING
        self.reason = "waiting for an autopilot HEARTBEAT"
        self.events: list[EngageEvent] = []
        self.takeoff_altitude_m = cfg.takeoff_altitude_m
        self._out: list[MavMessage] = []
        self._next_heartbeat_s = -math.inf
        v = self.vehicle
        self.commands = CommandClient(
            cfg,
            system_id=companion_system_id,
            component_id=companion_component_id,
            peer=lambda: (v.system_id, v.component_id),
            send=self._send,
            on_note=self._command_note,
        )
        self.streams = TelemetryStreams(
            cfg,
            commands=self.commands,
            message_age_s=v.message_age_s,
            on_note=self._stream_note,
        )
        self._flags = _Flags()
        self._sp = _Streaming()
        self._link_ok = False
        #: The state logic: each state's handler, run by :meth:`step` (module docstring).
        self._handlers: dict[EngageState, Callable[[float], None]] = {
            _S.DISCOVERING: self._discovering,
            _S.CONFIGURING: self._configuring,
            _S.WAITING_READY: self._waiting_ready,
            _S.WAITING_PILOT: self._waiting_pilot,
            _S.ARMING: self._run_step,
            _S.TAKEOFF: self._taking_off,
            _S.STREAMING_PRE: self._run_step,
            _S.REQUESTING_MODE: self._run_step,
            _S.ENGAGED: self._nothing,  # the takeover guard is all there is to do
            _S.HELD: self._held,
            _S.FAILED: self._nothing,  # until resume()
        }
        #: Each step's goal: once it holds, the sequence goes on.
        self._goals: dict[EngageState, Callable[[float], bool]] = {
            _S.ARMING: self._armed,
            _S.TAKEOFF: self._took_off,
            _S.STREAMING_PRE: self._pre_streamed,
            _S.REQUESTING_MODE: self._in_mode,
        }
        #: What entering a step sends (STREAMING_PRE sends nothing: the daemon streams).
        self._starts: dict[EngageState, Callable[[float], None]] = {
            _S.ARMING: self._start_arming,
            _S.TAKEOFF: self._start_takeoff,
            _S.REQUESTING_MODE: self._start_mode_request,
        }

    # ------------------------------------------------------------------ queries
    @property
    def config(self) -> EngageConfig:
        return self._config

    @config.setter
    def config(self, config: EngageConfig) -> None:
        """A new configuration, read from now on (by the commands and streams too)."""
        self._config = config
        self.commands.settings = config
        self.streams.settings = config

    @property
    def commands_sent(self) -> int:
        """COMMAND_LONGs sent so far, re-sends included."""
        return self.commands.sent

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
            self._goto(EngageState.WAITING_READY, now_s, _E.RESUME_REQUESTED, "resume requested")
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
        self.vehicle.handle(msg, now_s)
        self.commands.handle(msg, now_s)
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
        self.commands.poll(now_s)

    # ------------------------------------------------------------------ output, events
    def _send(self, msg: MavMessage) -> None:
        self._out.append(msg)

    def _goto(self, state: EngageState, now_s: float, kind: EngageEventKind, text: str) -> None:
        self.state = state
        self.reason = text
        self.events.append(EngageEvent(now_s, state, text, kind))

    def _event(self, now_s: float, kind: EngageEventKind, text: str) -> None:
        self.reason = text
        self.events.append(EngageEvent(now_s, self.state, text, kind))

    def _command_note(self, note: CommandNote) -> None:
        self._event(note.t_s, _FROM_COMMAND_NOTE[note.kind], note.text)

    def _stream_note(self, note: StreamNote) -> None:
        self._event(note.t_s, _FROM_STREAM_NOTE[note.kind], note.text)

    # ------------------------------------------------------------------ state logic
    def _step(self, now_s: float) -> None:
        s = self.state
        if s is not EngageState.DISCOVERING and not self._linked(s, now_s):
            return
        # the current state's: a command timer in _linked may have failed the step
        self._handlers[self.state](now_s)

    def _linked(self, s: EngageState, now_s: float) -> bool:
        """The rules every state but DISCOVERING keeps before its own (``s``: the state the
        step began in). False: nothing more this step (link lost, or taken over)."""
        v = self.vehicle
        if not v.link_age_s(now_s) <= self.config.link_timeout_s:  # (a NaN age: lost)
            if self._link_ok:
                self._link_lost(now_s)
            return False
        if not self._link_ok:  # the link is back (HELD, FAILED): ask for telemetry again
            self._link_ok = True
            self._event(now_s, _E.LINK_BACK, "autopilot link back")
            self.streams.request(v.kind, now_s)
        self.streams.watchdog(now_s)
        if v.armed:
            self._flags.seen_armed = True
        # confirmed (an ACK may have been lost: the HEARTBEAT decides)
        self.commands.confirm(now_s)
        return not (
            s in _GUARDED_STATES.get(v.kind, frozenset())
            and self._flags.mode
            and self._taken_over(now_s)
        )

    def _nothing(self, now_s: float) -> None:
        pass

    def _discovering(self, now_s: float) -> None:
        v = self.vehicle
        if v.known and v.link_age_s(now_s) <= self.config.link_timeout_s:
            if v.kind is AutopilotKind.UNKNOWN:
                self.reason = "autopilot is neither PX4 nor ArduPilot: not engaging"
                return
            self._goto(
                EngageState.CONFIGURING,
                now_s,
                _E.AUTOPILOT_FOUND,
                f"{v.kind.value} autopilot found",
            )
            self._link_ok = True
            self.streams.request(v.kind, now_s)

    def _configuring(self, now_s: float) -> None:
        if self.streams.answered:
            self._goto(
                EngageState.WAITING_READY, now_s, _E.TELEMETRY_CONFIGURED, "telemetry configured"
            )
            self._waiting_ready(now_s)

    def _waiting_ready(self, now_s: float) -> None:
        reasons = self.vehicle.not_ready_reasons(now_s)
        if reasons:
            self.reason = "not ready: " + ", ".join(reasons)
            return
        self._flags = _Flags()
        self._event(now_s, _E.VEHICLE_READY, "vehicle ready")
        self._next_step(now_s)

    def _waiting_pilot(self, now_s: float) -> None:
        v = self.vehicle
        if v.armed and v.airborne:
            self._event(now_s, _E.PILOT_FLEW_UP, "the pilot has armed and taken off")
            self._next_step(now_s)

    def _held(self, now_s: float) -> None:
        v = self.vehicle
        if v.in_companion_mode and v.armed and v.airborne:
            self._flags.mode = True
            text = "re-engaged: back in the companion's mode"
            self._goto(EngageState.ENGAGED, now_s, _E.RE_ENGAGED, text)

    def _taking_off(self, now_s: float) -> None:
        """TAKEOFF: reached (the command done), or timed out; then as any step."""
        f = self._flags
        if not f.took_off:
            if self._takeoff_reached() and not self.commands.busy:
                f.took_off = True
                alt = self.vehicle.relative_altitude_m()
                self._event(now_s, _E.TAKEOFF_REACHED, f"takeoff reached {alt:.1f} m")
            elif now_s - f.takeoff_sent_s > self.config.takeoff_timeout_s:
                self._fail(now_s, f"takeoff did not reach {self.takeoff_altitude_m:.1f} m")
                return
        self._run_step(now_s)

    def _run_step(self, now_s: float) -> None:
        if self._goals[self.state](now_s):
            self._next_step(now_s)

    def _link_lost(self, now_s: float) -> None:
        self._link_ok = False
        self.commands.clear()
        self.streams.forget()
        lost = f"autopilot link lost (nothing from it for {self.config.link_timeout_s:g} s)"
        if self.state is EngageState.ENGAGED:
            self._goto(EngageState.HELD, now_s, _E.LINK_LOST, f"{lost} while engaged")
        elif self.state in (EngageState.HELD, EngageState.FAILED):
            self._event(now_s, _E.LINK_LOST, lost)
        else:
            self._goto(EngageState.DISCOVERING, now_s, _E.LINK_LOST, lost)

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
        self.commands.drop(_ENGAGEMENT_COMMANDS)
        self._goto(EngageState.HELD, now_s, _E.TAKEN_OVER, f"taken over: {why}; holding off")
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

    def _next_step(self, now_s: float) -> None:
        """Enter the first step of the sequence whose goal does not hold (or ENGAGED)."""
        why = self._feasible()
        if why is not None:
            if self.state is not EngageState.WAITING_PILOT:
                self._goto(EngageState.WAITING_PILOT, now_s, _E.WAITING_FOR_PILOT, why)
            return
        for step in SEQUENCES[self.vehicle.kind]:
            if not self._goals[step](now_s):
                if step is not self.state:
                    self._goto(step, now_s, _E.STEP_STARTED, _STEP_TEXT[step])
                    start = self._starts.get(step)
                    if start is not None:
                        start(now_s)
                return
        if self.vehicle.in_companion_mode:
            self._flags.mode = True
        self._goto(EngageState.ENGAGED, now_s, _E.ENGAGED, "engaged")

    # ------------------------------------------------------------------ step goals
    def _armed(self, now_s: float) -> bool:  # noqa: ARG002
        return self.vehicle.armed or self._flags.armed

    def _took_off(self, now_s: float) -> bool:  # noqa: ARG002
        """The pilot's takeoff, or ours once it is reached."""
        f = self._flags
        return f.took_off or (self.vehicle.airborne and math.isnan(f.takeoff_sent_s))

    def _pre_streamed(self, now_s: float) -> bool:
        sp = self._sp
        return now_s - sp.last_s <= 0.5 and now_s - sp.first_s >= self.config.pre_stream_s

    def _in_mode(self, now_s: float) -> bool:  # noqa: ARG002
        return self._flags.mode or self.vehicle.in_companion_mode

    def _takeoff_reached(self) -> bool:
        alt = self.vehicle.relative_altitude_m()
        return alt is not None and alt >= self.takeoff_altitude_m - self.config.takeoff_tolerance_m

    # ------------------------------------------------------------------ step starts
    def _start_arming(self, now_s: float) -> None:
        self.commands.submit(
            Command(CommandKind.ARM, (1.0, 0, 0, 0, 0, 0, 0), on_done=self._arm_done),
            now_s,
            ahead=True,
        )

    def _start_takeoff(self, now_s: float) -> None:
        v = self.vehicle
        alt = self.takeoff_altitude_m
        if v.kind is AutopilotKind.PX4:  # param7 is AMSL; NaN: PX4's defaults
            amsl = v.home.altitude_amsl_m + alt if v.home is not None else math.nan
            nan = math.nan
            params = (nan, nan, nan, nan, nan, nan, amsl)
        else:  # ArduPilot: param7 m above home, param3 0 = navigate horizontally
            params = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt)
        self._flags.takeoff_sent_s = now_s
        self.commands.submit(
            Command(CommandKind.TAKEOFF, params, on_done=self._takeoff_done), now_s, ahead=True
        )

    def _start_mode_request(self, now_s: float) -> None:
        p1, p2, p3 = MODE_REQUEST[self.vehicle.kind]
        self.commands.submit(
            Command(
                CommandKind.MODE,
                (p1, p2, p3, 0.0, 0.0, 0.0, 0.0),
                confirm=lambda: self.vehicle.in_companion_mode,
                on_done=self._mode_done,
            ),
            now_s,
            ahead=True,
        )

    # ------------------------------------------------------------------ step results
    def _arm_done(self, result: CommandResult) -> None:
        if result.ok:
            self._flags.armed = True
            self._event(result.t_s, _E.ARMED, "armed")
        else:
            self._fail(result.t_s, f"arming failed: {result.reason}")

    def _takeoff_done(self, result: CommandResult) -> None:
        if result.ok:
            text = f"takeoff to {self.takeoff_altitude_m:.1f} m accepted"
            self._event(result.t_s, _E.TAKEOFF_ACCEPTED, text)
        else:
            self._fail(result.t_s, f"takeoff failed: {result.reason}")

    def _mode_done(self, result: CommandResult) -> None:
        if result.ok:
            self._flags.mode = True
            self._event(result.t_s, _E.MODE_CONFIRMED, "mode confirmed by HEARTBEAT")
        else:
            self._fail(result.t_s, f"mode request failed: {result.reason}")

    def _fail(self, now_s: float, why: str) -> None:
        self.commands.drop(_ENGAGEMENT_COMMANDS)
        self._goto(EngageState.FAILED, now_s, _E.FAILED, why)
