"""MAVLink command client, sans-IO: COMMAND_LONG out, COMMAND_ACK in, one command at a time.

Theory of operation
-------------------
A :class:`CommandClient` belongs to the engagement machine (:mod:`companion.link.engage`),
which drives it: :meth:`~CommandClient.submit` queues a :class:`Command`,
:meth:`~CommandClient.handle` takes in every received message (it reads the COMMAND_ACKs),
:meth:`~CommandClient.poll` runs the timers and :meth:`~CommandClient.confirm` asks whether the
command in flight has been confirmed. It never reads a clock: every method takes its own
``now_s``, the clock commands are timed on. It never touches a socket: each COMMAND_LONG it
builds is handed at once, in order, to the ``send`` callable its owner gave it.

A command's :class:`CommandKind` says what it is for and fixes its MAVLink command id
(:data:`COMMAND_IDS`). How it ended goes back to its owner through the command's ``on_done``
callback as a :class:`CommandResult` (a :class:`CommandOutcome` and the reason as text); what
the client decided on the way (a re-send, a back-off) goes to ``on_note`` as a
:class:`CommandNote`.

Per command::

    queued -- its turn, not_before_s reached --> in flight (sent, confirmation 0)
    in flight -- no ACK by command_timeout_s --> re-sent (confirmation + 1), or
                                                 NO_ACK after command_retries re-sends
    in flight -- IN_PROGRESS --> in flight, the deadline moved on by command_timeout_s
    in flight -- ACCEPTED --> ACCEPTED; with a confirm: waiting for it (mode_confirm_timeout_s)
    waiting -- confirm() holds --> CONFIRMED (even if every ACK was lost)
    waiting -- deadline passed --> re-sent as after a lost ACK (the ACCEPTED forgotten)
    in flight or waiting -- TEMPORARILY_REJECTED --> queued first again, after a back-off
                                (a new attempt: confirmation 0), or REFUSED when too often
    in flight or waiting -- any other result --> REFUSED (DENIED, FAILED, UNSUPPORTED, ...)

Rules this file keeps:

* Commands go one at a time (MAVLink's command protocol cannot tell two in-flight commands
  with the same id apart, and SET_MESSAGE_INTERVAL is sent once per message). The next to go
  is the first in the queue whose ``not_before_s`` has come; ``submit(..., ahead=True)`` puts
  a command before the rest.
* An ACK counts only if it comes from the autopilot (``peer()``), is addressed to us (or
  broadcast), and carries the command id of the command in flight.
* No ACK: re-sent up to ``command_retries`` times with ``confirmation`` incremented.
  TEMPORARILY_REJECTED: re-sent (confirmation 0, a new attempt) after a back-off that doubles
  from ``rejected_backoff_s`` to ``rejected_backoff_max_s``, at most ``rejected_retries``
  times. IN_PROGRESS: keep waiting. DENIED, FAILED, UNSUPPORTED (any other result): the
  attempt ends with the result's name as reason.
* A command with a ``confirm`` is judged by it, not by the ACK: an ACCEPTED only starts a
  wait of ``mode_confirm_timeout_s`` for it to hold (a later rejection still ends the
  command), and it holding completes the command even if every ACK was lost.
* When a command ends, its ``on_done`` runs before the next command goes out, so that the
  owner may :meth:`~CommandClient.drop` what should not follow it.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Callable, Collection
from dataclasses import dataclass
from typing import Final, Protocol

from companion.link.codec import MavMessage, build_message, dialect

__all__ = [
    "COMMAND_IDS",
    "Command",
    "CommandClient",
    "CommandKind",
    "CommandNote",
    "CommandNoteKind",
    "CommandOutcome",
    "CommandParams",
    "CommandResult",
    "CommandSettings",
]

_D = dialect
_MSG_COMMAND_ACK: Final = int(_D.MAVLINK_MSG_ID_COMMAND_ACK)
_ACCEPTED: Final = int(_D.MAV_RESULT_ACCEPTED)
_TEMPORARILY_REJECTED: Final = int(_D.MAV_RESULT_TEMPORARILY_REJECTED)
_IN_PROGRESS: Final = int(_D.MAV_RESULT_IN_PROGRESS)
_RESULT_NAMES: Final = {int(k): str(e.name) for k, e in _D.enums["MAV_RESULT"].items()}

#: param1 .. param7 of a COMMAND_LONG.
CommandParams = tuple[float, float, float, float, float, float, float]


class CommandKind(enum.Enum):
    """What a command is for; it fixes the MAVLink command id (:data:`COMMAND_IDS`)."""

    INTERVAL = "interval"  # SET_MESSAGE_INTERVAL: one telemetry stream
    ARM = "arm"  # COMPONENT_ARM_DISARM
    TAKEOFF = "takeoff"  # NAV_TAKEOFF
    MODE = "mode"  # DO_SET_MODE


#: The MAV_CMD sent for each kind.
COMMAND_IDS: Final[dict[CommandKind, int]] = {
    CommandKind.INTERVAL: int(_D.MAV_CMD_SET_MESSAGE_INTERVAL),
    CommandKind.ARM: int(_D.MAV_CMD_COMPONENT_ARM_DISARM),
    CommandKind.TAKEOFF: int(_D.MAV_CMD_NAV_TAKEOFF),
    CommandKind.MODE: int(_D.MAV_CMD_DO_SET_MODE),
}


class CommandOutcome(enum.Enum):
    """How a command ended."""

    ACCEPTED = "accepted"  # COMMAND_ACK ACCEPTED (its confirm, if any, held already)
    CONFIRMED = "confirmed"  # its confirm held (its ACKs may all have been lost)
    NO_ACK = "no_ack"  # no ACK after command_retries re-sends
    REFUSED = "refused"  # DENIED, FAILED, UNSUPPORTED, ..., or TEMPORARILY_REJECTED too often


class CommandNoteKind(enum.Enum):
    """What the client decided about a command on the way."""

    UNCONFIRMED = "unconfirmed"  # ACCEPTED, not confirmed in time: re-sent
    BACKING_OFF = "backing_off"  # TEMPORARILY_REJECTED: a new attempt after a back-off


@dataclass(frozen=True, slots=True, eq=False)
class Command:
    """One command to send. ``subject`` tells apart commands of one kind (the message name of
    an INTERVAL); ``confirm``, if given, decides success after an ACCEPTED (module docstring);
    ``on_done`` is called once with the :class:`CommandResult`."""

    kind: CommandKind
    params: CommandParams
    subject: str = ""
    confirm: Callable[[], bool] | None = None
    on_done: Callable[[CommandResult], None] | None = None
    not_before_s: float = -math.inf  # not sent before this (command clock), s

    @property
    def command_id(self) -> int:
        return COMMAND_IDS[self.kind]

    @property
    def label(self) -> str:
        """For log lines: ``"arm"``, ``"mode"``, ``"interval LOCAL_POSITION_NED"``."""
        return f"{self.kind.value} {self.subject}" if self.subject else self.kind.value


@dataclass(frozen=True, slots=True)
class CommandResult:
    """How ``command`` ended, at ``t_s``; ``reason`` says it in words."""

    command: Command
    outcome: CommandOutcome
    reason: str  # "accepted", "confirmed", "no ACK after 4 sends", "MAV_RESULT_DENIED", ...
    t_s: float
    mav_result: int | None = None  # the MAV_RESULT that ended it (None: none did)

    @property
    def ok(self) -> bool:
        return self.outcome in (CommandOutcome.ACCEPTED, CommandOutcome.CONFIRMED)


@dataclass(frozen=True, slots=True)
class CommandNote:
    """A decision of the client about ``command`` at ``t_s``, in words (``text``)."""

    kind: CommandNoteKind
    command: Command
    text: str
    t_s: float


class CommandSettings(Protocol):
    """The timing the client reads (an :class:`~companion.link.engage.EngageConfig` is one)."""

    @property
    def command_timeout_s(self) -> float: ...  # wait for a COMMAND_ACK, s
    @property
    def command_retries(self) -> int: ...  # re-sends without an ACK
    @property
    def rejected_retries(self) -> int: ...  # new attempts after TEMPORARILY_REJECTED
    @property
    def rejected_backoff_s(self) -> float: ...  # the first back-off, s
    @property
    def rejected_backoff_max_s(self) -> float: ...  # the largest back-off, s
    @property
    def mode_confirm_timeout_s(self) -> float: ...  # after an ACCEPTED, wait for confirm, s


@dataclass(slots=True, eq=False)
class _Pending:
    """A command in the queue or in flight, with the client's bookkeeping."""

    command: Command
    not_before_s: float
    sends: int = 0  # transmissions of this attempt (confirmation = sends - 1)
    rejections: int = 0  # TEMPORARILY_REJECTED answers so far
    deadline_s: float = math.inf  # in flight: ACK (or confirmation) due by
    accepted: bool = False  # ACCEPTED, waiting for confirm


