"""The PX4 personality: what PX4 v1.17 does on the wire, as seen from a companion or GCS.

Theory of operation
-------------------
States: disarmed / armed, times a navigation state ``(main_mode, sub_mode)``:
POSCTL (3), AUTO (4) with LOITER (3), TAKEOFF (2), LAND (6), RTL (5), and OFFBOARD (6).
HEARTBEAT: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base_mode 29 disarmed / 157 armed,
``custom_mode = main_mode << 16 | sub_mode << 24`` (OFFBOARD 393216, AUTO.RTL 84148224).

Transitions (the rules PX4's commander keeps, as seen on a real v1.17 SIH here):

* DO_SET_MODE: the MAVLink receiver ACKs ACCEPTED at once, then the commander answers
  with the real result (two COMMAND_ACKs). Switching to OFFBOARD while armed needs a
  setpoint younger than COM_OF_LOSS_T (else TEMPORARILY_REJECTED and "Switching to
  Offboard is currently not available"); disarmed it is accepted without setpoints.
* ARM: denied before the pre-arm checks pass (``prearm_delay_s`` after boot), and in
  OFFBOARD without a fresh setpoint ("Arming denied: Resolve system health failures
  first"). param2 = 21196 forces. DISARM in the air is denied unless forced. The vehicle
  disarms itself COM_DISARM_LAND seconds after touching down.
* NAV_TAKEOFF (to MIS_TAKEOFF_ALT, or param7 AMSL), NAV_LAND, NAV_RETURN_TO_LAUNCH: AUTO
  sub-modes; a takeoff that reached its altitude continues in AUTO.LOITER.
* SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED or MAV_FRAME_BODY_NED: any valid
  one is proof of life for the offboard gate; it is executed only in OFFBOARD. Other
  frames, force setpoints and non-finite values are rejected with a STATUSTEXT.
* Offboard loss: in OFFBOARD, no setpoint for COM_OF_LOSS_T -> "Failsafe activated" and,
  with no RC link, AUTO.RTL.

Unknown commands are answered MAV_RESULT_UNSUPPORTED.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim_bridge.autopilot.core import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    Autopilot,
    NavMode,
    Personality,
)
from sim_bridge.autopilot.params import Param, ParamStore
from sim_bridge.plant import TargetLocalNed

__all__ = [
    "MAIN_AUTO",
    "MAIN_OFFBOARD",
    "MAIN_POSCTL",
    "SUB_LAND",
    "SUB_LOITER",
    "SUB_RTL",
    "SUB_TAKEOFF",
    "Px4Personality",
    "px4_custom_mode",
]

MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_ACRO = 5
MAIN_OFFBOARD = 6
MAIN_STABILIZED = 7
SUB_READY = 1
SUB_TAKEOFF = 2
SUB_LOITER = 3
SUB_MISSION = 4
SUB_RTL = 5
SUB_LAND = 6

FORCE_MAGIC = 21196
BASE_MODE_DISARMED = 29
BASE_MODE_ARMED = 157

# SET_POSITION_TARGET type_mask bits
POS_IGNORE = 0b111
VEL_IGNORE = 0b111 << 3
ACC_IGNORE = 0b111 << 6
FORCE_SET = 1 << 9
YAW_IGNORE = 1 << 10
YAW_RATE_IGNORE = 1 << 11

FRAME_LOCAL_NED = mav.MAV_FRAME_LOCAL_NED
FRAME_BODY_NED = mav.MAV_FRAME_BODY_NED


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


class Px4Personality(Personality):
    name = "px4"
    autopilot_type = mav.MAV_AUTOPILOT_PX4

    def __init__(self, ap: Autopilot) -> None:
        super().__init__(ap)
        self.main = MAIN_POSCTL
        self.sub = 0
        self.last_setpoint_s = -math.inf
        self.setpoint: TargetLocalNed | None = None
        self.setpoint_msg: Any | None = None
        self.landed_since_s: float | None = None
        self.failsafe = False
        self.rejected_setpoints = 0

    # -------------------------------------------------------------- config
    def params(self) -> ParamStore:
        return ParamStore(
            [
                Param("COM_OF_LOSS_T", 1.0, is_int=False, minimum=0.0, maximum=60.0),
                Param("COM_OBL_RC_ACT", 0, is_int=True, minimum=0, maximum=7),
                Param("COM_DISARM_LAND", 2.0, is_int=False, minimum=-1.0, maximum=20.0),
                Param("COM_RC_IN_MODE", 4, is_int=True, minimum=0, maximum=4),
                Param("NAV_DLL_ACT", 0, is_int=True, minimum=0, maximum=6),
                Param("MIS_TAKEOFF_ALT", 2.5, is_int=False, minimum=0.0, maximum=100.0),
                Param("RTL_RETURN_ALT", 30.0, is_int=False, minimum=0.0, maximum=150.0),
                Param("MPC_LAND_SPEED", 0.7, is_int=False, minimum=0.2, maximum=3.0),
                Param("MPC_XY_CRUISE", 5.0, is_int=False, minimum=1.0, maximum=20.0),
                Param("MPC_XY_VEL_MAX", 12.0, is_int=False, minimum=0.0, maximum=20.0),
                Param("MPC_Z_VEL_MAX_UP", 3.0, is_int=False, minimum=0.5, maximum=8.0),
                Param("MPC_Z_VEL_MAX_DN", 1.5, is_int=False, minimum=0.5, maximum=4.0),
                Param("MPC_TILTMAX_AIR", 45.0, is_int=False, minimum=20.0, maximum=89.0),
                Param("MAV_SYS_ID", self.ap.config.system_id, is_int=True, minimum=1, maximum=255),
                Param("SYS_AUTOSTART", 10040, is_int=True),
                Param("CAL_ACC0_ID", 1310988, is_int=True),
                Param("CAL_GYRO0_ID", 1310988, is_int=True),
                Param("CAL_MAG0_ID", 197388, is_int=True),
            ],
            encoding="bytewise",
        )

    def default_streams(self) -> dict[int, float]:
        return {
            mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
            mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
            mav.MAVLINK_MSG_ID_ATTITUDE: 0.05,
            mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.05,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
            mav.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
            mav.MAVLINK_MSG_ID_VFR_HUD: 0.25,
            mav.MAVLINK_MSG_ID_ALTITUDE: 0.1,
            mav.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 0.1,
            mav.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
            mav.MAVLINK_MSG_ID_BATTERY_STATUS: 2.0,
            mav.MAVLINK_MSG_ID_WIND_COV: 1.0,
            mav.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
        }

    def flight_sw_version(self) -> int:
        return (1 << 24) | (17 << 16) | (0 << 8) | 0xFF  # v1.17.0, official release

    # ---------------------------------------------------------- identity
    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(self.main, self.sub)

    def heartbeat(self) -> Any:
        ap = self.ap
        state = mav.MAV_STATE_ACTIVE if ap.armed else mav.MAV_STATE_STANDBY
        return mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_QUADROTOR,
            mav.MAV_AUTOPILOT_PX4,
            BASE_MODE_ARMED if ap.armed else BASE_MODE_DISARMED,
            self.custom_mode,
            state,
            3,
        )

    # ---------------------------------------------------------- helpers
    def _offboard_fresh(self) -> bool:
        loss_t = float(self.ap.param_store.get("COM_OF_LOSS_T"))
        return self.ap.t_s - self.last_setpoint_s <= loss_t

    def _prearm_ok(self) -> bool:
        return self.ap.t_s >= self.ap.config.prearm_delay_s

    def set_mode(self, main: int, sub: int = 0) -> None:
        ap = self.ap
        self.main, self.sub = main, sub
        st = ap.state
        nav = ap.nav
        nav.return_down_m = -float(ap.param_store.get("RTL_RETURN_ALT"))
        nav.land_speed_mps = float(ap.param_store.get("MPC_LAND_SPEED"))
        nav.return_speed_mps = float(ap.param_store.get("MPC_XY_CRUISE"))
        if main == MAIN_OFFBOARD:
            nav.enter(NavMode.SETPOINT, st, ap.t_s)
            nav.setpoint = self.setpoint or TargetLocalNed(hold=True)
        elif main == MAIN_AUTO and sub == SUB_TAKEOFF:
            nav.enter(NavMode.TAKEOFF, st, ap.t_s)
            nav.takeoff_down_m = float(st.position_ned_m[2]) - float(
                ap.param_store.get("MIS_TAKEOFF_ALT")
            )
        elif main == MAIN_AUTO and sub == SUB_LAND:
            nav.enter(NavMode.LAND, st, ap.t_s)
        elif main == MAIN_AUTO and sub == SUB_RTL:
            nav.enter(NavMode.RETURN, st, ap.t_s)
        else:
            nav.enter(NavMode.IDLE if st.landed else NavMode.HOLD, st, ap.t_s)

    def _arm(self, arm: bool, force: bool) -> int:
        ap = self.ap
        if arm:
            if ap.armed:
                return MAV_RESULT_ACCEPTED
            if not force and not self._prearm_ok():
                ap.statustext(
                    mav.MAV_SEVERITY_CRITICAL, "Arming denied: Resolve system health failures first"
                )
                return MAV_RESULT_TEMPORARILY_REJECTED
            if not force and self.main == MAIN_OFFBOARD and not self._offboard_fresh():
                ap.statustext(
                    mav.MAV_SEVERITY_CRITICAL, "Arming denied: Resolve system health failures first"
                )
                return MAV_RESULT_TEMPORARILY_REJECTED
            ap.armed = True
            self.landed_since_s = ap.t_s if ap.state.landed else None
            ap.statustext(mav.MAV_SEVERITY_INFO, "Armed by external command")
            if self.main != MAIN_OFFBOARD:
                ap.nav.enter(NavMode.IDLE if ap.state.landed else NavMode.HOLD, ap.state, ap.t_s)
            return MAV_RESULT_ACCEPTED
        if not ap.armed:
            return MAV_RESULT_ACCEPTED
        if not force and not ap.state.landed:
            ap.statustext(mav.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return MAV_RESULT_TEMPORARILY_REJECTED
        self._disarm("Disarmed by external command")
        return MAV_RESULT_ACCEPTED

    def _disarm(self, why: str) -> None:
        ap = self.ap
        ap.armed = False
        self.failsafe = False
        ap.statustext(mav.MAV_SEVERITY_INFO, why)
        if self.main == MAIN_AUTO and self.sub in (SUB_LAND, SUB_RTL, SUB_TAKEOFF):
            self.main, self.sub = MAIN_AUTO, SUB_LOITER
        ap.nav.enter(NavMode.IDLE, ap.state, ap.t_s)

    # ---------------------------------------------------------- commands
    def handle_command(self, link: int, msg: Any) -> None:
        ap = self.ap
        cmd = msg.command
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            # the MAVLink receiver's immediate ACK, then the commander's real answer
            ap.ack(link, msg, MAV_RESULT_ACCEPTED)
            ap.ack(link, msg, self._set_mode_command(msg))
        elif cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = msg.param1 > 0.5
            force = _f(msg.param2) == FORCE_MAGIC
            ap.ack(link, msg, self._arm(arm, force))
        elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
            if not ap.armed:
                ap.statustext(mav.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
                ap.ack(link, msg, MAV_RESULT_TEMPORARILY_REJECTED)
                return
            self.set_mode(MAIN_AUTO, SUB_TAKEOFF)
            alt = _f(msg.param7)
            if math.isfinite(alt):
                ap.nav.takeoff_down_m = -(alt - ap.config.home.altitude_amsl_m)
            ap.ack(link, msg, MAV_RESULT_ACCEPTED)
        elif cmd == mav.MAV_CMD_NAV_LAND:
            self.set_mode(MAIN_AUTO, SUB_LAND)
            ap.ack(link, msg, MAV_RESULT_ACCEPTED)
        elif cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self.set_mode(MAIN_AUTO, SUB_RTL)
            ap.ack(link, msg, MAV_RESULT_ACCEPTED)
        else:
            ap.ack(link, msg, MAV_RESULT_UNSUPPORTED)

    def _set_mode_command(self, msg: Any) -> int:
        ap = self.ap
        p1 = int(_f(msg.param1)) & 0xFF if math.isfinite(_f(msg.param1)) else 0
        if not p1 & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MAV_RESULT_UNSUPPORTED
        main = int(_f(msg.param2)) & 0xFF if math.isfinite(_f(msg.param2)) else -1
        sub = int(_f(msg.param3)) & 0xFF if math.isfinite(_f(msg.param3)) else 0
        if main == MAIN_OFFBOARD:
            if ap.armed and not self._offboard_fresh():
                ap.statustext(
                    mav.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available"
                )
                return MAV_RESULT_TEMPORARILY_REJECTED
            self.set_mode(MAIN_OFFBOARD)
            return MAV_RESULT_ACCEPTED
        if main == MAIN_POSCTL:
            self.set_mode(MAIN_POSCTL)
            return MAV_RESULT_ACCEPTED
        if main == MAIN_AUTO and sub in (SUB_LOITER, SUB_RTL, SUB_LAND, SUB_TAKEOFF):
            if sub == SUB_TAKEOFF and not ap.armed:
                return MAV_RESULT_TEMPORARILY_REJECTED
            self.set_mode(MAIN_AUTO, sub)
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_TEMPORARILY_REJECTED

    # ---------------------------------------------------------- setpoints
    def handle_setpoint(self, link: int, msg: Any) -> None:  # noqa: ARG002
        ap = self.ap
        if msg.target_component not in (0, ap.config.component_id):
            return
        frame = msg.coordinate_frame
        if frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
            self._reject(f"SET_POSITION_TARGET_LOCAL_NED frame {frame} unsupported")
            return
        mask = msg.type_mask
        if mask & FORCE_SET and (mask & ACC_IGNORE) != ACC_IGNORE:
            self._reject("SET_POSITION_TARGET_LOCAL_NED force not supported")
            return
        nan = math.nan
        pos = [
            nan if mask & 1 else float(msg.x),
            nan if mask & 2 else float(msg.y),
            nan if mask & 4 else float(msg.z),
        ]
        vel = [
            nan if mask & 8 else float(msg.vx),
            nan if mask & 16 else float(msg.vy),
            nan if mask & 32 else float(msg.vz),
        ]
        acc = [
            nan if mask & 64 else float(msg.afx),
            nan if mask & 128 else float(msg.afy),
            nan if mask & 256 else float(msg.afz),
        ]
        yaw = nan if mask & YAW_IGNORE else float(msg.yaw)
        yaw_rate = nan if mask & YAW_RATE_IGNORE else float(msg.yaw_rate)
        isnan = math.isnan
        used = [v for v in (*pos, *vel, *acc) if not isnan(v)]
        if any(math.isinf(v) for v in used) or math.isinf(yaw) or math.isinf(yaw_rate):
            self._reject("SET_POSITION_TARGET_LOCAL_NED non-finite value")
            return
        if not used:
            return  # nothing PX4 can control: not proof of life
        if frame == FRAME_BODY_NED:
            # body-aligned (x forward, y right, z down), rotated by the vehicle's yaw
            _, _, psi = ap.euler()
            c, s = math.cos(psi), math.sin(psi)

            def rot(v: list[float]) -> list[float]:
                if math.isnan(v[0]) or math.isnan(v[1]):
                    return v
                return [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]

            p = ap.state.position_ned_m
            body_pos = rot(pos)
            pos = [
                float(p[i]) + body_pos[i] if not math.isnan(body_pos[i]) else math.nan
                for i in range(3)
            ]
            vel, acc = rot(vel), rot(acc)
            if not math.isnan(yaw):
                yaw += psi
        self.setpoint = TargetLocalNed(
            position_m=np.array(pos),
            velocity_mps=np.array(vel),
            accel_mps2=np.array(acc),
            yaw_rad=yaw,
            yaw_rate_rps=yaw_rate,
        )
        self.setpoint_msg = msg
        self.last_setpoint_s = ap.t_s
        if self.main == MAIN_OFFBOARD and ap.nav.mode is NavMode.SETPOINT:
            ap.nav.setpoint = self.setpoint

    def _reject(self, text: str) -> None:
        self.rejected_setpoints += 1
        self.ap.statustext(mav.MAV_SEVERITY_ERROR, text)

    def position_target(self) -> Any | None:
        if self.main != MAIN_OFFBOARD or self.setpoint_msg is None:
            return None
        m = self.setpoint_msg
        return mav.MAVLink_position_target_local_ned_message(
            self.ap.time_boot_ms,
            m.coordinate_frame,
            m.type_mask,
            m.x,
            m.y,
            m.z,
            m.vx,
            m.vy,
            m.vz,
            m.afx,
            m.afy,
            m.afz,
            m.yaw,
            m.yaw_rate,
        )

    # ---------------------------------------------------------- each tick
    def update(self, t_s: float) -> None:
        ap = self.ap
        st = ap.state
        if self.main == MAIN_OFFBOARD and ap.armed and not self._offboard_fresh():
            # offboard loss: PX4 v1.17 with no RC link returns to launch
            ap.statustext(mav.MAV_SEVERITY_CRITICAL, "Failsafe activated")
            self.failsafe = True
            self.set_mode(MAIN_AUTO, SUB_RTL)
        nav = ap.nav
        if nav.mode is NavMode.TAKEOFF and float(st.position_ned_m[2]) <= nav.takeoff_down_m + 0.3:
            self.set_mode(MAIN_AUTO, SUB_LOITER)
        # auto-disarm COM_DISARM_LAND seconds after touching down in LAND or RTL
        if ap.armed and st.landed and nav.mode in (NavMode.LAND, NavMode.RETURN):
            if self.landed_since_s is None:
                self.landed_since_s = t_s
            delay = float(ap.param_store.get("COM_DISARM_LAND"))
            if delay >= 0 and t_s - self.landed_since_s >= delay:
                self._disarm("Disarmed by landing")
        else:
            self.landed_since_s = None


def _f(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan
