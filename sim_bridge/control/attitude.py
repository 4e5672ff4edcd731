"""Attitude: thrust vector + yaw -> attitude setpoint; quaternion P loop -> body rates.

Frames: ``q = (w, x, y, z)`` rotates body FRD into NED (``v_ned = R(q) v_frd``).

Setpoint (:func:`attitude_from_thrust`): the body z axis points along ``-F / |F|`` (thrust
pushes along body -z); the body x axis is the heading ``yaw`` projected into the plane
normal to body z (``x_b = y_c x z_b`` with ``y_c = (-sin yaw, cos yaw, 0)``), as PX4's
``bodyzToAttitude`` does.

Control law (:class:`AttitudeController`, after Brescianini, Hehn & D'Andrea 2013, the law
PX4's ``AttitudeControl`` uses): the tilt error is corrected first and the yaw error only
with the weight ``w = kp_yaw / kp_roll_pitch`` (yaw authority is weak on a multicopter):

1. ``q_red``: the shortest world-frame rotation that takes the current body z onto the
   desired one, applied to ``q`` (the desired tilt with the current yaw);
2. the remaining rotation about body z, ``q_mix = q_red^-1 q_d``, is shrunk by ``w``;
3. ``q_e = q^-1 q_red q_mix_w`` and ``rate_sp = 2 kp sign(q_e.w) q_e.xyz``, so a small
   error of angle ``e`` gives a rate ``kp e`` about its axis (``kp w = kp_yaw`` in yaw);
4. a yaw-rate feed-forward about world down is added in body axes (``R^T e_z r``) and each
   axis is limited.
"""

from __future__ import annotations

import math

from sim_bridge.control.config import AttitudeGains

__all__ = ["AttitudeController", "attitude_from_thrust"]


def attitude_from_thrust(
    fx: float, fy: float, fz: float, yaw_rad: float
) -> tuple[float, float, float, float]:
    """Attitude ``(w, x, y, z)`` whose body -z is along the thrust ``F`` (NED) at ``yaw``."""
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    if n < 1e-9:
        zx, zy, zz = 0.0, 0.0, 1.0
    else:
        zx, zy, zz = -fx / n, -fy / n, -fz / n
    sy = math.sin(yaw_rad)
    cy = math.cos(yaw_rad)
    # x_b = y_c x z_b, y_c = (-sy, cy, 0)
    xx = cy * zz
    xy = sy * zz
    xz = -sy * zy - cy * zx
    nx = math.sqrt(xx * xx + xy * xy + xz * xz)
    if nx < 1e-9:  # body z horizontal and along the heading: any x normal to it will do
        xx, xy, xz = 0.0, 0.0, 1.0
    else:
        xx, xy, xz = xx / nx, xy / nx, xz / nx
    # y_b = z_b x x_b
    yx = zy * xz - zz * xy
    yy = zz * xx - zx * xz
    yz = zx * xy - zy * xx
    return rotation_to_quaternion(xx, yx, zx, xy, yy, zy, xz, yz, zz)


def rotation_to_quaternion(
    r11: float,
    r12: float,
    r13: float,
    r21: float,
    r22: float,
    r23: float,
    r31: float,
    r32: float,
    r33: float,
) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)``, ``w >= 0``, of a rotation matrix (Shepperd's method)."""
    tr = r11 + r22 + r33
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (r32 - r23) / s, (r13 - r31) / s, (r21 - r12) / s
    elif r11 > r22 and r11 > r33:
        s = 2.0 * math.sqrt(1.0 + r11 - r22 - r33)
        w, x, y, z = (r32 - r23) / s, 0.25 * s, (r12 + r21) / s, (r13 + r31) / s
    elif r22 > r33:
        s = 2.0 * math.sqrt(1.0 + r22 - r11 - r33)
        w, x, y, z = (r13 - r31) / s, (r12 + r21) / s, 0.25 * s, (r23 + r32) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r33 - r11 - r22)
        w, x, y, z = (r21 - r12) / s, (r13 + r31) / s, (r23 + r32) / s, 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