class CommandClient:
    """The command client (module docstring). ``peer()`` gives the autopilot's (system,
    component) ids (None until known; nothing may be sent before); ``send`` takes each
    COMMAND_LONG built; ``on_note`` each :class:`CommandNote`."""

    def __init__(
        self,
        settings: CommandSettings,
        *,
        system_id: int,
        component_id: int,
        peer: Callable[[], tuple[int | None, int | None]],
        send: Callable[[MavMessage], None],
        on_note: Callable[[CommandNote], None] | None = None,
    ) -> None:
        self.settings = settings
        self.system_id = system_id
        self.component_id = component_id
        self._peer = peer
        self._send = send
        self._on_note = on_note
        self._current: _Pending | None = None
        self._queue: deque[_Pending] = deque()
        self.sent = 0  # COMMAND_LONGs built, re-sends included

    # ------------------------------------------------------------------ queries
    @property
    def busy(self) -> bool:
        """A command is in flight."""
        return self._current is not None

    @property
    def in_flight(self) -> Command | None:
        return self._current.command if self._current is not None else None

    def queued(self) -> list[Command]:
        """The commands waiting, in queue order (the one in flight not among them)."""
        return [p.command for p in self._queue]

    # ------------------------------------------------------------------ API
    def submit(self, command: Command, now_s: float, *, ahead: bool = False) -> None:
        """Queue ``command`` (first if ``ahead``) and send the next one if none is in flight."""
        pending = _Pending(command, command.not_before_s)
        if ahead:
            self._queue.appendleft(pending)
        else:
            self._queue.append(pending)
        self.poll(now_s)

    def drop(self, kinds: Collection[CommandKind]) -> None:
        """Forget every command of these kinds, in flight or queued (no ``on_done`` call)."""
        cur = self._current
        if cur is not None and cur.command.kind in kinds:
            self._current = None
        self._queue = deque(p for p in self._queue if p.command.kind not in kinds)

    def clear(self) -> None:
        """Forget every command (no ``on_done`` call): the link is gone."""
        self._current = None
        self._queue.clear()

    def handle(self, msg: MavMessage, now_s: float) -> None:
        """Take in one received message (anything but a COMMAND_ACK for us is ignored)."""
        if msg.get_msgId() == _MSG_COMMAND_ACK and self._for_us(msg):
            self._on_ack(msg, now_s)

    def confirm(self, now_s: float) -> None:
        """End the command in flight as CONFIRMED if its ``confirm`` holds (an ACK may have
        been lost: the confirmation decides)."""
        cur = self._current
        if cur is None or cur.sends == 0:
            return
        confirm = cur.command.confirm
        if confirm is not None and confirm():
            self._current = None
            self._finish(cur, CommandOutcome.CONFIRMED, "confirmed", now_s)

    def poll(self, now_s: float) -> None:
        """Time passes: re-send or give up the command in flight, or send the next one."""
        cur = self._current
        if cur is not None and now_s >= cur.deadline_s:
            if cur.accepted:  # ACCEPTED but never confirmed: start over
                cur.accepted = False
                self._note(
                    CommandNoteKind.UNCONFIRMED,
                    cur,
                    f"{cur.command.label}: ACCEPTED but not confirmed; re-sending",
                    now_s,
                )
            if cur.sends > self.settings.command_retries:
                self._current = None
                self._finish(cur, CommandOutcome.NO_ACK, f"no ACK after {cur.sends} sends", now_s)
            else:
                self._transmit(cur, now_s)
            return
        if cur is None and self._queue:
            for i, pending in enumerate(self._queue):
                if now_s >= pending.not_before_s:
                    del self._queue[i]
                    self._current = pending
                    self._transmit(pending, now_s)
                    return

    # ------------------------------------------------------------------ machinery
    def _transmit(self, pending: _Pending, now_s: float) -> None:
        target_system, target_component = self._peer()
        assert target_system is not None
        assert target_component is not None
        p = pending.command.params
        self._send(
            build_message(
                "COMMAND_LONG",
                target_system=target_system,
                target_component=target_component,
                command=pending.command.command_id,
                confirmation=min(pending.sends, 255),
                param1=p[0],
                param2=p[1],
                param3=p[2],
                param4=p[3],
                param5=p[4],
                param6=p[5],
                param7=p[6],
            )
        )
        pending.sends += 1
        pending.deadline_s = now_s + self.settings.command_timeout_s
        self.sent += 1

    def _for_us(self, msg: MavMessage) -> bool:
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self._peer():
            return False
        ts, tc = int(msg.target_system or 0), int(msg.target_component or 0)
        return ts in (0, self.system_id) and tc in (0, self.component_id)

    def _on_ack(self, msg: MavMessage, now_s: float) -> None:
        cur = self._current
        if cur is None or int(msg.command) != cur.command.command_id or cur.sends == 0:
            return
        result = int(msg.result)
        cfg = self.settings
        if result == _ACCEPTED:
            confirm = cur.command.confirm
            if confirm is None or confirm():
                self._current = None
                self._finish(cur, CommandOutcome.ACCEPTED, "accepted", now_s, result)
            elif not cur.accepted:
                cur.accepted = True
                cur.deadline_s = now_s + cfg.mode_confirm_timeout_s
            return
        if result == _IN_PROGRESS:
            cur.deadline_s = now_s + cfg.command_timeout_s
            return
        name = _RESULT_NAMES.get(result, str(result))
        if result == _TEMPORARILY_REJECTED and cur.rejections < cfg.rejected_retries:
            backoff = min(cfg.rejected_backoff_s * 2.0**cur.rejections, cfg.rejected_backoff_max_s)
            cur.rejections += 1
            cur.sends = 0
            cur.accepted = False
            cur.not_before_s = now_s + backoff
            cur.deadline_s = math.inf
            self._current = None
            self._queue.appendleft(cur)
            self._note(
                CommandNoteKind.BACKING_OFF,
                cur,
                f"{cur.command.label}: {name}; retry {cur.rejections} in {backoff:g} s",
                now_s,
            )
            return  # the next command waits for the next poll
        self._current = None
        why = name if result != _TEMPORARILY_REJECTED else f"{name} {cur.rejections + 1} times"
        self._finish(cur, CommandOutcome.REFUSED, why, now_s, result)

    def _finish(
        self,
        pending: _Pending,
        outcome: CommandOutcome,
        reason: str,
        now_s: float,
        mav_result: int | None = None,
    ) -> None:
        cmd = pending.command
        if cmd.on_done is not None:
            cmd.on_done(CommandResult(cmd, outcome, reason, now_s, mav_result))
        self.poll(now_s)

    def _note(self, kind: CommandNoteKind, pending: _Pending, text: str, now_s: float) -> None:
        if self._on_note is not None:
            self._on_note(CommandNote(kind, pending.command, text, now_s))
