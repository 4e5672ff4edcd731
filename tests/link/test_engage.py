"""Engagement, sans-IO, against the SITL autopilot in memory: real frames both ways, no sockets.

Each simulated tick (20 ms): the SITL advances, its frames for the companion link are
encoded by a SITL-side codec and decoded by the companion's; the companion ticks, streams a
setpoint when it should (planned from its last position, stamped with that position's
``time_boot_ms``), and its messages travel back the same way. A pilot/GCS on another link
sends commands. A ``drop`` hook loses chosen messages on the wire.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as hs
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.link.codec import MavlinkCodec, MavMessage
from companion.link.engage import (
    BRAKE_HOLD_TYPE_MASK,
    EngageConfig,
    Engagement,
    EngageState,
    setpoint_message,
)
from companion.planner.types import Setpoint, SetpointMode, vec3
from sim_bridge.autopilot.ardupilot import ArduPilotPersonality, CopterMode
from sim_bridge.autopilot.core import Autopilot, NavMode, SitlConfig
from sim_bridge.autopilot.px4 import MAIN_OFFBOARD, MAIN_POSCTL, Px4Personality
from sim_bridge.vehicle.quadrotor import QuadrotorPlant
from sim_bridge.wind import WindConfig, build_wind

GCS, COMPANION = 0, 1
S = EngageState
DT = 0.02
NAN = math.nan

Drop = Callable[[str, MavMessage], bool]  # (direction "up"/"down", msg) -> lose it


class Loop:
    def __init__(
        self, personality: Any, config: EngageConfig | None = None, drop: Drop | None = None
    ) -> None:
        plant = QuadrotorPlant.from_config(None, initial_position_ned_m=(0.0, 0.0, 0.0))
        self.ap = Autopilot(SitlConfig(), plant, build_wind(WindConfig(), 0), personality)
        self.eng = Engagement(config, companion_system_id=1, companion_component_id=191)
        self.sitl = MavlinkCodec(system_id=1, component_id=1)
        self.sitl_rx = MavlinkCodec(system_id=1, component_id=1)
        self.comp = MavlinkCodec(system_id=1, component_id=191)
        self.gcs = MavlinkCodec(system_id=255, component_id=190)
        self.drop = drop
        self.velocity = (0.0, 0.0, 0.0)
        self.mode = SetpointMode.TRACK
        self.yaw_rate = NAN
        self.up: list[MavMessage] = []  # everything the companion sent (after the wire)
        self.down: list[MavMessage] = []  # everything it received
        self.gcs_acks: list[Any] = []
        self._gcs_msg(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, 8, 0, 0, 0, 3))

    @property
    def states(self) -> list[EngageState]:
        """The states entered, in order (from the machine's events)."""
        out = [S.DISCOVERING]
        for e in self.eng.events:
            if e.state is not out[-1]:
                out.append(e.state)
        return out

    @property
    def t(self) -> float:
        return self.ap.t_s

    def state(self) -> EngageState:
        """``eng.state`` now. A call, not the attribute, where a test asserts it changed:
        mypy would keep the attribute narrowed across the steps that change it
        (python/mypy#11969)."""
        return self.eng.state

    def _gcs_msg(self, msg: Any) -> None:
        for m in self.sitl_rx.receive_datagram(self.gcs.send(msg)):
            self.ap.receive(GCS, m)

    def pilot(self, command: int, *params: float) -> None:
        """The pilot / GCS sends a COMMAND_LONG on its own link."""
        p = [*params, *([0.0] * (7 - len(params)))]
        self._gcs_msg(mav.MAVLink_command_long_message(1, 1, command, 0, *p))

    def pilot_mode(self, custom_main: int, sub: int = 0) -> None:
        self.pilot(176, 1, custom_main, sub)

    def step(self) -> None:
        ap, eng = self.ap, self.eng
        ap.advance(ap.t_s + DT)
        for link, msg in ap.drain():
            if link == GCS:
                if msg.get_type() == "COMMAND_ACK":
                    self.gcs_acks.append(msg)
                continue
            if self.drop is not None and self.drop("down", msg):
                continue
            for m in self.comp.receive_datagram(self.sitl.send(msg)):
                self.down.append(m)
                eng.handle(m, self.t)
        eng.tick(self.t)
        lp = eng.vehicle.local
        t_ms = lp.time_boot_ms if lp is not None else 0
        sp = Setpoint(
            self.t,
            vec3(*self.velocity),
            vec3(0, 0, 0),
            yaw_rate_rps=self.yaw_rate,
            mode=self.mode,
        )
        eng.setpoint(sp, t_ms, self.t)  # None when nothing should go out
        for msg in eng.drain():
            if self.drop is not None and self.drop("up", msg):
                continue
            for m in self.sitl_rx.receive_datagram(self.comp.send(msg)):
                self.up.append(m)
                ap.receive(COMPANION, m)

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / DT)):
            self.step()

    def run_until(self, cond: Callable[[], bool], timeout_s: float) -> float:
        end = self.t + timeout_s
        while not cond():
            assert self.t < end, (
                f"timeout in {self.eng.state}: {self.eng.reason}; states {self.states}"
            )
            self.step()
        return self.t

    def sent(self, name: str, command: int | None = None) -> list[Any]:
        return [
            m for m in self.up if m.get_type() == name and (command is None or m.command == command)
        ]

    @property
    def altitude_m(self) -> float:
        return -float(self.ap.state.position_ned_m[2])


