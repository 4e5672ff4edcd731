"""The ArduPilot personality: what ArduCopter 4.5 does on the wire, seen from a companion or GCS.

Theory of operation
-------------------
States: disarmed / armed, times a Copter flight mode (:data:`MODES`; a fresh boot is in
STABILIZE), times ``land_complete`` (the land detector: on the ground for ``LAND_DETECT_S``;
true at boot), times, in GUIDED, a sub-mode (:class:`GuidedSub`: TakeOff, Pos, VelAccel, Accel,
PosVelAccel) and, in RTL, a stage (:class:`RtlStage`: return, loiter at home, final descent,
land). The EKF is "ready" (position estimate, home and origin set) ``prearm_delay_s`` after boot.

HEARTBEAT: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA, ``base_mode`` = CUSTOM_MODE_ENABLED
| STABILIZE_ENABLED | MANUAL_INPUT_ENABLED, | GUIDED_ENABLED in the navigating modes, |
SAFETY_ARMED when armed (81 STABILIZE disarmed, 89 GUIDED disarmed, 217 GUIDED armed);
``custom_mode`` = the mode number; ``system_status`` STANDBY landed, ACTIVE flying, CRITICAL in
a failsafe. A mode change queues an extra HEARTBEAT on every link at once.

Transitions (the rules ArduCopter keeps; where they are in ArduPilot's repository):

* Mode change: MAV_CMD_DO_SET_MODE (param1 base mode with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
  param2 the mode number) or the SET_MODE message (acked as "command" 11): one COMMAND_ACK. The
  current mode is ACCEPTED and nothing restarts. An unknown number: "No such mode N", FAILED; a
  base mode without the custom flag: DENIED. Disarmed, every mode is accepted (the arming checks
  guard later); armed, a mode that needs a position needs the EKF ("Mode change to GUIDED
  failed: requires position") and AUTO needs a mission (the SITL's is empty: "initialisation
  failed"). The number is truncated to 8 bits, as ``AP_Vehicle::set_mode(uint8_t)`` does.
  (ArduCopter/mode.cpp ``Copter::set_mode``; libraries/GCS_MAVLink/GCS_Common.cpp
  ``_set_mode_common``, ``handle_set_mode``; libraries/AP_Vehicle ``notify_no_such_mode``)
* Arming (MAV_CMD_COMPONENT_ARM_DISARM): FAILED with "PreArm: Need Position Estimate" in a mode
  that needs a position until the EKF is ready -- even forced, it is a mandatory check; "Arm:
  Mode not armable" in RTL, LAND, AUTO, BRAKE unless forced (param2 = 2989). Disarming in the air
  is FAILED (no text) unless param2 = 21196. In SITL: "Arming motors" / "Disarming motors". The
  motors need ``ARMING_DELAY_S`` before anything climbs. The vehicle disarms itself in LAND (and
  RTL's landing) once landed, elsewhere DISARM_DELAY s after landing (or after arming on the
  ground and not taking off). (GCS_Common.cpp ``handle_command_component_arm_disarm``;
  ArduCopter/AP_Arming_Copter.cpp ``mandatory_checks``, ``arm_checks``, ``disarm``;
  ArduCopter/mode_land.cpp; ArduCopter/motors.cpp ``auto_disarm_check``)
* Takeoff (MAV_CMD_NAV_TAKEOFF, param7 = metres above home; COMMAND_INT only in
  MAV_FRAME_GLOBAL_RELATIVE_ALT, else DENIED): FAILED unless armed, landed, in a mode with a
  user takeoff (GUIDED, LOITER, POSHOLD; ALT_HOLD when param3 = 1) and above the vehicle.
  GUIDED climbs in its TakeOff sub-mode and then holds there. (ArduCopter/takeoff.cpp
  ``Mode::do_user_takeoff``; ArduCopter/mode_guided.cpp ``do_user_takeoff_start``)
* GUIDED setpoints (SET_POSITION_TARGET_LOCAL_NED, ignored outside GUIDED): frames LOCAL_NED,
  LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED; a position in all but LOCAL_NED is an offset
  from the vehicle, the BODY frames rotate x/y by its yaw and make a yaw relative. Any bit of a
  type_mask group (position, velocity, acceleration) ignores the whole group, and the groups left
  pick the sub-mode (:data:`SUBMODE_BY_GROUPS`). Anything else -- no group, position with only
  acceleration, another frame, a force setpoint, a velocity that is NaN or above 1000 m/s (and,
  our choice, any non-finite value used) -- silently stops the vehicle (``ModeGuided::init``: a
  zero velocity target) and it holds. Velocity and acceleration targets time out after
  GUID_TIMEOUT: the targets are zeroed, the vehicle brakes and holds (a PosVelAccel target keeps
  its position); a yaw rate stops. Landed, or before a takeoff has lifted the vehicle, a setpoint
  only changes the sub-mode: the vehicle stays on the ground (and a takeoff is abandoned). With
  no yaw in the setpoint and WP_YAW_BEHAVIOR != 0 the nose turns into the direction of travel
  (when the desired speed is above 5 % of WPNAV_SPEED). (ArduCopter/GCS_Mavlink.cpp
  ``handle_message_set_position_target_local_ned``, ``sane_vel_or_acc_vector``;
  ArduCopter/mode_guided.cpp ``*_control_run``, ``get_timeout_ms``; ArduCopter/defines.h masks)
* RTL climbs to max(RTL_ALT, alt + RTL_CLIMB_MIN) -- lowered near home by the RTL_CONE_SLOPE
  cone, never below the current altitude -- returns at RTL_SPEED (0: WPNAV_SPEED), loiters
  RTL_LOIT_TIME above home, then lands, or descends to RTL_ALT_FINAL and holds. LAND descends at
  LAND_SPEED_HIGH (0: WPNAV_SPEED_DN) above LAND_ALT_LOW and at LAND_SPEED below. LOITER,
  POSHOLD and BRAKE stop at their stopping point and hold; STABILIZE and ALT_HOLD airborne hold
  (the SITL has no pilot: sticks centred). (ArduCopter/mode_rtl.cpp ``compute_return_target``;
  ArduCopter/mode.cpp ``land_run_vertical_control``)
* GCS failsafe (FS_GCS_ENABLE != 0, after a heartbeat from SYSID_MYGCS): silence for
  FS_GCS_TIMEOUT -> "GCS Failsafe" and :data:`GCS_FAILSAFE_ACTIONS` (landed: disarm), RTL
  falling back to a LAND that pauses 4 s; contact again -> "GCS Failsafe Cleared".
  (ArduCopter/events.cpp ``failsafe_gcs_check``, ``failsafe_gcs_on_event``)

Telemetry only as asked: a new link gets HEARTBEAT at 1 Hz and nothing else (every SRn_* stream
rate defaults to 0). REQUEST_DATA_STREAM sets a stream group's rate on its link, no ACK
(:data:`STREAM_GROUPS`, ArduCopter's ``STREAM_*_msgs``; interval = 1000 // rate ms, so above
1000 Hz a group stops, as ``get_interval_for_stream`` computes); SET_MESSAGE_INTERVAL one
message's (0 restores the group's rate). When the EKF becomes ready HOME_POSITION and
GPS_GLOBAL_ORIGIN go once to every link, after "EKF3 IMU0/1 is using GPS"; before it
LOCAL_POSITION_NED, HOME_POSITION and GPS_GLOBAL_ORIGIN are unavailable and EKF_STATUS_REPORT
has no horizontal-position flags. POSITION_TARGET_LOCAL_NED (in no stream group: ask for it)
exists only in GUIDED and reports the target in MAV_FRAME_LOCAL_NED with ArduCopter's masks.
STATUSTEXT goes to every link, GCS or not. Parameters are C-cast floats
(PARAM_ENCODE_C_CAST) with ArduCopter's names, types, units (cm, cm/s, ms!) and defaults
(:data:`PARAMETERS`); like ArduPilot, PARAM_SET does not enforce the documented ranges.

Every COMMAND_LONG is answered once; an unknown one MAV_RESULT_UNSUPPORTED.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim_bridge.autopilot.core import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_UNSUPPORTED,
    Autopilot,
    NavMode,
    Personality,
)
from sim_bridge.autopilot.params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    Param,
    ParamStore,
)
from sim_bridge.plant import TargetLocalNed

__all__ = [
    "ARDUPILOT_CAPABILITIES",
    "DATA_STREAMS",
    "FLIGHT_SW_VERSION",
    "GCS_FAILSAFE_ACTIONS",
    "MODES",
    "PARAMETERS",
    "STREAM_GROUPS",
    "SUBMODE_BY_GROUPS",
    "ArduPilotPersonality",
    "CopterMode",
    "GuidedSub",
    "ModeSpec",
    "ParamDef",
    "RtlStage",
    "copter_base_mode",
]

Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)
NAN = math.nan


class CopterMode(enum.IntEnum):
    """ArduCopter's mode numbers (ArduCopter/mode.h ``Mode::Number``), the HEARTBEAT custom_mode."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21
    FLOWHOLD = 22
    FOLLOW = 23
    ZIGZAG = 24
    SYSTEMID = 25
    AUTOROTATE = 26
    AUTO_RTL = 27
    TURTLE = 28


