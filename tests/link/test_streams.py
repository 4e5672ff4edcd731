"""Telemetry stream requests, sans-IO: one SET_MESSAGE_INTERVAL per message, retries, give-up,
and the stale-stream watchdog, on a real command client driven by hand with explicit times."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.link.codec import MavMessage
from companion.link.commands import CommandClient
from companion.link.engage import EngageConfig
from companion.link.streams import (
    DEFAULT_TELEMETRY_RATES_HZ,
    TELEMETRY_NOT_FOR,
    StreamNote,
    StreamNoteKind,
    TelemetryStreams,
)
from companion.link.vehicle import AutopilotKind
from tests.helpers import received_ack

AUTOPILOT = (1, 1)
COMPANION = (1, 191)


@dataclass(frozen=True)
class Settings:
    telemetry_rates_hz: dict[str, float] = field(
        default_factory=lambda: {"LOCAL_POSITION_NED": 50.0, "ATTITUDE": 10.0, "WIND": 1.0}
    )
    telemetry_retry_s: float = 5.0
    telemetry_stale_periods: float = 5.0
    telemetry_stale_min_s: float = 2.0
    # the command client's
    command_timeout_s: float = 1.0
    command_retries: int = 0
    rejected_retries: int = 0
    rejected_backoff_s: float = 1.0
    rejected_backoff_max_s: float = 8.0
    mode_confirm_timeout_s: float = 3.0


class Rig:
    def __init__(self, settings: Settings | EngageConfig | None = None) -> None:
        cfg = settings or Settings()
        self.out: list[MavMessage] = []
        self.notes: list[StreamNote] = []
        self.received: dict[str, float] = {}  # message name -> when last received
        self.commands = CommandClient(
            cfg,
            system_id=COMPANION[0],
            component_id=COMPANION[1],
            peer=lambda: AUTOPILOT,
            send=self.out.append,
        )
        self.streams = TelemetryStreams(
            cfg, commands=self.commands, message_age_s=self.age, on_note=self.notes.append
        )

    def age(self, name: str, now_s: float) -> float:
        t = self.received.get(name)
        return math.inf if t is None else now_s - t

    def answered(self) -> bool:
        """``streams.answered`` now. A call, not the property: mypy would keep the property
        narrowed (True or False) across the acks that change it (python/mypy#11969)."""
        return self.streams.answered

    def requested(self) -> list[tuple[int, float]]:
        """(message id, interval us) of every SET_MESSAGE_INTERVAL sent so far."""
        return [(int(m.param1), float(m.param2)) for m in self.out]

    def ack(self, result: int, now_s: float) -> None:
        acks = received_ack(
            mav.MAV_CMD_SET_MESSAGE_INTERVAL,
            result,
            src=AUTOPILOT,
            target=COMPANION,
            receiver=COMPANION,
        )
        for m in acks:
            self.commands.handle(m, now_s)


POS, ATT, WIND = (
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mav.MAVLINK_MSG_ID_ATTITUDE,
    mav.MAVLINK_MSG_ID_WIND,
)


@pytest.mark.parametrize("kind", [AutopilotKind.PX4, AutopilotKind.ARDUPILOT])
def test_every_configured_message_the_autopilot_has_is_asked_for_once(kind):
    rig = Rig(EngageConfig())
    rig.streams.request(kind, 0.0)
    for i in range(20):
        rig.ack(mav.MAV_RESULT_ACCEPTED, 0.01 * i)
    expected = [
        (int(getattr(mav, "MAVLINK_MSG_ID_" + name)), 1e6 / rate)
        for name, rate in DEFAULT_TELEMETRY_RATES_HZ.items()
        if name not in TELEMETRY_NOT_FOR[kind]
    ]
    assert rig.requested() == expected
    assert rig.out[0].param2 == 20_000  # LOCAL_POSITION_NED at 50 Hz
    assert rig.answered()
    assert set(rig.streams.streams) == set(DEFAULT_TELEMETRY_RATES_HZ) - TELEMETRY_NOT_FOR[kind]
    rig.streams.request(kind, 1.0)  # (the link back) every stream not queued is asked again
    assert rig.requested()[len(expected) :] == expected[:1]
    assert len(rig.commands.queued()) == len(expected) - 1


def test_a_stream_queued_is_not_queued_twice():
    rig = Rig()
    rig.streams.request(AutopilotKind.PX4, 0.0)
    rig.streams.request(AutopilotKind.PX4, 0.1)
    assert [c.subject for c in rig.commands.queued()] == ["ATTITUDE"]  # the position in flight
    assert rig.requested() == [(POS, 20_000.0)]


def test_answered_once_every_stream_is_acked_or_refused():
    rig = Rig()
    rig.streams.request(AutopilotKind.ARDUPILOT, 0.0)
    rig.ack(mav.MAV_RESULT_ACCEPTED, 0.1)
    assert not rig.answered()
    rig.ack(mav.MAV_RESULT_UNSUPPORTED, 0.2)
    assert not rig.answered()
    rig.ack(mav.MAV_RESULT_DENIED, 0.3)
    assert rig.answered()
    st = rig.streams.streams
    assert (st["LOCAL_POSITION_NED"].acked, st["ATTITUDE"].refused, st["WIND"].refused) == (
        True,
        True,
        True,
    )
    assert [(n.kind, n.name, n.text, n.t_s) for n in rig.notes] == [
        (
            StreamNoteKind.REFUSED,
            "ATTITUDE",
            "ATTITUDE refused by the autopilot: MAV_RESULT_UNSUPPORTED",
            0.2,
        ),
        (StreamNoteKind.REFUSED, "WIND", "WIND refused by the autopilot: MAV_RESULT_DENIED", 0.3),
    ]
    rig.commands.poll(100.0)
    assert len(rig.out) == 3  # a refused stream is given up


def test_an_unanswered_request_is_asked_again_after_the_retry_time():
    rig = Rig(Settings(telemetry_rates_hz={"ATTITUDE": 10.0}, telemetry_retry_s=5.0))
    rig.streams.request(AutopilotKind.PX4, 0.0)
    rig.commands.poll(1.0)  # no ACK, no re-send (command_retries 0): a retry later
    assert [(n.kind, n.text) for n in rig.notes] == [
        (StreamNoteKind.UNANSWERED, "ATTITUDE: no ACK after 1 sends; asking again in 5 s")
    ]
    assert not rig.answered()
    rig.commands.poll(5.99)
    assert len(rig.out) == 1
    rig.commands.poll(6.0)
    assert rig.requested() == [(ATT, 100_000.0), (ATT, 100_000.0)]
    rig.ack(mav.MAV_RESULT_ACCEPTED, 6.1)
    assert rig.answered()


def test_the_watchdog_asks_again_for_a_stream_that_stopped():
    cfg = Settings(
        telemetry_rates_hz={"LOCAL_POSITION_NED": 50.0, "WIND": 1.0},
        telemetry_retry_s=5.0,
        telemetry_stale_periods=5.0,
        telemetry_stale_min_s=2.0,
    )
    rig = Rig(cfg)
    rig.streams.request(AutopilotKind.ARDUPILOT, 0.0)
    rig.ack(mav.MAV_RESULT_ACCEPTED, 0.1)
    rig.ack(mav.MAV_RESULT_ACCEPTED, 0.2)
    n = len(rig.out)
    rig.streams.watchdog(20.0)  # neither ever flowed: left alone
    assert len(rig.out) == n
    rig.received = {"LOCAL_POSITION_NED": 20.0, "WIND": 20.0}
    rig.streams.watchdog(21.9)  # silent 1.9 s: under the 2 s floor (5 periods are 0.1 s)
    assert len(rig.out) == n
    rig.streams.watchdog(22.04)  # 2.04 s: position stopped; WIND (5 s limit) not yet
    assert rig.requested()[n:] == [(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20_000.0)]
    assert [(x.kind, x.name, x.text) for x in rig.notes] == [
        (
            StreamNoteKind.STOPPED,
            "LOCAL_POSITION_NED",
            "LOCAL_POSITION_NED stopped (2.0 s): asking again",
        )
    ]
    assert not rig.answered()
    rig.ack(mav.MAV_RESULT_ACCEPTED, 22.1)
    rig.streams.watchdog(25.5)  # WIND silent 5.5 s: stopped; position asked 3.46 s ago: not
    assert rig.requested()[n + 1 :] == [(WIND, 1e6)]
    rig.ack(mav.MAV_RESULT_ACCEPTED, 25.6)
    rig.streams.watchdog(27.1)  # position asked 5.06 s ago, still silent: asked again
    assert rig.requested()[-1] == (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20_000.0)


def test_the_watchdog_looks_at_most_every_tenth_of_a_second():
    rig = Rig(Settings(telemetry_rates_hz={"ATTITUDE": 10.0}))
    rig.streams.request(AutopilotKind.PX4, 0.0)
    rig.ack(mav.MAV_RESULT_ACCEPTED, 0.1)
    rig.received = {"ATTITUDE": 10.0}
    rig.streams.watchdog(11.95)  # looks: silent 1.95 s, not stopped (2 s)
    rig.streams.watchdog(12.04)  # stopped by now, but too soon to look again
    assert len(rig.out) == 1
    rig.streams.watchdog(12.06)
    assert len(rig.out) == 2


def test_forget_makes_every_stream_unanswered():
    rig = Rig()
    rig.streams.request(AutopilotKind.ARDUPILOT, 0.0)
    for t in (0.1, 0.2, 0.3):
        rig.ack(mav.MAV_RESULT_ACCEPTED, t)
    assert rig.answered()
    rig.commands.clear()
    rig.streams.forget()
    assert not rig.answered()
    rig.streams.request(AutopilotKind.ARDUPILOT, 1.0)
    assert rig.requested()[3:] == [(POS, 20_000.0)]
    assert len(rig.commands.queued()) == 2