class AttitudeController:
    """Tilt-prioritised quaternion P controller (module docstring); runs at the inner rate."""

    __slots__ = (
        "_dw",
        "_dx",
        "_dy",
        "_dz",
        "_ezx",
        "_ezy",
        "_ezz",
        "_kp",
        "_max_rp",
        "_max_yaw",
        "_w",
        "_yaw_rate_ff",
    )

    def __init__(self, gains: AttitudeGains) -> None:
        self._kp = gains.kp_roll_pitch_per_s
        self._w = min(1.0, max(0.0, gains.kp_yaw_per_s / gains.kp_roll_pitch_per_s))
        self._max_rp = gains.max_rate_roll_pitch_rps
        self._max_yaw = gains.max_rate_yaw_rps
        self.set_setpoint((1.0, 0.0, 0.0, 0.0), 0.0)

    def set_setpoint(self, q_sp: tuple[float, float, float, float], yaw_rate_ff_rps: float) -> None:
        """Desired attitude (unit quaternion) and yaw-rate feed-forward about world down."""
        w, x, y, z = q_sp
        self._dw, self._dx, self._dy, self._dz = w, x, y, z
        # desired body z in NED: third column of R(q_sp)
        self._ezx = 2.0 * (x * z + w * y)
        self._ezy = 2.0 * (y * z - w * x)
        self._ezz = 1.0 - 2.0 * (x * x + y * y)
        self._yaw_rate_ff = yaw_rate_ff_rps

    def update(self, qw: float, qx: float, qy: float, qz: float) -> tuple[float, float, float]:
        """Body-rate setpoint (rad/s, FRD) for the current attitude ``q``."""
        dw, dx, dy, dz = self._dw, self._dx, self._dy, self._dz
        # current body z (third column of R(q)) and the third row (world z in body axes)
        r13 = 2.0 * (qx * qz + qw * qy)
        r23 = 2.0 * (qy * qz - qw * qx)
        r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
        ex, ey, ez = self._ezx, self._ezy, self._ezz
        rw = 1.0 + r13 * ex + r23 * ey + r33 * ez
        if rw > 1e-6:
            # shortest arc from current to desired body z (world frame), times q
            rx = r23 * ez - r33 * ey
            ry = r33 * ex - r13 * ez
            rz = r13 * ey - r23 * ex
            n = 1.0 / math.sqrt(rw * rw + rx * rx + ry * ry + rz * rz)
            rw *= n
            rx *= n
            ry *= n
            rz *= n
            aw = rw * qw - rx * qx - ry * qy - rz * qz
            ax = rw * qx + rx * qw + ry * qz - rz * qy
            ay = rw * qy - rx * qz + ry * qw + rz * qx
            az = rw * qz + rx * qy - ry * qx + rz * qw
            # q_mix = q_red^-1 q_d: what is left is a rotation about body z
            mw = aw * dw + ax * dx + ay * dy + az * dz
            mz = aw * dz - ax * dy + ay * dx - az * dw
            if mw < 0.0:
                mw = -mw
                mz = -mz
            w = self._w
            if mw > 1.0:
                mw = 1.0
            if mz > 1.0:
                mz = 1.0
            elif mz < -1.0:
                mz = -1.0
            cw = math.cos(w * math.acos(mw))
            sz = math.sin(w * math.asin(mz))
            # q_d' = q_red (cw, 0, 0, sz)
            dw = aw * cw - az * sz
            dx = ax * cw + ay * sz
            dy = ay * cw - ax * sz
            dz = az * cw + aw * sz
        # (else: desired tilt is upside down from here; control the full attitude)
        # q_e = q^-1 q_d'
        ew = qw * dw + qx * dx + qy * dy + qz * dz
        exx = qw * dx - qx * dw - qy * dz + qz * dy
        eyy = qw * dy + qx * dz - qy * dw - qz * dx
        ezz = qw * dz - qx * dy + qy * dx - qz * dw
        k = 2.0 * self._kp if ew >= 0.0 else -2.0 * self._kp
        ff = self._yaw_rate_ff
        r31 = 2.0 * (qx * qz - qw * qy)
        r32 = 2.0 * (qy * qz + qw * qx)
        p = k * exx + ff * r31
        q = k * eyy + ff * r32
        r = k * ezz + ff * r33
        m = self._max_rp
        my = self._max_yaw
        if p > m:
            p = m
        elif p < -m:
            p = -m
        if q > m:
            q = m
        elif q < -m:
            q = -m
        if r > my:
            r = my
        elif r < -my:
            r = -my
        return (p, q, r)