ALLOW = EngageConfig(allow_arm=True, allow_takeoff=True)


def px4(cfg: EngageConfig | None = ALLOW, drop: Drop | None = None) -> Loop:
    return Loop(Px4Personality, cfg, drop)


def apm(cfg: EngageConfig | None = ALLOW, drop: Drop | None = None) -> Loop:
    return Loop(ArduPilotPersonality, cfg, drop)


def px4_main(lp: Loop) -> int:
    return int(lp.ap.personality.main)  # type: ignore[attr-defined]


# --------------------------------------------------------------------------- PX4


def test_px4_full_engagement_flies_the_setpoints():
    lp = px4()
    lp.run_until(lambda: lp.eng.engaged, 40.0)
    assert lp.states == [
        S.DISCOVERING,
        S.CONFIGURING,
        S.WAITING_READY,
        S.ARMING,
        S.TAKEOFF,
        S.STREAMING_PRE,
        S.REQUESTING_MODE,
        S.ENGAGED,
    ]
    assert px4_main(lp) == MAIN_OFFBOARD
    assert lp.ap.armed
    assert lp.altitude_m == pytest.approx(2.5, abs=0.5)
    # the arm was TEMPORARILY_REJECTED before PX4's pre-arm checks passed: backed off
    arms = lp.sent("COMMAND_LONG", mav.MAV_CMD_COMPONENT_ARM_DISARM)
    assert 2 <= len(arms) <= 6
    # the companion heartbeat: onboard controller, 1 Hz
    hbs = lp.sent("HEARTBEAT")
    assert hbs[0].type == mav.MAV_TYPE_ONBOARD_CONTROLLER
    assert hbs[0].autopilot == mav.MAV_AUTOPILOT_INVALID
    assert len(hbs) == pytest.approx(lp.t, abs=1.5)
    # the setpoints are executed: fly north at 2 m/s
    lp.velocity = (2.0, 0.0, 0.0)
    lp.run(4.0)
    v = lp.ap.state.velocity_ned_mps
    assert float(v[0]) == pytest.approx(2.0, abs=0.3)
    assert px4_main(lp) == MAIN_OFFBOARD
    # setpoints were stamped with the vehicle's position time (lockstep handshake)
    sps = lp.sent("SET_POSITION_TARGET_LOCAL_NED")
    assert sps[-1].time_boot_ms <= lp.ap.time_boot_ms
    assert sps[-1].time_boot_ms >= lp.ap.time_boot_ms - 100
    assert {m.type_mask for m in sps} == {3079}  # no yaw commanded, position ignored
    # telemetry was asked for and the position arrives at 50 Hz
    lp.down.clear()
    lp.run(1.0)
    n = sum(m.get_type() == "LOCAL_POSITION_NED" for m in lp.down)
    assert 45 <= n <= 55