@dataclass(frozen=True, slots=True)
class ModeSpec:
    """What a mode declares of itself (ArduCopter/mode.h and GCS_Mavlink.cpp ``base_mode``)."""

    name: str  # Mode::name(), as the mode-change texts print it
    guided_flag: bool  # base_mode has MAV_MODE_FLAG_GUIDED_ENABLED
    requires_position: bool  # requires_GPS(): no mode change while armed, no arming, without EKF
    armable: bool  # allows_arming(MAVLINK) ("Arm: Mode not armable" otherwise)
    takeoff_nav: bool  # has_user_takeoff(must_navigate=True): NAV_TAKEOFF with param3 = 0
    takeoff_pilot: bool  # has_user_takeoff(must_navigate=False): NAV_TAKEOFF with param3 = 1
    in_guided: bool  # in_guided_mode(): takes SET_POSITION_TARGET_*, has POSITION_TARGET_*
    needs_mission: bool = False  # init fails while armed without a mission (AUTO)


#: The modes this SITL flies. Others that ArduCopter has (ACRO, CIRCLE, SMART_RTL, ...) are
#: refused here as "No such mode N".
MODES: dict[int, ModeSpec] = {
    CopterMode.STABILIZE: ModeSpec("STABILIZE", False, False, True, False, False, False),
    CopterMode.ALT_HOLD: ModeSpec("ALT_HOLD", False, False, True, False, True, False),
    CopterMode.AUTO: ModeSpec("AUTO", True, True, False, False, False, False, needs_mission=True),
    CopterMode.GUIDED: ModeSpec("GUIDED", True, True, True, True, True, True),
    CopterMode.LOITER: ModeSpec("LOITER", True, True, True, True, True, False),
    CopterMode.RTL: ModeSpec("RTL", True, True, False, False, False, False),
    CopterMode.LAND: ModeSpec("LAND", False, False, False, False, False, False),
    CopterMode.POSHOLD: ModeSpec("POSHOLD", True, True, True, True, True, False),
    CopterMode.BRAKE: ModeSpec("BRAKE", True, True, False, False, False, False),
}


def copter_base_mode(mode: int, armed: bool) -> int:
    """HEARTBEAT base_mode as GCS_MAVLINK_Copter::base_mode() builds it."""
    base = (
        mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        | mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        | mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    )
    spec = MODES.get(mode)
    if spec is not None and spec.guided_flag:
        base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
    if armed:
        base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    return int(base)


class GuidedSub(enum.Enum):
    """GUIDED's sub-mode (ArduCopter/mode.h ``ModeGuided::SubMode``; no Angle: no attitude)."""

    TAKEOFF = "TakeOff"
    POS = "Pos"
    VEL_ACCEL = "VelAccel"
    ACCEL = "Accel"
    POS_VEL_ACCEL = "PosVelAccel"


#: (position used, velocity used, acceleration used) -> the sub-mode a setpoint selects; any
#: combination not here stops the vehicle (GCS_Mavlink.cpp, the end of the LOCAL_NED handler).
SUBMODE_BY_GROUPS: dict[tuple[bool, bool, bool], GuidedSub] = {
    (True, True, True): GuidedSub.POS_VEL_ACCEL,
    (True, True, False): GuidedSub.POS_VEL_ACCEL,
    (False, True, True): GuidedSub.VEL_ACCEL,
    (False, True, False): GuidedSub.VEL_ACCEL,
    (False, False, True): GuidedSub.ACCEL,
    (True, False, False): GuidedSub.POS,
}

# SET_POSITION_TARGET type_mask groups: any bit set ignores the group (ArduCopter/defines.h)
POS_IGNORE = 0b111
VEL_IGNORE = 0b111 << 3
ACC_IGNORE = 0b111 << 6
FORCE_SET = 1 << 9
YAW_IGNORE = 1 << 10
YAW_RATE_IGNORE = 1 << 11

#: POSITION_TARGET_LOCAL_NED type_mask per sub-mode (send_position_target_local_ned)
POSITION_TARGET_MASKS: dict[GuidedSub, int] = {
    GuidedSub.TAKEOFF: VEL_IGNORE | ACC_IGNORE | YAW_IGNORE | YAW_RATE_IGNORE,
    GuidedSub.POS: VEL_IGNORE | ACC_IGNORE | YAW_IGNORE | YAW_RATE_IGNORE,
    GuidedSub.POS_VEL_ACCEL: YAW_IGNORE | YAW_RATE_IGNORE,
    GuidedSub.VEL_ACCEL: POS_IGNORE | YAW_IGNORE | YAW_RATE_IGNORE,
    GuidedSub.ACCEL: POS_IGNORE | VEL_IGNORE | YAW_IGNORE | YAW_RATE_IGNORE,
}

SETPOINT_FRAMES = frozenset(
    {
        mav.MAV_FRAME_LOCAL_NED,
        mav.MAV_FRAME_LOCAL_OFFSET_NED,
        mav.MAV_FRAME_BODY_NED,
        mav.MAV_FRAME_BODY_OFFSET_NED,
    }
)
BODY_FRAMES = frozenset({mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED})

#: ArduCopter's stream groups (ArduCopter/GCS_Mavlink.cpp ``STREAM_*_msgs``, 4.5), by MAVLink
#: message name. The SITL builds only some of these; the others are scheduled but never sent,
#: as on a vehicle without that sensor.
STREAM_GROUPS: dict[str, tuple[str, ...]] = {
    "RAW_SENSORS": (
        "RAW_IMU",
        "SCALED_IMU2",
        "SCALED_IMU3",
        "SCALED_PRESSURE",
        "SCALED_PRESSURE2",
        "SCALED_PRESSURE3",
    ),
    "EXTENDED_STATUS": (
        "SYS_STATUS",
        "POWER_STATUS",
        "MCU_STATUS",
        "MEMINFO",
        "MISSION_CURRENT",
        "GPS_RAW_INT",
        "GPS_RTK",
        "GPS2_RAW",
        "GPS2_RTK",
        "NAV_CONTROLLER_OUTPUT",
        "FENCE_STATUS",
        "POSITION_TARGET_GLOBAL_INT",
    ),
    "POSITION": ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    "RC_CHANNELS": ("SERVO_OUTPUT_RAW", "RC_CHANNELS", "RC_CHANNELS_RAW"),
    "EXTRA1": ("ATTITUDE", "SIMSTATE", "AHRS2", "PID_TUNING"),
    "EXTRA2": ("VFR_HUD",),
    "EXTRA3": (
        "AHRS",
        "SYSTEM_TIME",
        "WIND",
        "RANGEFINDER",
        "DISTANCE_SENSOR",
        "TERRAIN_REQUEST",
        "BATTERY_STATUS",
        "GIMBAL_DEVICE_ATTITUDE_STATUS",
        "OPTICAL_FLOW",
        "MAG_CAL_REPORT",
        "MAG_CAL_PROGRESS",
        "EKF_STATUS_REPORT",
        "VIBRATION",
        "RPM",
        "ESC_TELEMETRY_1_TO_4",
        "GENERATOR_STATUS",
        "WINCH_STATUS",
    ),
    "ADSB": ("ADSB_VEHICLE",),
}

#: REQUEST_DATA_STREAM req_stream_id -> the groups it sets (GCS_Common.cpp
#: ``handle_request_data_stream``; ALL is every group but the internal PARAMS one; Copter has
#: no RAW_CONTROLLER messages)
DATA_STREAMS: dict[int, tuple[str, ...]] = {
    mav.MAV_DATA_STREAM_ALL: tuple(STREAM_GROUPS),
    mav.MAV_DATA_STREAM_RAW_SENSORS: ("RAW_SENSORS",),
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: ("EXTENDED_STATUS",),
    mav.MAV_DATA_STREAM_RC_CHANNELS: ("RC_CHANNELS",),
    mav.MAV_DATA_STREAM_RAW_CONTROLLER: (),
    mav.MAV_DATA_STREAM_POSITION: ("POSITION",),
    mav.MAV_DATA_STREAM_EXTRA1: ("EXTRA1",),
    mav.MAV_DATA_STREAM_EXTRA2: ("EXTRA2",),
    mav.MAV_DATA_STREAM_EXTRA3: ("EXTRA3",),
}

_STREAM_IDS: dict[str, tuple[int, ...]] = {
    group: tuple(int(getattr(mav, "MAVLINK_MSG_ID_" + name)) for name in names)
    for group, names in STREAM_GROUPS.items()
}

#: FS_GCS_ENABLE -> the mode the GCS failsafe tries first (a LAND that pauses 4 s if that
#: fails; SmartRTL and AUTO's DO_LAND_START are not modelled, so their fallbacks are taken).
#: An unknown value falls back to RTL, as events.cpp does.
GCS_FAILSAFE_ACTIONS: dict[int, CopterMode] = {
    1: CopterMode.RTL,  # always RTL
    2: CopterMode.RTL,  # continue mission in AUTO (else RTL)
    3: CopterMode.RTL,  # SmartRTL or RTL
    4: CopterMode.LAND,  # SmartRTL or LAND
    5: CopterMode.LAND,  # always LAND
    6: CopterMode.RTL,  # AUTO DO_LAND_START or RTL
    7: CopterMode.BRAKE,  # BRAKE or LAND
}

MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_INT16 = 4
_INT_LIMITS: dict[int, tuple[int, int]] = {
    MAV_PARAM_TYPE_INT8: (-(2**7), 2**7 - 1),
    MAV_PARAM_TYPE_INT16: (-(2**15), 2**15 - 1),
    MAV_PARAM_TYPE_INT32: (-(2**31), 2**31 - 1),
}


@dataclass(frozen=True, slots=True)
class ParamDef:
    """One ArduCopter parameter: name, default, AP_Param type, unit, meaning (and range)."""

    name: str
    default: float
    ptype: int
    units: str
    doc: str


#: The parameters a companion or GCS touches, with ArduCopter 4.5's types, units and
#: defaults (ArduCopter/Parameters.cpp, AC_WPNav, AP_Arming). "Reported" ones have no effect
#: on the SITL.
PARAMETERS: tuple[ParamDef, ...] = (
    ParamDef("SYSID_THISMAV", 1, MAV_PARAM_TYPE_INT16, "", "this system id (reported; 1-255)"),
    ParamDef("SYSID_MYGCS", 255, MAV_PARAM_TYPE_INT16, "", "GCS whose heartbeat feeds FS_GCS"),
    ParamDef("FS_GCS_ENABLE", 0, MAV_PARAM_TYPE_INT8, "", "GCS failsafe action (0 off; 1-7)"),
    ParamDef("FS_GCS_TIMEOUT", 5.0, MAV_PARAM_TYPE_REAL32, "s", "GCS silence to failsafe (2-120)"),
    ParamDef("GUID_TIMEOUT", 3.0, MAV_PARAM_TYPE_REAL32, "s", "guided vel/accel timeout (0.1-5)"),
    ParamDef("WPNAV_SPEED", 1000.0, MAV_PARAM_TYPE_REAL32, "cm/s", "horizontal speed (20-2000)"),
    ParamDef("WPNAV_SPEED_UP", 250.0, MAV_PARAM_TYPE_REAL32, "cm/s", "climb speed (reported)"),
    ParamDef("WPNAV_SPEED_DN", 150.0, MAV_PARAM_TYPE_REAL32, "cm/s", "descent speed (10-500)"),
    ParamDef("WPNAV_ACCEL", 250.0, MAV_PARAM_TYPE_REAL32, "cm/s/s", "horizontal accel (50-500)"),
    ParamDef("WPNAV_RADIUS", 200.0, MAV_PARAM_TYPE_REAL32, "cm", "waypoint radius (reported)"),
    ParamDef("WP_YAW_BEHAVIOR", 2, MAV_PARAM_TYPE_INT8, "", "0 keep yaw, else face travel"),
    ParamDef("PILOT_SPEED_UP", 250, MAV_PARAM_TYPE_INT16, "cm/s", "pilot climb rate (reported)"),
    ParamDef("LAND_SPEED", 50, MAV_PARAM_TYPE_INT16, "cm/s", "final descent speed (30-200)"),
    ParamDef("LAND_SPEED_HIGH", 0, MAV_PARAM_TYPE_INT16, "cm/s", "descent above LAND_ALT_LOW"),
    ParamDef("LAND_ALT_LOW", 1000, MAV_PARAM_TYPE_INT16, "cm", "slow down below (100-10000)"),
    ParamDef("RTL_ALT", 1500, MAV_PARAM_TYPE_INT32, "cm", "return altitude (30-300000)"),
    ParamDef("RTL_ALT_FINAL", 0, MAV_PARAM_TYPE_INT32, "cm", "0 land, else hold this high"),
    ParamDef("RTL_CLIMB_MIN", 0, MAV_PARAM_TYPE_INT16, "cm", "climb at least this (0-3000)"),
    ParamDef("RTL_SPEED", 0, MAV_PARAM_TYPE_INT16, "cm/s", "return speed, 0: WPNAV_SPEED"),
    ParamDef("RTL_LOIT_TIME", 5000, MAV_PARAM_TYPE_INT32, "ms", "loiter above home (0-60000)"),
    ParamDef("RTL_CONE_SLOPE", 3.0, MAV_PARAM_TYPE_REAL32, "", "return cone slope (0.5-10)"),
    ParamDef("DISARM_DELAY", 10, MAV_PARAM_TYPE_INT8, "s", "auto-disarm when landed, 0 off"),
    ParamDef("ARMING_CHECK", 1, MAV_PARAM_TYPE_INT32, "", "pre-arm checks bitmask (reported)"),
    ParamDef("FRAME_CLASS", 1, MAV_PARAM_TYPE_INT8, "", "1 quad (reported)"),
    ParamDef("FRAME_TYPE", 1, MAV_PARAM_TYPE_INT8, "", "1 X (reported)"),
    ParamDef("AHRS_EKF_TYPE", 3, MAV_PARAM_TYPE_INT8, "", "EKF3 (reported)"),
)

