"""Telemetry stream requests, sans-IO: SET_MESSAGE_INTERVAL per message, and their watchdog.

Theory of operation
-------------------
ArduPilot sends nothing but HEARTBEAT until asked, and any autopilot may forget what it was
asked (a reboot): the companion asks for each message it reads, at its rate, with
SET_MESSAGE_INTERVAL, and asks again when a stream stops. :class:`TelemetryStreams` keeps one
:class:`Stream` per message; the engagement machine (:mod:`companion.link.engage`) owns it
and drives it with :meth:`~TelemetryStreams.request` (an autopilot found, or its link back),
:meth:`~TelemetryStreams.watchdog` (often) and :meth:`~TelemetryStreams.forget` (the link
lost). The requests are commands of kind INTERVAL, queued one per stream on the engagement's
:class:`~companion.link.commands.CommandClient` behind its own commands; what happened to them
goes back as a :class:`StreamNote` to ``on_note``. Nothing here reads a clock (``now_s`` is
passed in) or touches a socket.

Per stream::

    unanswered -- request() --> queued (one SET_MESSAGE_INTERVAL command)
    queued -- ACCEPTED --> acked
    queued -- no ACK at all --> queued again, telemetry_retry_s later (UNANSWERED note)
    queued -- UNSUPPORTED / DENIED / FAILED / ... --> refused, given up (REFUSED note)
    acked -- flowed, then silent too long --> queued (STOPPED note)
    any -- forget() --> unanswered

Rules this file keeps:

* Only what the autopilot has is asked for (:data:`TELEMETRY_NOT_FOR`), each message once,
  at the rate configured (:data:`DEFAULT_TELEMETRY_RATES_HZ` unless told otherwise).
* A request the autopilot ignores is retried every ``telemetry_retry_s``; one it refuses
  (UNSUPPORTED/DENIED/FAILED) is given up: :attr:`~TelemetryStreams.answered` (every stream
  acked or refused) does not wait for it.
* A stream that was flowing and stops (silent for ``telemetry_stale_periods`` periods, at
  least ``telemetry_stale_min_s``) is asked for again, at most once per
  ``telemetry_retry_s`` since it was last asked for. One that never flowed is left alone
  (ArduPilot's position before its EKF is ready). The watchdog judges silences of seconds:
  it looks at most every 0.1 s.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Final, Protocol

from companion.link.codec import dialect
from companion.link.commands import (
    Command,
    CommandClient,
    CommandKind,
    CommandOutcome,
    CommandResult,
)
from companion.link.vehicle import AutopilotKind

__all__ = [
    "DEFAULT_TELEMETRY_RATES_HZ",
    "TELEMETRY_NOT_FOR",
    "Stream",
    "StreamNote",
    "StreamNoteKind",
    "StreamSettings",
    "TelemetryStreams",
]

_WATCHDOG_PERIOD_S: Final = 0.1  # the telemetry watchdog looks at most this often, s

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


class StreamNoteKind(enum.Enum):
    UNANSWERED = "unanswered"  # no ACK: asked again telemetry_retry_s later
    REFUSED = "refused"  # the autopilot refused it: given up
    STOPPED = "stopped"  # it flowed, then stopped: asked again


@dataclass(frozen=True, slots=True)
class StreamNote:
    """What happened to the stream of message ``name`` at ``t_s``, in words (``text``)."""

    kind: StreamNoteKind
    name: str
    text: str
    t_s: float


@dataclass(slots=True)
class Stream:
    """One message asked for, and what became of the request."""

    name: str
    msg_id: int
    rate_hz: float
    acked: bool = False
    refused: bool = False
    requested_s: float = -math.inf  # when it was last queued
    queued: bool = False  # a request is queued or in flight


class StreamSettings(Protocol):
    """What the streams read (an :class:`~companion.link.engage.EngageConfig` is one)."""

    @property
    def telemetry_rates_hz(self) -> Mapping[str, float]: ...  # message name -> Hz
    @property
    def telemetry_retry_s(self) -> float: ...  # re-ask an unanswered or stopped stream, s
    @property
    def telemetry_stale_periods(self) -> float: ...  # a stream stopped after, periods
    @property
    def telemetry_stale_min_s(self) -> float: ...  # ... and at least, s


class TelemetryStreams:
    """The telemetry requests and their watchdog (module docstring). ``message_age_s(name,
    now_s)`` is how long ago the message was last received (inf: never)."""

    def __init__(
        self,
        settings: StreamSettings,
        *,
        commands: CommandClient,
        message_age_s: Callable[[str, float], float],
        on_note: Callable[[StreamNote], None] | None = None,
    ) -> None:
        self.settings = settings
        self._commands = commands
        self._message_age_s = message_age_s
        self._on_note = on_note
        self._streams: dict[str, Stream] = {}
        self._watchdog_s = -math.inf  # when the watchdog last looked

    @property
    def streams(self) -> Mapping[str, Stream]:
        """Message name -> its stream, for every message asked for so far."""
        return self._streams

    @property
    def answered(self) -> bool:
        """Every stream asked for is acked or refused."""
        return all(st.acked or st.refused for st in self._streams.values())

    def request(self, kind: AutopilotKind, now_s: float) -> None:
        """Ask for every configured message ``kind`` has (those not asked for already)."""
        skip = TELEMETRY_NOT_FOR.get(kind, frozenset())
        for name, rate in self.settings.telemetry_rates_hz.items():
            if name in skip:
                continue
            msg_id = int(getattr(dialect, "MAVLINK_MSG_ID_" + name))
            st = self._streams.get(name)
            if st is None:
                st = Stream(name, msg_id, rate)
                self._streams[name] = st
            self._queue(st, now_s)

    def forget(self) -> None:
        """The link was lost (and the command queue cleared): every stream unanswered."""
        for st in self._streams.values():
            st.acked = st.refused = st.queued = False

    def watchdog(self, now_s: float) -> None:
        """Ask again for every acked stream that has flowed and stopped (module docstring)."""
        if 0.0 <= now_s - self._watchdog_s < _WATCHDOG_PERIOD_S:
            return
        self._watchdog_s = now_s
        cfg = self.settings
        for st in self._streams.values():
            if not st.acked or st.queued:
                continue
            age = self._message_age_s(st.name, now_s)
            if math.isinf(age):
                continue  # never flowed (e.g. ArduPilot's position before its EKF is ready)
            limit = max(cfg.telemetry_stale_periods / st.rate_hz, cfg.telemetry_stale_min_s)
            if age > limit and now_s - st.requested_s > cfg.telemetry_retry_s:
                self._note(
                    StreamNoteKind.STOPPED,
                    st,
                    f"{st.name} stopped ({age:.1f} s): asking again",
                    now_s,
                )
                st.acked = False
                self._queue(st, now_s)

    def _queue(self, st: Stream, now_s: float, *, not_before_s: float = -math.inf) -> None:
        if st.queued:
            return
        st.queued = True
        st.requested_s = now_s

        def done(result: CommandResult) -> None:
            t = result.t_s
            st.queued = False
            if result.ok:
                st.acked = True
            elif result.outcome is CommandOutcome.NO_ACK:
                retry_s = self.settings.telemetry_retry_s
                text = f"{st.name}: {result.reason}; asking again in {retry_s:g} s"
                self._note(StreamNoteKind.UNANSWERED, st, text, t)
                self._queue(st, t, not_before_s=t + retry_s)
            else:
                st.refused = True
                text = f"{st.name} refused by the autopilot: {result.reason}"
                self._note(StreamNoteKind.REFUSED, st, text, t)

        interval_us = 1e6 / st.rate_hz
        self._commands.submit(
            Command(
                CommandKind.INTERVAL,
                (float(st.msg_id), interval_us, 0.0, 0.0, 0.0, 0.0, 0.0),
                subject=st.name,
                on_done=done,
                not_before_s=not_before_s,
            ),
            now_s,
        )

    def _note(self, kind: StreamNoteKind, st: Stream, text: str, now_s: float) -> None:
        if self._on_note is not None:
            self._on_note(StreamNote(kind, st.name, text, now_s))