def test_px4_waits_for_the_pilot_then_engages():
    lp = px4(EngageConfig())  # allow_arm / allow_takeoff off
    lp.run(6.0)
    assert lp.eng.state is S.WAITING_PILOT
    assert "pilot" in lp.eng.reason
    assert not lp.eng.should_stream()
    assert not lp.sent("COMMAND_LONG", mav.MAV_CMD_COMPONENT_ARM_DISARM)
    assert not lp.sent("COMMAND_LONG", mav.MAV_CMD_NAV_TAKEOFF)
    lp.pilot(400, 1)  # arm
    lp.run(0.5)
    assert lp.ap.armed
    assert lp.eng.state is S.WAITING_PILOT  # armed but on the ground
    lp.pilot(22, NAN, NAN, NAN, NAN, NAN, NAN, NAN)  # takeoff to MIS_TAKEOFF_ALT
    lp.run_until(lambda: lp.eng.engaged, 20.0)
    assert px4_main(lp) == MAIN_OFFBOARD
    assert S.STREAMING_PRE in lp.states
    assert not lp.sent("COMMAND_LONG", mav.MAV_CMD_COMPONENT_ARM_DISARM)


def test_px4_double_ack_judged_by_the_second_ack_and_the_heartbeat():
    """Armed in the air without fresh setpoints, PX4 answers ACCEPTED then TEMP_REJECTED."""
    lose_setpoints = [True]

    def drop(direction: str, msg: MavMessage) -> bool:
        return (
            direction == "up"
            and lose_setpoints[0]
            and msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
        )

    cfg = EngageConfig(
        allow_arm=True, allow_takeoff=True, rejected_retries=2, rejected_backoff_s=0.5
    )
    lp = px4(cfg, drop)
    lp.ap.advance(4.5)  # pre-arm checks pass: the arm goes through at once
    lp.run_until(lambda: lp.eng.state is S.REQUESTING_MODE, 40.0)
    lp.run_until(lambda: lp.eng.state is not S.REQUESTING_MODE, 10.0)
    assert lp.eng.state is S.FAILED
    assert "TEMPORARILY_REJECTED" in lp.eng.reason
    mode_cmds = lp.sent("COMMAND_LONG", mav.MAV_CMD_DO_SET_MODE)
    assert len(mode_cmds) == 3  # the first try and 2 retries, then it stops
    assert all(
        (m.param1, m.param2, m.param3) == (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
        for m in mode_cmds
    )
    acks = [m for m in lp.down if m.get_type() == "COMMAND_ACK" and m.command == 176]
    assert [a.result for a in acks[:2]] == [0, 1]  # ACCEPTED first, then the real answer
    assert px4_main(lp) != MAIN_OFFBOARD
    assert not lp.eng.engaged
    assert not lp.eng.should_stream()
    n = len(lp.sent("COMMAND_LONG", mav.MAV_CMD_DO_SET_MODE))
    lp.run(5.0)  # nothing more until resume()
    assert len(lp.sent("COMMAND_LONG", mav.MAV_CMD_DO_SET_MODE)) == n
    lose_setpoints[0] = False
    lp.eng.resume(lp.t)
    lp.run_until(lambda: lp.eng.engaged, 10.0)
    assert px4_main(lp) == MAIN_OFFBOARD


def test_px4_mode_waits_for_the_heartbeat_not_the_first_ack():
    """The ACKs arrive but the HEARTBEATs are lost: not engaged until one shows OFFBOARD."""
    lose_hb = [False]

    def drop(direction: str, msg: MavMessage) -> bool:
        return direction == "down" and lose_hb[0] and msg.get_type() == "HEARTBEAT"

    lp = px4(drop=drop)
    lp.run_until(lambda: lp.eng.state is S.STREAMING_PRE, 40.0)
    lose_hb[0] = True
    lp.run_until(lambda: px4_main(lp) == MAIN_OFFBOARD, 5.0)
    lp.run(1.0)
    assert lp.eng.state is S.REQUESTING_MODE  # two ACCEPTED, no heartbeat: not yet
    lose_hb[0] = False
    lp.run(1.2)
    assert lp.eng.engaged


def test_px4_operator_takeover_and_reengagement():
    lp = px4()
    lp.run_until(lambda: lp.eng.engaged, 40.0)
    lp.velocity = (1.0, 0.0, 0.0)
    lp.run(1.0)
    n_modes = len(lp.sent("COMMAND_LONG", mav.MAV_CMD_DO_SET_MODE))
    n_sp = len(lp.sent("SET_POSITION_TARGET_LOCAL_NED"))
    lp.pilot_mode(MAIN_POSCTL)
    lp.run_until(lambda: lp.eng.state is S.HELD, 1.5)
    assert not lp.eng.should_stream()
    assert lp.eng.keepalive()
    assert "taken over" in lp.eng.reason
    # from the HEARTBEAT that showed POSCTL on: only BRAKE_HOLD proof of life, no planning
    held = lp.sent("SET_POSITION_TARGET_LOCAL_NED")[n_sp:]
    lp.run(5.0)
    held = lp.sent("SET_POSITION_TARGET_LOCAL_NED")[
        len(lp.sent("SET_POSITION_TARGET_LOCAL_NED")) - 250 :
    ]
    assert {(m.type_mask, m.vx, m.vy, m.vz) for m in held} == {(3079, 0.0, 0.0, 0.0)}
    assert px4_main(lp) == MAIN_POSCTL  # PX4 ignores them outside OFFBOARD
    assert len(lp.sent("COMMAND_LONG", mav.MAV_CMD_DO_SET_MODE)) == n_modes
    # the pilot switches back: PX4 accepts (setpoints are fresh), the companion follows
    lp.pilot_mode(MAIN_OFFBOARD)
    assert px4_main(lp) == MAIN_OFFBOARD
    lp.run_until(lambda: lp.eng.engaged, 1.5)
    assert "re-engaged" in lp.eng.reason
    assert lp.sent("SET_POSITION_TARGET_LOCAL_NED")[-1].vx == 1.0  # the planner's again
    # a takeover with the keep-alive off: the companion never asks for the mode by itself
    lp.eng.config = lp.eng.config.model_copy(update={"px4_keepalive_in_held": False})
    lp.pilot_mode(MAIN_POSCTL)
    lp.run(8.0)
    assert not lp.eng.keepalive()
    assert lp.eng.state is S.HELD
    assert len(lp.sent("COMMAND_LONG", mav.MAV_CMD_DO_SET_MODE)) == n_modes
    # ... until the operator asks, through the API
    lp.eng.resume(lp.t)
    lp.run_until(lambda: lp.eng.engaged, 6.0)
    assert len(lp.sent("COMMAND_LONG", mav.MAV_CMD_DO_SET_MODE)) == n_modes + 1
    assert px4_main(lp) == MAIN_OFFBOARD


def test_px4_lost_acks_are_retried_with_confirmation():
    """Every first COMMAND_ACK of each command is lost: re-sent with confirmation 1."""
    seen: set[int] = set()

    def drop(direction: str, msg: MavMessage) -> bool:
        if direction != "down" or msg.get_type() != "COMMAND_ACK":
            return False
        if msg.command in (400, 22) and msg.command not in seen:
            seen.add(msg.command)
            return True
        return False

    lp = px4(drop=drop)
    lp.run_until(lambda: lp.eng.engaged, 40.0)
    takeoffs = lp.sent("COMMAND_LONG", mav.MAV_CMD_NAV_TAKEOFF)
    assert [m.confirmation for m in takeoffs] == [0, 1]
    assert takeoffs[0].param7 == pytest.approx(488.0 + 2.5)  # AMSL: home + the altitude
    arms = lp.sent("COMMAND_LONG", mav.MAV_CMD_COMPONENT_ARM_DISARM)
    assert arms[0].confirmation == 0
    assert any(m.confirmation == 1 for m in arms)


def test_no_ack_at_all_gives_up_after_the_retries():
    def drop(direction: str, msg: MavMessage) -> bool:
        return direction == "down" and msg.get_type() == "COMMAND_ACK" and msg.command == 22

    lp = px4(EngageConfig(allow_arm=True, allow_takeoff=True, takeoff_timeout_s=120), drop)
    lp.ap.advance(4.5)  # pre-arm checks pass: the arm goes through at once
    # PX4 takes off on the first NAV_TAKEOFF: here we only check the bookkeeping
    lp.run_until(lambda: lp.eng.state in (S.FAILED, S.STREAMING_PRE), 20.0)
    takeoffs = lp.sent("COMMAND_LONG", mav.MAV_CMD_NAV_TAKEOFF)
    assert [m.confirmation for m in takeoffs] == [0, 1, 2, 3]
    assert lp.eng.state is S.FAILED
    assert "no ACK after 4 sends" in lp.eng.reason


def test_denied_ends_the_attempt_with_a_reason():
    """ArduPilot answers a mode it does not have with FAILED: no retry."""
    lp = apm()
    lp.ap.personality.mode = int(CopterMode.STABILIZE)  # type: ignore[attr-defined]
    # make GUIDED unknown to this vehicle: DO_SET_MODE fails ("No such mode 4")
    from sim_bridge.autopilot import ardupilot

    saved = ardupilot.MODES.pop(CopterMode.GUIDED)
    try:
        lp.run_until(lambda: lp.eng.state is S.FAILED, 20.0)
    finally:
        ardupilot.MODES[CopterMode.GUIDED] = saved
    assert "FAILED" in lp.eng.reason
    assert len(lp.sent("COMMAND_LONG", mav.MAV_CMD_DO_SET_MODE)) == 1
    assert not lp.eng.should_stream()


def test_telemetry_request_retried_when_ignored():
    """The autopilot drops the first SET_MESSAGE_INTERVALs: they are re-sent until ACKed."""
    lost = [0]

    def drop(direction: str, msg: MavMessage) -> bool:
        is_request = msg.get_type() == "COMMAND_LONG" and msg.command == 511
        if direction == "up" and is_request and lost[0] < 6:
            lost[0] += 1
            return True
        return False

    lp = apm(drop=drop)
    lp.run_until(lambda: lp.eng.state is not S.CONFIGURING and lp.t > 0.5, 30.0)
    assert lost[0] == 6
    assert lp.t > 5.0  # configured only once the first stream was asked for again
    reqs = lp.sent("COMMAND_LONG", 511)  # those that reached the SITL
    pos = [m for m in reqs if m.param1 == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED]
    att = [m for m in reqs if m.param1 == mav.MAVLINK_MSG_ID_ATTITUDE]
    # LOCAL_POSITION_NED: 4 sends lost (confirmation 0..3), then a new attempt 5 s later
    assert [m.confirmation for m in pos] == [0]
    # ATTITUDE (next in the queue): 2 sends lost, the third (confirmation 2) got through
    assert [m.confirmation for m in att] == [2]
    assert any("LOCAL_POSITION_NED: no ACK after 4 sends" in e.text for e in lp.eng.events)
    lp.run(0.1)
    assert lp.eng.vehicle.message_age_s("LOCAL_POSITION_NED", lp.t) < 0.05  # flowing


def test_telemetry_rerequested_when_a_stream_stops():
    lp = px4()
    lp.run(3.0)
    # the autopilot forgets the position stream on our link (as after a reboot)
    lp.ap.link(COMPANION).schedule.set_interval_us(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1, 0)
    n = len([m for m in lp.sent("COMMAND_LONG", 511) if m.param1 == 32])
    lp.run(8.0)
    again = [m for m in lp.sent("COMMAND_LONG", 511) if m.param1 == 32]
    assert len(again) == n + 1
    assert again[-1].param2 == pytest.approx(20_000)  # 50 Hz
    assert lp.eng.vehicle.message_age_s("LOCAL_POSITION_NED", lp.t) < 0.1


# --------------------------------------------------------------------------- ArduPilot


def test_ardupilot_full_engagement():
    lp = apm()
    lp.run(0.5)
    # nothing but HEARTBEAT arrives before the companion asks
    assert lp.eng.state in (S.CONFIGURING, S.WAITING_READY)
    first_ack = next(i for i, m in enumerate(lp.down) if m.get_type() == "COMMAND_ACK")
    assert {m.get_type() for m in lp.down[:first_ack]} == {"HEARTBEAT"}
    assert lp.sent("COMMAND_LONG", 511)
    lp.run_until(lambda: lp.eng.state is not S.WAITING_READY and lp.t > 1.0, 10.0)
    assert lp.t >= 4.0  # the EKF uses the GPS after prearm_delay_s
    lp.run_until(lambda: lp.eng.engaged, 30.0)
    assert lp.states == [
        S.DISCOVERING,
        S.CONFIGURING,
        S.WAITING_READY,
        S.REQUESTING_MODE,
        S.ARMING,
        S.TAKEOFF,
        S.ENGAGED,
    ]
    p = lp.ap.personality
    assert p.mode == CopterMode.GUIDED  # type: ignore[attr-defined]
    assert lp.ap.armed
    assert lp.altitude_m == pytest.approx(2.5, abs=0.5)
    takeoff = lp.sent("COMMAND_LONG", mav.MAV_CMD_NAV_TAKEOFF)
    assert [m.param7 for m in takeoff] == [2.5]  # metres above home
    # no setpoint before ENGAGED (it would abandon ArduPilot's takeoff)
    assert lp.eng.should_stream()
    lp.velocity = (0.0, 1.5, 0.0)
    lp.run(4.0)
    assert float(lp.ap.state.velocity_ned_mps[1]) == pytest.approx(1.5, abs=0.3)
    assert lp.ap.nav.mode is NavMode.SETPOINT


def test_ardupilot_no_setpoints_before_engaged():
    lp = apm()
    engaged_at = lp.run_until(lambda: lp.eng.engaged, 40.0)
    first_sp = next(
        i for i, m in enumerate(lp.up) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    )
    takeoff_i = max(
        i
        for i, m in enumerate(lp.up)
        if m.get_type() == "COMMAND_LONG" and m.command == mav.MAV_CMD_NAV_TAKEOFF
    )
    assert first_sp > takeoff_i
    assert engaged_at > 6.0


def test_ardupilot_takeover_to_loiter_and_back():
    lp = apm()
    lp.run_until(lambda: lp.eng.engaged, 40.0)
    n_modes = len(lp.sent("COMMAND_LONG", mav.MAV_CMD_DO_SET_MODE))
    lp.pilot_mode(CopterMode.LOITER)
    lp.step()
    assert lp.eng.state is S.HELD
    assert not lp.eng.should_stream()
    n_sp = len(lp.sent("SET_POSITION_TARGET_LOCAL_NED"))
    lp.run(10.0)
    assert len(lp.sent("SET_POSITION_TARGET_LOCAL_NED")) == n_sp
    assert len(lp.sent("COMMAND_LONG", mav.MAV_CMD_DO_SET_MODE)) == n_modes
    lp.pilot_mode(CopterMode.GUIDED)
    lp.step()
    assert lp.eng.engaged
    assert lp.eng.should_stream()


def test_ardupilot_waits_for_the_pilot():
    lp = apm(EngageConfig())
    lp.run(6.0)
    assert lp.eng.state is S.WAITING_PILOT
    assert not lp.sent("COMMAND_LONG", mav.MAV_CMD_DO_SET_MODE)
    lp.pilot_mode(CopterMode.LOITER)
    lp.pilot(400, 1)
    lp.pilot(22, 0, 0, 0, 0, 0, 0, 3.0)
    lp.run_until(lambda: lp.eng.engaged, 20.0)
    assert lp.ap.personality.mode == CopterMode.GUIDED  # type: ignore[attr-defined]
    assert lp.altitude_m > 2.0


# --------------------------------------------------------------------------- encoder


def test_type_mask_bits_against_the_dialect():
    d = mav
    track = (
        d.POSITION_TARGET_TYPEMASK_X_IGNORE
        | d.POSITION_TARGET_TYPEMASK_Y_IGNORE
        | d.POSITION_TARGET_TYPEMASK_Z_IGNORE
        | d.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    )
    assert track == 0b0000_0100_0000_0111  # 1031
    sp = Setpoint(0.0, vec3(1, 2, 3), vec3(0.1, 0.2, 0.3), yaw_rate_rps=0.5)
    m = setpoint_message(sp, 1234, 1, 1)
    assert m.type_mask == 1031
    assert (m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw_rate) == (1, 2, 3, 0.1, 0.2, 0.3, 0.5)
    assert m.coordinate_frame == d.MAV_FRAME_LOCAL_NED
    assert m.time_boot_ms == 1234
    yaw = setpoint_message(Setpoint(0.0, vec3(1, 0, 0), vec3(0, 0, 0), yaw_rad=7.0), 1, 1, 1)
    assert yaw.type_mask == 2055
    assert yaw.yaw == pytest.approx(7.0 - 2 * math.pi)
    brake = setpoint_message(
        Setpoint(0.0, vec3(5, 5, 5), vec3(1, 1, 1), mode=SetpointMode.BRAKE_HOLD), 1, 1, 1
    )
    assert brake.type_mask == BRAKE_HOLD_TYPE_MASK == 3079
    assert (brake.vx, brake.vy, brake.vz, brake.afx, brake.afy, brake.afz) == (0,) * 6


@pytest.mark.parametrize("personality", [Px4Personality, ArduPilotPersonality])
def test_both_personalities_execute_the_encoded_setpoint(personality):
    """The SITL executes 1031 (with accel and yaw rate), and holds on BRAKE_HOLD."""
    lp = Loop(personality, ALLOW)
    lp.run_until(lambda: lp.eng.engaged, 40.0)
    lp.velocity = (1.0, -1.0, 0.0)
    rate = 0.3
    _, _, yaw0 = lp.ap.euler()
    lp.yaw_rate = rate
    lp.run(3.0)
    assert {m.type_mask for m in lp.sent("SET_POSITION_TARGET_LOCAL_NED")[-100:]} == {1031}
    v = lp.ap.state.velocity_ned_mps
    assert float(v[0]) == pytest.approx(1.0, abs=0.3)
    assert float(v[1]) == pytest.approx(-1.0, abs=0.3)
    _, _, yaw1 = lp.ap.euler()
    assert abs(math.remainder(yaw1 - yaw0, math.tau)) > 0.3  # the yaw rate was obeyed
    assert lp.ap.personality.__class__ in (Px4Personality, ArduPilotPersonality)
    assert getattr(lp.ap.personality, "rejected_setpoints", 0) == 0
    lp.mode = SetpointMode.BRAKE_HOLD
    lp.run(4.0)
    assert float(np.linalg.norm(lp.ap.state.velocity_ned_mps)) < 0.2
    assert lp.eng.engaged


_floats = hs.floats(allow_nan=True, allow_infinity=True, width=64)


@given(
    v=hs.tuples(_floats, _floats, _floats),
    a=hs.tuples(_floats, _floats, _floats),
    yaw=_floats,
    rate=_floats,
    mode=hs.sampled_from(list(SetpointMode)),
    t_ms=hs.integers(min_value=0, max_value=2**40),
)
def test_encoder_fields_always_finite(v, a, yaw, rate, mode, t_ms):
    sp = Setpoint(0.0, np.array(v), np.array(a), yaw_rad=yaw, yaw_rate_rps=rate, mode=mode)
    m = setpoint_message(sp, t_ms, 1, 1)
    codec = MavlinkCodec(system_id=1, component_id=191)
    (decoded,) = MavlinkCodec(system_id=2, component_id=1).receive_datagram(codec.send(m))
    fields = [decoded.x, decoded.y, decoded.z, decoded.vx, decoded.vy, decoded.vz]
    fields += [decoded.afx, decoded.afy, decoded.afz, decoded.yaw, decoded.yaw_rate]
    assert all(math.isfinite(f) for f in fields)  # after float32 packing too
    assert decoded.type_mask & 0b111 == 0b111  # position always ignored
    assert decoded.type_mask & 0b1_1111_1000 == 0  # velocity and accel groups whole
    assert abs(decoded.vx) <= 1000
    assert 0 <= decoded.time_boot_ms < 2**32
    if mode is SetpointMode.BRAKE_HOLD:
        assert decoded.type_mask == BRAKE_HOLD_TYPE_MASK
        assert (decoded.vx, decoded.vy, decoded.vz) == (0, 0, 0)


def test_config_rejects_unknown_messages_and_bad_rates():
    with pytest.raises(ValueError, match="not a MAVLink message"):
        EngageConfig(telemetry_rates_hz={"NOPE": 1.0})
    with pytest.raises(ValueError, match="must be in"):
        EngageConfig(telemetry_rates_hz={"ATTITUDE": 0.0})


def test_link_loss_while_engaged_holds_and_comes_back():
    lost = [False]

    def drop(direction: str, msg: MavMessage) -> bool:
        return direction == "down" and lost[0]

    lp = apm(drop=drop)
    lp.run_until(lambda: lp.eng.engaged, 40.0)
    lost[0] = True
    lp.run_until(lambda: lp.eng.state is S.HELD, 4.0)
    assert "link lost (nothing from it for 3 s)" in lp.eng.reason
    assert not lp.eng.should_stream()
    n_req = len(lp.sent("COMMAND_LONG", 511))
    lost[0] = False
    # still in GUIDED, armed, in the air: the companion follows the vehicle's mode again
    lp.run_until(lambda: lp.eng.engaged, 3.0)
    assert len(lp.sent("COMMAND_LONG", 511)) > n_req  # telemetry asked for again


def test_outage_shorter_than_the_link_timeout_keeps_the_link():
    """A 2 s outage just after a HEARTBEAT, and the first HEARTBEAT after it lost too: the
    HEARTBEAT gap (4 s) is over the 3 s link timeout, yet the link is back from the first
    position on and the machine stays engaged (judged by the HEARTBEAT alone, it would have
    held). A 2 s outage alone leaves a gap of up to 3 s and more with 1 Hz heartbeats."""
    cut: list[float] = []  # [start, end] of the outage, then the end of the HEARTBEAT gap

    def drop(direction: str, msg: MavMessage) -> bool:
        if direction != "down" or not cut:
            return False
        start, end, hb_end = cut
        if start <= lp.t < end:
            return True
        return msg.get_type() == "HEARTBEAT" and lp.t < hb_end

    lp = px4(drop=drop)
    lp.run_until(lambda: lp.eng.engaged, 40.0)

    def heartbeats() -> int:
        return sum(m.get_type() == "HEARTBEAT" for m in lp.down)

    n = heartbeats()
    lp.run_until(lambda: heartbeats() > n, 2.0)  # the outage starts just after one
    cut.extend((lp.t, lp.t + 2.0, lp.t + 3.5))
    n = heartbeats()
    lp.run(4.5)
    assert heartbeats() > n  # they came back after the gap
    assert lp.eng.engaged
    assert S.HELD not in lp.states
    assert not any("link lost" in e.text for e in lp.eng.events)
    # the same outage but nothing comes back for 3 s: lost
    cut[:] = (lp.t, lp.t + 3.5, lp.t + 3.5)
    lp.run_until(lambda: lp.eng.state is S.HELD, 3.3)
    assert "link lost" in lp.eng.reason


def test_link_loss_before_engagement_starts_over():
    lost = [False]

    def drop(direction: str, msg: MavMessage) -> bool:
        return direction == "down" and lost[0]

    lp = px4(EngageConfig(), drop)
    lp.run(6.0)
    assert lp.state() is S.WAITING_PILOT
    lost[0] = True
    lp.run(4.0)
    assert lp.state() is S.DISCOVERING
    lost[0] = False
    lp.run(2.0)
    assert lp.state() is S.WAITING_PILOT
    assert S.CONFIGURING in lp.states[3:]