FORCE_ARM_MAGIC = 2989  # GCS_MAVLINK::magic_force_arm_value
FORCE_DISARM_MAGIC = 21196  # GCS_MAVLINK::magic_force_disarm_value
#: ArduCopter V4.5.7, an official release: major << 24 | minor << 16 | patch << 8 | type
FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | int(mav.FIRMWARE_VERSION_TYPE_OFFICIAL)
#: GCS_MAVLINK_Copter::capabilities() | GCS_MAVLINK::capabilities() of a SITL build
ARDUPILOT_CAPABILITIES = int(
    mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mav.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    | mav.MAV_PROTOCOL_CAPABILITY_FTP
    | mav.MAV_PROTOCOL_CAPABILITY_COMPASS_CALIBRATION
)

LAND_DETECT_S = 1.0  # LAND_DETECTOR_TRIGGER_SEC: on the ground this long = land_complete
ARMING_DELAY_S = 2.0  # ARMING_DELAY_SEC: motors held at zero after arming
LAND_PAUSE_S = 4.0  # LAND_WITH_DELAY_MS: a failsafe LAND hovers this long first
BRAKE_DECEL_MPS2 = 7.5  # BRAKE_MODE_DECEL_RATE, 750 cm/s/s
TAKEOFF_REACHED_M = 0.3  # takeoff complete within this of its altitude (then hold there)
RTL_ALT_MIN_CM = 200.0  # RTL_ALT_MIN
RTL_ABS_MIN_CLIMB_CM = 250.0  # RTL_ABS_MIN_CLIMB
RTL_MIN_CONE_SLOPE = 0.5  # RTL_MIN_CONE_SLOPE
POS_XY_P = 1.0  # PSC_POSXY_P: desired speed per metre of position error, 1/s
LOOK_AHEAD_FRACTION = 0.05  # yaw follows the desired velocity above this share of WPNAV_SPEED
MAX_SANE_VELOCITY_MPS = 1000.0  # sane_vel_or_acc_vector
EKF_FLAGS_READY = int(
    mav.EKF_ATTITUDE
    | mav.EKF_VELOCITY_HORIZ
    | mav.EKF_VELOCITY_VERT
    | mav.EKF_POS_HORIZ_REL
    | mav.EKF_POS_HORIZ_ABS
    | mav.EKF_POS_VERT_ABS
    | mav.EKF_PRED_POS_HORIZ_REL
    | mav.EKF_PRED_POS_HORIZ_ABS
)
EKF_FLAGS_NO_GPS = int(
    mav.EKF_ATTITUDE | mav.EKF_VELOCITY_VERT | mav.EKF_POS_VERT_ABS | mav.EKF_CONST_POS_MODE
)
SET_MODE_MSG_ID = mav.MAVLINK_MSG_ID_SET_MODE  # the "command" a SET_MODE's COMMAND_ACK carries


class RtlStage(enum.Enum):
    RETURN = "return"  # climb (if lower) and fly home: the navigator's RETURN, phases 0-1
    LOITER = "loiter"  # hover above home for RTL_LOIT_TIME
    FINAL = "final"  # descend to RTL_ALT_FINAL and hold
    LAND = "land"  # land, then disarm


@dataclass(slots=True)
class GuidedTarget:
    """GUIDED's target, as mode_guided.cpp keeps it (NED, SI)."""

    sub: GuidedSub = GuidedSub.VEL_ACCEL
    pos_m: Vec3 = ZERO3
    vel_mps: Vec3 = ZERO3
    acc_mps2: Vec3 = ZERO3
    yaw_rad: float = NAN  # absolute heading to hold; NaN: the default auto-yaw
    yaw_rate_rps: float = NAN
    updated_s: float = -math.inf
    timed_out: bool = False


class _CastParamStore(ParamStore):
    """C-cast parameters that report ArduPilot's own type (INT8/INT16/INT32/REAL32)."""

    def __init__(self, defs: tuple[ParamDef, ...], overrides: dict[str, float]) -> None:
        params: list[Param] = []
        for d in defs:
            value = overrides.get(d.name, d.default)
            if d.ptype == MAV_PARAM_TYPE_REAL32:
                params.append(Param(d.name, float(value), is_int=False))
            else:
                lo, hi = _INT_LIMITS[d.ptype]
                params.append(Param(d.name, int(value), is_int=True, minimum=lo, maximum=hi))
        super().__init__(params, encoding="cast")
        self._types = {d.name: d.ptype for d in defs}

    def wire(self, name: str) -> tuple[float, int]:
        value, _ = super().wire(name)
        return value, self._types[name]


