"""The command client, sans-IO: queue order, ACK matching, re-sends, back-off, confirmation.

The client is driven by hand with explicit times; its COMMAND_LONGs are collected as built and
the autopilot's COMMAND_ACKs are real frames, encoded by an autopilot-side codec and decoded by
the companion's (so their source ids are those of the wire).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.link.codec import MavMessage
from companion.link.commands import (
    COMMAND_IDS,
    Command,
    CommandClient,
    CommandKind,
    CommandNote,
    CommandNoteKind,
    CommandOutcome,
    CommandResult,
)
from companion.link.engage import EngageConfig
from tests.helpers import received_ack

AUTOPILOT = (1, 1)
COMPANION = (1, 191)
P0 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
ACCEPTED = mav.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mav.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mav.MAV_RESULT_DENIED
IN_PROGRESS = mav.MAV_RESULT_IN_PROGRESS


@dataclass(frozen=True)
class Timing:
    command_timeout_s: float = 1.0
    command_retries: int = 3
    rejected_retries: int = 5
    rejected_backoff_s: float = 1.0
    rejected_backoff_max_s: float = 8.0
    mode_confirm_timeout_s: float = 3.0


class Rig:
    def __init__(self, timing: Timing | None = None) -> None:
        self.out: list[MavMessage] = []
        self.results: list[CommandResult] = []
        self.notes: list[CommandNote] = []
        self.client = CommandClient(
            timing or Timing(),
            system_id=COMPANION[0],
            component_id=COMPANION[1],
            peer=lambda: AUTOPILOT,
            send=self.out.append,
            on_note=self.notes.append,
        )

    def cmd(
        self,
        kind: CommandKind,
        subject: str = "",
        *,
        confirm: Callable[[], bool] | None = None,
        not_before_s: float = -math.inf,
    ) -> Command:
        return Command(
            kind,
            P0,
            subject=subject,
            confirm=confirm,
            on_done=self.results.append,
            not_before_s=not_before_s,
        )

    def busy(self) -> bool:
        """``client.busy`` now. A call, not the property: mypy would keep the property
        narrowed (True or False) across the polls and acks that change it
        (python/mypy#11969)."""
        return self.client.busy

    def sent(self) -> list[tuple[int, int]]:
        """(command id, confirmation) of every COMMAND_LONG so far."""
        return [(int(m.command), int(m.confirmation)) for m in self.out]

    def ack(
        self,
        command: int,
        result: int,
        now_s: float,
        *,
        src: tuple[int, int] = AUTOPILOT,
        target: tuple[int, int] = COMPANION,
    ) -> None:
        for m in received_ack(command, result, src=src, target=target, receiver=COMPANION):
            self.client.handle(m, now_s)


def test_command_ids_and_labels():
    assert COMMAND_IDS == {
        CommandKind.INTERVAL: mav.MAV_CMD_SET_MESSAGE_INTERVAL,
        CommandKind.ARM: mav.MAV_CMD_COMPONENT_ARM_DISARM,
        CommandKind.TAKEOFF: mav.MAV_CMD_NAV_TAKEOFF,
        CommandKind.MODE: mav.MAV_CMD_DO_SET_MODE,
    }
    assert Command(CommandKind.ARM, P0).label == "arm"
    assert Command(CommandKind.INTERVAL, P0, subject="ATTITUDE").label == "interval ATTITUDE"


def test_an_engage_config_is_command_settings():
    cfg = EngageConfig(command_timeout_s=0.25)
    rig = Rig()
    rig.client.settings = cfg
    rig.client.submit(rig.cmd(CommandKind.ARM), 10.0)
    rig.client.poll(10.24)
    assert len(rig.out) == 1
    rig.client.poll(10.25)
    assert rig.sent() == [(400, 0), (400, 1)]


def test_one_at_a_time_in_queue_order_ahead_first():
    rig = Rig()
    c = rig.client
    c.submit(rig.cmd(CommandKind.INTERVAL, "A"), 0.0)
    c.submit(rig.cmd(CommandKind.INTERVAL, "B"), 0.0)
    c.submit(rig.cmd(CommandKind.ARM), 0.0, ahead=True)
    assert rig.sent() == [(511, 0)]  # A was sent at once; the rest wait
    assert rig.busy()
    assert c.in_flight is not None
    assert c.in_flight.subject == "A"
    assert [q.label for q in c.queued()] == ["arm", "interval B"]
    rig.ack(511, ACCEPTED, 0.1)
    assert rig.sent() == [(511, 0), (400, 0)]  # the one put ahead goes next
    rig.ack(400, ACCEPTED, 0.2)
    rig.ack(511, ACCEPTED, 0.3)
    assert rig.sent() == [(511, 0), (400, 0), (511, 0)]
    assert [(r.command.label, r.outcome, r.reason) for r in rig.results] == [
        ("interval A", CommandOutcome.ACCEPTED, "accepted"),
        ("arm", CommandOutcome.ACCEPTED, "accepted"),
        ("interval B", CommandOutcome.ACCEPTED, "accepted"),
    ]
    assert [r.t_s for r in rig.results] == [0.1, 0.2, 0.3]
    assert all(r.ok and r.mav_result == ACCEPTED for r in rig.results)
    assert not rig.busy()
    assert c.sent == 3


def test_not_before_is_kept():
    rig = Rig()
    rig.client.submit(rig.cmd(CommandKind.ARM, not_before_s=5.0), 0.0)
    rig.client.poll(4.99)
    assert rig.out == []
    rig.client.poll(5.0)
    assert rig.sent() == [(400, 0)]


def test_no_ack_resent_with_confirmation_then_given_up():
    rig = Rig(Timing(command_timeout_s=1.0, command_retries=3))
    c = rig.client
    c.submit(rig.cmd(CommandKind.TAKEOFF), 0.0)
    c.submit(rig.cmd(CommandKind.ARM), 0.0)
    c.poll(0.999)
    assert rig.sent() == [(22, 0)]
    for t in (1.0, 2.0, 3.0):
        c.poll(t)
    assert rig.sent() == [(22, 0), (22, 1), (22, 2), (22, 3)]
    assert rig.results == []
    c.poll(4.0)  # the fourth send timed out: given up, and the next command goes out
    (res,) = rig.results
    assert (res.outcome, res.reason, res.t_s, res.mav_result) == (
        CommandOutcome.NO_ACK,
        "no ACK after 4 sends",
        4.0,
        None,
    )
    assert not res.ok
    assert rig.sent()[-1] == (400, 0)


def test_only_our_acks_for_the_command_in_flight_count():
    rig = Rig()
    rig.client.submit(rig.cmd(CommandKind.ARM), 0.0)
    rig.ack(400, ACCEPTED, 0.1, src=(2, 1))  # another system
    rig.ack(400, ACCEPTED, 0.1, src=(1, 2))  # another component
    rig.ack(400, ACCEPTED, 0.1, target=(1, 190))  # for someone else
    rig.ack(400, ACCEPTED, 0.1, target=(9, 191))
    rig.ack(176, ACCEPTED, 0.1)  # another command
    assert rig.results == []
    rig.ack(400, ACCEPTED, 0.2, target=(0, 0))  # broadcast
    assert [r.outcome for r in rig.results] == [CommandOutcome.ACCEPTED]
    rig.ack(400, ACCEPTED, 0.3)  # nothing in flight: ignored
    assert len(rig.results) == 1


def test_in_progress_moves_the_deadline_on():
    rig = Rig(Timing(command_timeout_s=1.0))
    rig.client.submit(rig.cmd(CommandKind.TAKEOFF), 0.0)
    rig.ack(22, IN_PROGRESS, 0.8)
    rig.client.poll(1.5)
    assert rig.sent() == [(22, 0)]  # still waiting
    rig.client.poll(1.8)
    assert rig.sent() == [(22, 0), (22, 1)]


def test_temporarily_rejected_backs_off_doubling_to_the_cap_then_refused():
    rig = Rig(Timing(rejected_retries=3, rejected_backoff_s=1.0, rejected_backoff_max_s=3.0))
    c = rig.client
    c.submit(rig.cmd(CommandKind.ARM), 0.0)
    t = 0.0
    for backoff in (1.0, 2.0, 3.0):
        rig.ack(400, TEMP_REJECTED, t)
        assert not rig.busy()
        n = len(rig.out)
        c.poll(t + backoff - 0.01)
        assert len(rig.out) == n  # not before the back-off
        t += backoff
        c.poll(t)
        assert rig.sent()[-1] == (400, 0)  # a new attempt: confirmation 0
    assert [(n.kind, n.text) for n in rig.notes] == [
        (CommandNoteKind.BACKING_OFF, "arm: MAV_RESULT_TEMPORARILY_REJECTED; retry 1 in 1 s"),
        (CommandNoteKind.BACKING_OFF, "arm: MAV_RESULT_TEMPORARILY_REJECTED; retry 2 in 2 s"),
        (CommandNoteKind.BACKING_OFF, "arm: MAV_RESULT_TEMPORARILY_REJECTED; retry 3 in 3 s"),
    ]
    rig.ack(400, TEMP_REJECTED, t)
    (res,) = rig.results
    assert (res.outcome, res.reason, res.mav_result) == (
        CommandOutcome.REFUSED,
        "MAV_RESULT_TEMPORARILY_REJECTED 4 times",
        TEMP_REJECTED,
    )


def test_other_commands_go_out_during_a_back_off():
    rig = Rig()
    c = rig.client
    c.submit(rig.cmd(CommandKind.ARM), 0.0)
    c.submit(rig.cmd(CommandKind.INTERVAL, "A"), 0.0)
    rig.ack(400, TEMP_REJECTED, 0.1)
    assert rig.sent() == [(400, 0)]  # the next one waits for the next poll
    c.poll(0.1)
    assert rig.sent() == [(400, 0), (511, 0)]
    rig.ack(511, ACCEPTED, 0.2)
    assert rig.sent() == [(400, 0), (511, 0)]  # the arm is still backing off
    c.poll(1.2)
    assert rig.sent() == [(400, 0), (511, 0), (400, 0)]


def test_denied_ends_the_attempt_and_the_next_goes_out():
    rig = Rig()
    c = rig.client
    c.submit(rig.cmd(CommandKind.MODE), 0.0)
    c.submit(rig.cmd(CommandKind.INTERVAL, "A"), 0.0)
    rig.ack(176, DENIED, 0.5)
    (res,) = rig.results
    assert (res.outcome, res.reason, res.mav_result) == (
        CommandOutcome.REFUSED,
        "MAV_RESULT_DENIED",
        DENIED,
    )
    assert rig.sent() == [(176, 0), (511, 0)]


def test_a_confirmed_command_waits_for_its_confirmation():
    held = [False]
    rig = Rig(Timing(mode_confirm_timeout_s=3.0))
    c = rig.client
    c.submit(rig.cmd(CommandKind.MODE, confirm=lambda: held[0]), 0.0)
    rig.ack(176, ACCEPTED, 0.1)
    rig.ack(176, ACCEPTED, 1.5)  # a second ACCEPTED does not move the deadline
    c.confirm(2.0)
    c.poll(3.0)
    assert rig.results == []
    assert rig.sent() == [(176, 0)]
    c.poll(3.1)  # ACCEPTED but not confirmed in time: re-sent as after a lost ACK
    assert rig.sent() == [(176, 0), (176, 1)]
    assert [(n.kind, n.text) for n in rig.notes] == [
        (CommandNoteKind.UNCONFIRMED, "mode: ACCEPTED but not confirmed; re-sending")
    ]
    held[0] = True
    c.confirm(3.5)
    (res,) = rig.results
    assert (res.outcome, res.reason, res.t_s) == (CommandOutcome.CONFIRMED, "confirmed", 3.5)
    assert res.ok


def test_confirmation_completes_a_command_whose_acks_were_all_lost():
    held = [False]
    rig = Rig()
    rig.client.confirm(0.0)  # nothing in flight
    rig.client.submit(rig.cmd(CommandKind.MODE, confirm=lambda: held[0]), 0.0)
    rig.client.confirm(0.5)
    assert rig.results == []
    held[0] = True
    rig.client.confirm(0.6)
    assert [r.outcome for r in rig.results] == [CommandOutcome.CONFIRMED]


def test_accepted_with_the_confirmation_already_there_is_accepted():
    rig = Rig()
    rig.client.submit(rig.cmd(CommandKind.MODE, confirm=lambda: True), 0.0)
    rig.ack(176, ACCEPTED, 0.1)
    assert [r.outcome for r in rig.results] == [CommandOutcome.ACCEPTED]


def test_a_rejection_after_accepted_ends_a_confirmed_command():
    rig = Rig()
    rig.client.submit(rig.cmd(CommandKind.MODE, confirm=lambda: False), 0.0)
    rig.ack(176, ACCEPTED, 0.1)
    rig.ack(176, mav.MAV_RESULT_FAILED, 0.2)
    assert [(r.outcome, r.reason) for r in rig.results] == [
        (CommandOutcome.REFUSED, "MAV_RESULT_FAILED")
    ]


def test_drop_and_clear_forget_without_a_result():
    rig = Rig()
    c = rig.client
    c.submit(rig.cmd(CommandKind.ARM), 0.0)
    c.submit(rig.cmd(CommandKind.INTERVAL, "A"), 0.0)
    c.submit(rig.cmd(CommandKind.TAKEOFF), 0.0)
    c.drop({CommandKind.ARM, CommandKind.TAKEOFF})
    assert not rig.busy()
    assert [q.label for q in c.queued()] == ["interval A"]
    c.poll(0.0)
    assert rig.sent() == [(400, 0), (511, 0)]
    c.drop({CommandKind.ARM})  # the INTERVAL in flight stays
    assert rig.busy()
    c.submit(rig.cmd(CommandKind.MODE), 0.0)
    c.clear()
    assert not rig.busy()
    assert c.queued() == []
    c.poll(10.0)
    assert rig.results == []
    assert len(rig.out) == 2


def test_on_done_runs_before_the_next_command_goes_out():
    rig = Rig()
    c = rig.client

    def failed(result: CommandResult) -> None:
        rig.results.append(result)
        c.drop({CommandKind.TAKEOFF})

    c.submit(Command(CommandKind.ARM, P0, on_done=failed), 0.0)
    c.submit(rig.cmd(CommandKind.TAKEOFF), 0.0)
    c.submit(rig.cmd(CommandKind.INTERVAL, "A"), 0.0)
    rig.ack(400, DENIED, 0.1)
    assert rig.sent() == [(400, 0), (511, 0)]  # the takeoff never went out


def test_confirmation_saturates_at_255():
    rig = Rig(Timing(command_retries=300, command_timeout_s=1.0))
    rig.client.submit(rig.cmd(CommandKind.ARM), 0.0)
    for i in range(1, 300):
        rig.client.poll(float(i))
    assert [conf for _, conf in rig.sent()[254:258]] == [254, 255, 255, 255]


def test_the_command_long_carries_the_target_and_params():
    rig = Rig()
    params = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, math.nan)
    rig.client.submit(Command(CommandKind.TAKEOFF, params), 0.0)
    (m,) = rig.out
    assert (m.target_system, m.target_component) == AUTOPILOT
    assert (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6) == params[:6]
    assert math.isnan(m.param7)
