"""Setpoint encoding, pure: a planner :class:`~companion.planner.types.Setpoint` to MAVLink.

Theory of operation
-------------------
:func:`setpoint_message` turns one setpoint into one ``SET_POSITION_TARGET_LOCAL_NED`` that
PX4 (OFFBOARD) and ArduPilot (GUIDED) both execute. It reads no clock and keeps no state: the
engagement machine (:mod:`companion.link.engage`) decides *whether* a setpoint goes out, this
module only *what* goes out.

Rules this file keeps:

* Frame MAV_FRAME_LOCAL_NED; velocity + acceleration commanded, position always ignored.
* The type mask keeps the velocity and acceleration groups whole (ArduPilot ignores a group
  when any of its bits is set; PX4 reads each axis). Yaw is commanded only when finite
  (wrapped into [-pi, pi]), yaw rate only when finite and within 100 rad/s.
* Every field that goes out is finite: a BRAKE_HOLD setpoint, or one whose velocity or
  acceleration is non-finite or absurd, becomes brake and hold (zero velocity, zero
  acceleration, :data:`BRAKE_HOLD_TYPE_MASK`).
* ``time_boot_ms`` is the vehicle time of the position the setpoint was planned from (the
  lockstep handshake of sim-bridge), wrapped to uint32.
"""

from __future__ import annotations

import math
from typing import Final

from companion.link.codec import MavMessage, build_message, dialect
from companion.planner.types import Setpoint, SetpointMode

__all__ = [
    "BRAKE_HOLD_TYPE_MASK",
    "TYPE_MASK_POSITION_IGNORE",
    "setpoint_message",
]

_D = dialect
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