class ArduPilotPersonality(Personality):
    """ArduCopter 4.5 (module docstring). One per :class:`Autopilot`."""

    name = "ardupilot"
    autopilot_type = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    statustext_gcs_only = False

    def __init__(self, ap: Autopilot) -> None:
        super().__init__(ap)
        self.mode = int(CopterMode.STABILIZE)
        self.land_complete = True
        self.ekf_ready = False
        self.guided = GuidedTarget()
        self.takeoff_down_m: float | None = None  # a takeoff in progress: its target z (NED)
        self.rtl_stage = RtlStage.RETURN
        self.failsafe_gcs = False
        self.gcs_seen_s: float | None = None
        self._armed_s = -math.inf
        self._ground_since_s: float | None = 0.0
        self._land_complete_s = 0.0
        self._stage_s = 0.0
        self._land_pause_until_s = -math.inf
        self._heartbeat_due = False

    # -------------------------------------------------------------- config
    def params(self) -> ParamStore:
        return _CastParamStore(PARAMETERS, {"SYSID_THISMAV": self.ap.config.system_id})

    def default_streams(self) -> dict[int, float]:
        return {mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0}  # every SRn_* rate is 0 by default

    def telemetry_builders(self) -> dict[int, Callable[[], Any | None]]:
        return {
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_global_origin,
            mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT: self._ekf_status,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }

    def _p(self, name: str) -> float:
        return float(self.ap.param_store.get(name))

    # ---------------------------------------------------------- identity
    def heartbeat(self) -> Any:
        ap = self.ap
        if self.failsafe_gcs:
            status = mav.MAV_STATE_CRITICAL
        elif self.land_complete:
            status = mav.MAV_STATE_STANDBY
        else:
            status = mav.MAV_STATE_ACTIVE
        return mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_QUADROTOR,
            mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
            copter_base_mode(self.mode, ap.armed),
            int(self.mode),
            status,
            3,
        )

    # ---------------------------------------------------------- messages
    def handle_message(self, link: int, msg: Any) -> None:
        name = msg.get_type()
        if name == "HEARTBEAT":
            if msg.get_srcSystem() == int(self._p("SYSID_MYGCS")):
                self.gcs_seen_s = self.ap.t_s
        elif name == "SET_MODE":
            result = self._set_mode_common(msg.base_mode, msg.custom_mode)
            self.ap.send(
                mav.MAVLink_command_ack_message(
                    SET_MODE_MSG_ID, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
                ),
                link,
            )
        elif name == "REQUEST_DATA_STREAM" and msg.target_component in (
            0,
            self.ap.config.component_id,
        ):
            self._request_data_stream(link, msg)

    def _request_data_stream(self, link: int, msg: Any) -> None:
        if msg.start_stop == 0:
            rate_hz = 0
        elif msg.start_stop == 1:
            rate_hz = int(msg.req_message_rate)
        else:
            return
        interval_ms = 1000 // rate_hz if rate_hz > 0 else 0
        interval_ms = min(interval_ms, 60_000)
        schedule = self.ap.link(link).schedule
        for group in DATA_STREAMS.get(int(msg.req_stream_id), ()):
            for msg_id in _STREAM_IDS[group]:
                if interval_ms > 0:
                    schedule.set_interval_us(msg_id, interval_ms * 1000.0, self.ap.t_s)
                    schedule.defaults[msg_id] = interval_ms / 1000.0  # as the SRn_* param
                else:
                    schedule.set_interval_us(msg_id, -1, self.ap.t_s)
                    schedule.defaults.pop(msg_id, None)

    # ---------------------------------------------------------- modes
    def _set_mode_common(self, base_mode: float, custom_mode: float) -> int:
        base = _uint(base_mode) & 0xFF
        if not base & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MAV_RESULT_DENIED
        ok = self.set_mode(_uint(custom_mode) & 0xFF)
        return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_FAILED

    def set_mode(self, number: int) -> bool:
        """Copter::set_mode: True if the vehicle is now in mode ``number``."""
        ap = self.ap
        if number == self.mode:
            return True
        spec = MODES.get(number)
        if spec is None:
            ap.statustext(mav.MAV_SEVERITY_WARNING, f"No such mode {number}")
            return False
        checks = ap.armed  # disarmed, any mode: the arming checks guard later
        if checks and spec.requires_position and not self.ekf_ready:
            return self._mode_change_failed(spec, "requires position")
        if checks and spec.needs_mission:  # the SITL's mission is always empty
            return self._mode_change_failed(spec, "initialisation failed")
        self.mode = int(number)
        self.takeoff_down_m = None  # exit_mode: takeoff_stop()
        self._land_pause_until_s = -math.inf
        if number == CopterMode.GUIDED:
            self.guided = GuidedTarget()  # ModeGuided::init: VelAccel, zero targets
        elif number == CopterMode.RTL:
            self._rtl_start()
        self._apply_nav(fresh=True)
        self._heartbeat_due = True  # gcs().send_message(MSG_HEARTBEAT)
        return True

    def _mode_change_failed(self, spec: ModeSpec, reason: str) -> bool:
        self.ap.statustext(mav.MAV_SEVERITY_WARNING, f"Mode change to {spec.name} failed: {reason}")
        return False

    def _nav(self, mode: NavMode, *, fresh: bool = False) -> bool:
        """Enter navigator ``mode`` unless already there (``fresh``: always). True if entered."""
        nav = self.ap.nav
        if nav.mode is mode and not fresh:
            return False
        nav.enter(mode, self.ap.state, self.ap.t_s)
        return True

    def _apply_nav(self, *, fresh: bool = False) -> None:
        """Point the navigator at what the mode, the arming and the ground state call for."""
        ap = self.ap
        nav = ap.nav
        if not ap.armed:
            self._nav(NavMode.IDLE)
            return
        if self.takeoff_down_m is not None:
            if ap.t_s - self._armed_s < ARMING_DELAY_S:
                self._nav(NavMode.IDLE)  # the motors are still held (arming delay)
                return
            if self._nav(NavMode.TAKEOFF):
                nav.takeoff_down_m = self.takeoff_down_m
            return
        if self.land_complete:
            self._nav(NavMode.IDLE)  # make_safe_ground_handling: nothing moves on the ground
            return
        m = self.mode
        if m == CopterMode.GUIDED:
            g = self.guided
            if g.sub is GuidedSub.TAKEOFF:
                if self._nav(NavMode.HOLD, fresh=fresh):
                    nav.hold_ned_m = g.pos_m
            else:
                self._nav(NavMode.SETPOINT)
                nav.setpoint = self._guided_setpoint()
        elif m in (CopterMode.LOITER, CopterMode.POSHOLD):
            if self._nav(NavMode.BRAKE, fresh=fresh):
                nav.hold_ned_m = self._stopping_point(self._p("WPNAV_ACCEL") / 100.0)
        elif m == CopterMode.BRAKE:
            if self._nav(NavMode.BRAKE, fresh=fresh):
                nav.hold_ned_m = self._stopping_point(BRAKE_DECEL_MPS2)
        elif m == CopterMode.RTL:
            self._apply_rtl_nav(fresh=fresh)
        elif m == CopterMode.LAND:
            if ap.t_s < self._land_pause_until_s:
                self._nav(NavMode.HOLD, fresh=fresh)
            else:
                self._nav(NavMode.LAND, fresh=fresh)
        else:  # STABILIZE, ALT_HOLD, AUTO: no pilot, no mission: hold
            self._nav(NavMode.HOLD, fresh=fresh)

    def _stopping_point(self, decel_mps2: float) -> Vec3:
        st = self.ap.state
        p, v = st.position_ned_m, st.velocity_ned_mps
        s = 0.5 / max(decel_mps2, 0.1)
        return (
            float(p[0] + v[0] * abs(v[0]) * s),
            float(p[1] + v[1] * abs(v[1]) * s),
            float(p[2] + v[2] * abs(v[2]) * s),
        )

    # ---------------------------------------------------------- RTL
    def _rtl_start(self) -> None:
        """mode_rtl.cpp: the return altitude, the return speed, stage RETURN."""
        ap = self.ap
        nav = ap.nav
        p = ap.state.position_ned_m
        hx, hy, hz = nav.home_ned_m
        curr_cm = -(float(p[2]) - hz) * 100.0
        target_cm = max(0.0, curr_cm + max(0.0, self._p("RTL_CLIMB_MIN")))
        target_cm = max(target_cm, self._p("RTL_ALT"), RTL_ALT_MIN_CM)
        slope = self._p("RTL_CONE_SLOPE")
        if slope >= RTL_MIN_CONE_SLOPE:
            dist_cm = math.hypot(float(p[0]) - hx, float(p[1]) - hy) * 100.0
            cone_cm = max(dist_cm * slope, curr_cm + RTL_ABS_MIN_CLIMB_CM)
            target_cm = max(curr_cm, min(target_cm, cone_cm))
        nav.return_down_m = hz - target_cm / 100.0
        speed_cms = self._p("RTL_SPEED")
        nav.return_speed_mps = (speed_cms if speed_cms > 0 else self._p("WPNAV_SPEED")) / 100.0
        self.rtl_stage = RtlStage.RETURN
        self._stage_s = ap.t_s

    def _apply_rtl_nav(self, *, fresh: bool) -> None:
        nav = self.ap.nav
        hx, hy, hz = nav.home_ned_m
        stage = self.rtl_stage
        if stage is RtlStage.RETURN:
            self._nav(NavMode.RETURN, fresh=fresh)
        elif stage is RtlStage.LOITER:
            if self._nav(NavMode.HOLD, fresh=fresh):
                nav.hold_ned_m = (hx, hy, float(self.ap.state.position_ned_m[2]))
        elif stage is RtlStage.FINAL:
            if self._nav(NavMode.HOLD, fresh=fresh):
                nav.hold_ned_m = (hx, hy, hz - self._p("RTL_ALT_FINAL") / 100.0)
        else:
            self._nav(NavMode.LAND, fresh=fresh)

    def _rtl_stage(self, stage: RtlStage) -> None:
        self.rtl_stage = stage
        self._stage_s = self.ap.t_s
        self._apply_rtl_nav(fresh=True)

    # ---------------------------------------------------------- commands
    def handle_command(self, link: int, msg: Any) -> None:
        ap = self.ap
        cmd = msg.command
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            ap.ack(link, msg, self._set_mode_common(_param(msg, 1), _param(msg, 2)))
        elif cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            ap.ack(link, msg, self._arm_disarm(_param(msg, 1), _param(msg, 2)))
        elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
            ap.ack(link, msg, self._takeoff(msg))
        elif cmd == mav.MAV_CMD_NAV_LAND:
            ap.ack(link, msg, self._mode_result(CopterMode.LAND))
        elif cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            ap.ack(link, msg, self._mode_result(CopterMode.RTL))
        elif cmd == mav.MAV_CMD_NAV_LOITER_UNLIM:
            ap.ack(link, msg, self._mode_result(CopterMode.LOITER))
        elif cmd == mav.MAV_CMD_CONDITION_YAW:
            ap.ack(link, msg, self._condition_yaw(msg))
        else:
            ap.ack(link, msg, MAV_RESULT_UNSUPPORTED)

    def _mode_result(self, mode: CopterMode) -> int:
        return MAV_RESULT_ACCEPTED if self.set_mode(mode) else MAV_RESULT_FAILED

    def _arm_disarm(self, p1: float, p2: float) -> int:
        ap = self.ap
        if p1 == 1.0:
            if ap.armed:
                return MAV_RESULT_ACCEPTED
            spec = MODES[self.mode]
            if spec.requires_position and not self.ekf_ready:  # mandatory, even forced
                ap.statustext(mav.MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate")
                return MAV_RESULT_FAILED
            if p2 != FORCE_ARM_MAGIC and not spec.armable:
                ap.statustext(mav.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")
                return MAV_RESULT_FAILED
            ap.armed = True
            self._armed_s = ap.t_s
            ap.statustext(mav.MAV_SEVERITY_INFO, "Arming motors")
            self._apply_nav(fresh=True)
            return MAV_RESULT_ACCEPTED
        if p1 == 0.0:
            if not ap.armed:
                return MAV_RESULT_ACCEPTED
            if p2 != FORCE_DISARM_MAGIC and not self.land_complete:
                return MAV_RESULT_FAILED  # "do not allow disarm via mavlink if flying"
            self._disarm()
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_UNSUPPORTED

    def _disarm(self) -> None:
        self.ap.armed = False
        self.takeoff_down_m = None
        self.ap.statustext(mav.MAV_SEVERITY_INFO, "Disarming motors")
        self._apply_nav()

    def _takeoff(self, msg: Any) -> int:
        ap = self.ap
        if msg.get_type() == "COMMAND_INT":
            if msg.frame != mav.MAV_FRAME_GLOBAL_RELATIVE_ALT:
                return MAV_RESULT_DENIED
            alt_m = float(msg.z)
        else:
            alt_m = _param(msg, 7)
        spec = MODES[self.mode]
        allowed = spec.takeoff_nav if _param(msg, 3) == 0.0 else spec.takeoff_pilot
        hz = ap.nav.home_ned_m[2]
        curr_alt_m = -(float(ap.state.position_ned_m[2]) - hz)
        if not (ap.armed and self.land_complete and allowed and math.isfinite(alt_m)):
            return MAV_RESULT_FAILED
        if alt_m <= curr_alt_m:  # can't take off downwards
            return MAV_RESULT_FAILED
        self.takeoff_down_m = hz - alt_m
        if self.mode == CopterMode.GUIDED:
            p = ap.state.position_ned_m
            self.guided = GuidedTarget(
                sub=GuidedSub.TAKEOFF, pos_m=(float(p[0]), float(p[1]), self.takeoff_down_m)
            )
        self._apply_nav()
        return MAV_RESULT_ACCEPTED

    def _condition_yaw(self, msg: Any) -> int:
        angle, direction, relative = _param(msg, 1), _param(msg, 3), _param(msg, 4)
        if not (0.0 <= angle <= 360.0 and relative in (0.0, 1.0)):
            return MAV_RESULT_FAILED
        if self.mode == CopterMode.GUIDED and self.guided.sub is not GuidedSub.TAKEOFF:
            _, _, yaw = self.ap.euler()
            if relative == 1.0:
                target = yaw + math.radians(angle if direction >= 0.0 else -angle)
            else:
                target = math.radians(angle)
            self.guided.yaw_rad = math.remainder(target, math.tau)
            self.guided.yaw_rate_rps = NAN
            self._apply_nav()
        return MAV_RESULT_ACCEPTED

    # ---------------------------------------------------------- setpoints
    def handle_setpoint(self, link: int, msg: Any) -> None:  # noqa: ARG002
        ap = self.ap
        if msg.target_component not in (0, ap.config.component_id):
            return
        if not MODES[self.mode].in_guided:
            return
        target = self._decode_setpoint(msg)
        self.takeoff_down_m = None  # any setpoint ends GUIDED's TakeOff sub-mode
        self.guided = target if target is not None else GuidedTarget()  # None: stop
        self.guided.updated_s = ap.t_s
        self._apply_nav()

    def _decode_setpoint(self, msg: Any) -> GuidedTarget | None:
        """The GUIDED target a SET_POSITION_TARGET_LOCAL_NED asks for; None: invalid, stop."""
        frame = msg.coordinate_frame
        if frame not in SETPOINT_FRAMES:
            return None
        mask = msg.type_mask
        use_pos, use_vel, use_acc = (
            not mask & POS_IGNORE,
            not mask & VEL_IGNORE,
            not mask & ACC_IGNORE,
        )
        if mask & FORCE_SET and use_acc:
            return None  # force inputs are not supported
        sub = SUBMODE_BY_GROUPS.get((use_pos, use_vel, use_acc))
        if sub is None:
            return None
        st = self.ap.state
        _, _, yaw_now = self.ap.euler()
        body = frame in BODY_FRAMES
        c, s = math.cos(yaw_now), math.sin(yaw_now)

        def to_ned(v: Vec3) -> Vec3:
            return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]) if body else v

        pos, vel, acc = ZERO3, ZERO3, ZERO3
        if use_pos:
            pos = to_ned((float(msg.x), float(msg.y), float(msg.z)))
            if frame != mav.MAV_FRAME_LOCAL_NED:
                p = st.position_ned_m
                pos = (pos[0] + float(p[0]), pos[1] + float(p[1]), pos[2] + float(p[2]))
        if use_vel:
            vel = (float(msg.vx), float(msg.vy), float(msg.vz))
            if not all(math.isfinite(v) and abs(v) <= MAX_SANE_VELOCITY_MPS for v in vel):
                return None
            vel = to_ned(vel)
        if use_acc:
            acc = to_ned((float(msg.afx), float(msg.afy), float(msg.afz)))
        if not all(math.isfinite(x) for x in (*pos, *acc)):
            return None  # our choice: ArduCopter does not check these
        yaw = NAN if mask & YAW_IGNORE else float(msg.yaw) + (yaw_now if body else 0.0)
        rate = NAN if mask & YAW_RATE_IGNORE else float(msg.yaw_rate)
        if math.isinf(yaw) or math.isinf(rate):
            return None
        return GuidedTarget(sub, pos, vel, acc, yaw_rad=yaw, yaw_rate_rps=rate)

    def _guided_setpoint(self) -> TargetLocalNed:
        """The flight controller's target for GUIDED's current sub-mode target."""
        g = self.guided
        yaw, rate = g.yaw_rad, g.yaw_rate_rps
        if g.sub is GuidedSub.POS:
            return TargetLocalNed(position_m=np.array(g.pos_m), yaw_rad=yaw, yaw_rate_rps=rate)
        if g.sub is GuidedSub.POS_VEL_ACCEL:
            return TargetLocalNed(
                position_m=np.array(g.pos_m),
                velocity_mps=np.array(g.vel_mps),
                accel_mps2=np.array(g.acc_mps2),
                yaw_rad=yaw,
                yaw_rate_rps=rate,
            )
        still = g.vel_mps == ZERO3 and g.acc_mps2 == ZERO3
        if still and math.isnan(yaw) and math.isnan(rate):
            return TargetLocalNed(hold=True)  # zero velocity: brake to a stop and hold there
        if g.sub is GuidedSub.ACCEL and not still:
            return TargetLocalNed(accel_mps2=np.array(g.acc_mps2), yaw_rad=yaw, yaw_rate_rps=rate)
        return TargetLocalNed(
            velocity_mps=np.array(g.vel_mps),
            accel_mps2=np.array(g.acc_mps2),
            yaw_rad=yaw,
            yaw_rate_rps=rate,
        )

    def position_target(self) -> Any | None:
        if not MODES[self.mode].in_guided:
            return None
        g = self.guided
        mask = POSITION_TARGET_MASKS[g.sub]
        pos = ZERO3 if mask & POS_IGNORE else g.pos_m
        vel = ZERO3 if mask & VEL_IGNORE else g.vel_mps
        acc = ZERO3 if mask & ACC_IGNORE else g.acc_mps2
        return mav.MAVLink_position_target_local_ned_message(
            self.ap.time_boot_ms,
            mav.MAV_FRAME_LOCAL_NED,
            mask,
            *pos,
            *vel,
            *acc,
            0.0,
            0.0,
        )

    # ---------------------------------------------------------- each tick
    def update(self, t_s: float) -> None:
        ap = self.ap
        if not self.ekf_ready and t_s >= ap.config.prearm_delay_s:
            self._ekf_becomes_ready()
        if self._heartbeat_due:
            self._heartbeat_due = False
            ap.send(self.heartbeat())
        self._land_detector(t_s)
        if self.takeoff_down_m is not None:
            self._takeoff_progress(t_s)
        if self.mode == CopterMode.GUIDED:
            self._guided_update(t_s)
        elif self.mode == CopterMode.RTL:
            self._rtl_update(t_s)
        elif (
            self.mode == CopterMode.LAND
            and ap.nav.mode is NavMode.HOLD
            and t_s >= self._land_pause_until_s
            and ap.armed
            and not self.land_complete
        ):
            self._apply_nav()  # the failsafe's landing pause is over
        if ap.nav.mode is NavMode.LAND:
            self._land_speed()
        self._auto_disarm(t_s)
        self._gcs_failsafe(t_s)

    def _ekf_becomes_ready(self) -> None:
        ap = self.ap
        self.ekf_ready = True
        for imu in (0, 1):
            ap.statustext(mav.MAV_SEVERITY_INFO, f"EKF3 IMU{imu} is using GPS")
        ap.send(self._home_position())  # AP_AHRS::set_home: MSG_HOME and MSG_ORIGIN to all
        ap.send(self._gps_global_origin())

    def _land_detector(self, t_s: float) -> None:
        ap = self.ap
        if ap.state.landed:
            if self._ground_since_s is None:
                self._ground_since_s = t_s
            if not self.land_complete and t_s - self._ground_since_s >= LAND_DETECT_S:
                self.land_complete = True
                self._land_complete_s = t_s
                self._apply_nav()
        else:
            self._ground_since_s = None
            if self.land_complete and ap.armed:
                self.land_complete = False

    def _takeoff_progress(self, t_s: float) -> None:
        ap = self.ap
        down = self.takeoff_down_m
        if down is None:
            return
        if ap.nav.mode is NavMode.IDLE and t_s - self._armed_s >= ARMING_DELAY_S:
            self._apply_nav()  # the arming delay is over: climb
        if not self.land_complete and float(ap.state.position_ned_m[2]) <= down + TAKEOFF_REACHED_M:
            self.takeoff_down_m = None
            self._apply_nav(fresh=True)  # GUIDED stays in TakeOff, holding its altitude

    def _guided_update(self, t_s: float) -> None:
        ap = self.ap
        g = self.guided
        timeout = max(self._p("GUID_TIMEOUT"), 0.1)
        if not g.timed_out and t_s - g.updated_s > timeout:
            g.timed_out = True
            changed = False
            if g.sub in (GuidedSub.VEL_ACCEL, GuidedSub.ACCEL, GuidedSub.POS_VEL_ACCEL):
                changed = g.vel_mps != ZERO3 or g.acc_mps2 != ZERO3
                g.vel_mps, g.acc_mps2 = ZERO3, ZERO3
            if not math.isnan(g.yaw_rate_rps):  # a yaw rate stops: auto-yaw HOLD
                g.yaw_rad, g.yaw_rate_rps = NAN, NAN
                changed = True
            if changed and ap.nav.mode is NavMode.SETPOINT:
                ap.nav.setpoint = self._guided_setpoint()
        sp = ap.nav.setpoint
        if (
            ap.nav.mode is NavMode.SETPOINT
            and not sp.hold
            and math.isnan(g.yaw_rad)
            and math.isnan(g.yaw_rate_rps)
        ):
            sp.yaw_rad = self._look_ahead_yaw()

    def _look_ahead_yaw(self) -> float:
        """Auto-yaw's default: face the desired velocity when it is fast enough, else hold."""
        if int(self._p("WP_YAW_BEHAVIOR")) == 0:
            return NAN
        g = self.guided
        vx, vy = g.vel_mps[0], g.vel_mps[1]
        if g.sub in (GuidedSub.POS, GuidedSub.POS_VEL_ACCEL):
            p = self.ap.state.position_ned_m
            vx += POS_XY_P * (g.pos_m[0] - float(p[0]))
            vy += POS_XY_P * (g.pos_m[1] - float(p[1]))
        if math.hypot(vx, vy) > LOOK_AHEAD_FRACTION * self._p("WPNAV_SPEED") / 100.0:
            return math.atan2(vy, vx)
        return NAN

    def _rtl_update(self, t_s: float) -> None:
        ap = self.ap
        if not ap.armed or self.land_complete:
            return
        stage = self.rtl_stage
        if stage is RtlStage.RETURN and ap.nav.mode is NavMode.RETURN and ap.nav.return_phase == 2:
            self._rtl_stage(RtlStage.LOITER)
        elif stage is RtlStage.LOITER and t_s - self._stage_s >= self._p("RTL_LOIT_TIME") / 1000.0:
            final = self._p("RTL_ALT_FINAL")
            self._rtl_stage(RtlStage.FINAL if final > 0 else RtlStage.LAND)

    def _land_speed(self) -> None:
        """land_run_vertical_control: fast above LAND_ALT_LOW, LAND_SPEED below (m/s)."""
        nav = self.ap.nav
        alt_cm = -(float(self.ap.state.position_ned_m[2]) - nav.home_ned_m[2]) * 100.0
        slow = abs(self._p("LAND_SPEED"))
        if alt_cm > max(self._p("LAND_ALT_LOW"), 100.0):
            high = self._p("LAND_SPEED_HIGH")
            fast = high if high > 0 else self._p("WPNAV_SPEED_DN")
            nav.land_speed_mps = max(fast, slow) / 100.0
        else:
            nav.land_speed_mps = slow / 100.0

    def _auto_disarm(self, t_s: float) -> None:
        ap = self.ap
        if not ap.armed or not self.land_complete or self.takeoff_down_m is not None:
            return
        landing = self.mode == CopterMode.LAND or (
            self.mode == CopterMode.RTL and self.rtl_stage is RtlStage.LAND
        )
        if landing:
            self._disarm()  # "disarm when the landing detector says we've landed"
            return
        delay = self._p("DISARM_DELAY")
        if delay > 0 and t_s - max(self._armed_s, self._land_complete_s) >= delay:
            self._disarm()

    def _gcs_failsafe(self, t_s: float) -> None:
        action = int(self._p("FS_GCS_ENABLE"))
        if action == 0 or self.gcs_seen_s is None:
            return
        lost = t_s - self.gcs_seen_s > self._p("FS_GCS_TIMEOUT")
        if not lost and self.failsafe_gcs:
            self.failsafe_gcs = False
            self.ap.statustext(mav.MAV_SEVERITY_WARNING, "GCS Failsafe Cleared")
        elif lost and not self.failsafe_gcs:
            self.failsafe_gcs = True
            self._gcs_failsafe_on(action)

    def _gcs_failsafe_on(self, action: int) -> None:
        ap = self.ap
        if not ap.armed:
            ap.statustext(mav.MAV_SEVERITY_WARNING, "GCS Failsafe")
            return
        if self.land_complete:
            self._disarm()
            ap.statustext(mav.MAV_SEVERITY_WARNING, "GCS Failsafe - Disarming")
            return
        ap.statustext(mav.MAV_SEVERITY_WARNING, "GCS Failsafe")
        choice = GCS_FAILSAFE_ACTIONS.get(action, CopterMode.RTL)
        if choice != CopterMode.LAND and self.set_mode(choice):
            return
        if self.set_mode(CopterMode.LAND):  # set_mode_land_with_pause
            self._land_pause_until_s = ap.t_s + LAND_PAUSE_S
            self._apply_nav(fresh=True)

    # ---------------------------------------------------------- telemetry
    def _local_position(self) -> Any | None:
        return self.ap.local_position() if self.ekf_ready else None  # no EKF origin yet

    def _home_position(self) -> Any | None:
        return self.ap.home_position() if self.ekf_ready else None

    def _gps_global_origin(self) -> Any | None:
        if not self.ekf_ready:
            return None
        h = self.ap.config.home
        return mav.MAVLink_gps_global_origin_message(
            round(h.latitude_deg * 1e7),
            round(h.longitude_deg * 1e7),
            round(h.altitude_amsl_m * 1000),
            int(self.ap.t_s * 1e6),
        )

    def _ekf_status(self) -> Any:
        flags = EKF_FLAGS_READY if self.ekf_ready else EKF_FLAGS_NO_GPS
        return mav.MAVLink_ekf_status_report_message(flags, 0.02, 0.02, 0.02, 0.02, 0.0, 0.0)

    def _extended_sys_state(self) -> Any:
        """GCS_MAVLINK_Copter::landed_state(): from land_complete and the mode."""
        nav = self.ap.nav.mode
        if self.land_complete:
            landed = mav.MAV_LANDED_STATE_ON_GROUND
        elif nav is NavMode.LAND:
            landed = mav.MAV_LANDED_STATE_LANDING
        elif nav is NavMode.TAKEOFF:
            landed = mav.MAV_LANDED_STATE_TAKEOFF
        else:
            landed = mav.MAV_LANDED_STATE_IN_AIR
        return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, landed)

    def _autopilot_version(self) -> Any:
        return mav.MAVLink_autopilot_version_message(
            ARDUPILOT_CAPABILITIES,
            FLIGHT_SW_VERSION,
            0,
            0,
            0,
            bytes(8),
            bytes(8),
            bytes(8),
            0,
            0,
            0,
            bytes(18),
        )


def _param(msg: Any, index: int) -> float:
    """COMMAND_LONG param1..7, or COMMAND_INT param1..4 and x, y, z; NaN if not a number."""
    if msg.get_type() == "COMMAND_INT" and index > 4:
        raw = (msg.x, msg.y, msg.z)[index - 5]
    else:
        raw = getattr(msg, f"param{index}")
    try:
        return float(raw)
    except (TypeError, ValueError):
        return NAN


def _uint(x: float) -> int:
    """A float cast to an unsigned C integer (NaN and negatives as 0, for determinism)."""
    return int(x) if math.isfinite(x) and x > 0 else 0
