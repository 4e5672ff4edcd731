"""Quadrotor rigid-body dynamics (paper eq 1-3) with rotors, drag and ground contact.

State: position ``r`` and velocity ``v`` (NED, m, m/s), attitude ``q = (w, x, y, z)``
(body FRD -> NED, ``v_ned = R(q) v_frd``), body rates ``omega = (p, q, r)`` (FRD, rad/s)
and the four rotor speeds (rad/s, PX4 quad-X order, see :mod:`sim_bridge.control.mixer`).

Equations (NED, so gravity is ``+g e_z`` and thrust pushes along body ``-z``)::

    m r'' = m g e_z + R(q) (F_drag,b - T e_z)              (eq 1, thrust R [0 0 T])
    I omega' + omega x (I omega) = tau                     (eq 2, I diagonal: principal axes)
    q' = q (x) (0, omega) / 2
    f_i = k_f,i w_i^2,   T = sum f_i,   tau from the quad-X geometry and c = k_m / k_f
    w_i' = (w_cmd,i - w_i) / tau_m,   w_cmd,i in [w_idle, k_v V]      (eq 3: T <= k_t V_max)
    F_drag,b = -(c_lin + c_quad |u|) u,   u = R(q)^T (v - wind)      (airspeed, body axes)

Integration: classic RK4 at a fixed step ``h`` (``physics.rate_hz``) on the 13 rigid-body
states. The motor lag is linear with the command held over the step, so the rotor speeds are
taken from its exact solution ``w(t) = w_cmd + (w0 - w_cmd) e^(-t/tau_m)`` at the RK4
stage times (t, t + h/2, t + h) instead of being integrated. The quaternion is renormalised
after every step. The loop is plain-float Python (no numpy on 3-vectors: at this size numpy's
per-call overhead costs more than the arithmetic) with the derivative written out once.

Ground (the plane z = 0): the vehicle never goes below it. Touching it (z >= 0 after a step)
ends the step on the ground: position z = 0, velocity and body rates zero, attitude levelled
to its yaw (a rigid, high-friction floor and a landing gear that cannot tip), and
``landed``. While landed the rigid body is frozen until the rotors' thrust exceeds the
weight, then it integrates normally again (take-off).

Not modelled (they are small for a 450-class quad): rotor gyroscopic torque, blade flapping,
ground effect, aerodynamic moments.
"""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.vehicle.airframe import AirframeConfig
from sim_bridge.vehicle.battery import Battery

__all__ = ["QuadrotorDynamics"]

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def _derivative(
    vx: float,
    vy: float,
    vz: float,
    qw: float,
    qx: float,
    qy: float,
    qz: float,
    p: float,
    q: float,
    r: float,
    thrust: float,
    tx: float,
    ty: float,
    tz: float,
    wx: float,
    wy: float,
    wz: float,
    k: tuple[float, ...],
) -> tuple[float, float, float, float, float, float, float, float, float, float]:
    """d/dt of (v, q, omega) at one RK4 stage (the position's derivative is v)."""
    inv_m, g, clx, cly, clz, cqx, cqy, cqz, jx, jy, jz, iix, iiy, iiz = k
    # R(q), body FRD -> NED
    x2 = qx + qx
    y2 = qy + qy
    z2 = qz + qz
    xx = qx * x2
    yy = qy * y2
    zz = qz * z2
    xy = qx * y2
    xz = qx * z2
    yz = qy * z2
    wxx = qw * x2
    wyy = qw * y2
    wzz = qw * z2
    r11 = 1.0 - yy - zz
    r12 = xy - wzz
    r13 = xz + wyy
    r21 = xy + wzz
    r22 = 1.0 - xx - zz
    r23 = yz - wxx
    r31 = xz - wyy
    r32 = yz + wxx
    r33 = 1.0 - xx - yy
    # airspeed in body axes, drag, thrust (body), then back to NED
    ux = vx - wx
    uy = vy - wy
    uz = vz - wz
    bx = r11 * ux + r21 * uy + r31 * uz
    by = r12 * ux + r22 * uy + r32 * uz
    bz = r13 * ux + r23 * uy + r33 * uz
    s = math.sqrt(bx * bx + by * by + bz * bz)
    fx = -(clx + cqx * s) * bx
    fy = -(cly + cqy * s) * by
    fz = -(clz + cqz * s) * bz - thrust
    return (
        (r11 * fx + r12 * fy + r13 * fz) * inv_m,
        (r21 * fx + r22 * fy + r23 * fz) * inv_m,
        (r31 * fx + r32 * fy + r33 * fz) * inv_m + g,
        -0.5 * (qx * p + qy * q + qz * r),
        0.5 * (qw * p + qy * r - qz * q),
        0.5 * (qw * q - qx * r + qz * p),
        0.5 * (qw * r + qx * q - qy * p),
        tx * iix + jx * q * r,
        ty * iiy + jy * r * p,
        tz * iiz + jz * p * q,
    )


class QuadrotorDynamics:
    """The vehicle's physics, stepped one fixed RK4 step at a time (module docstring)."""

    def __init__(
        self,
        airframe: AirframeConfig,
        *,
        position_ned_m: Vec3,
        velocity_ned_mps: Vec3 = (0.0, 0.0, 0.0),
        quaternion_wxyz: Quat = (1.0, 0.0, 0.0, 0.0),
        body_rates_rps: Vec3 = (0.0, 0.0, 0.0),
        rotor_speeds_radps: tuple[float, float, float, float] | None = None,
        seed: int = 0,
    ) -> None:
        self.airframe = airframe
        body = airframe.body
        rot = airframe.rotors
        h = 1.0 / airframe.physics.rate_hz
        self.dt_s = h
        ixx, iyy, izz = body.inertia_kgm2
        d = body.arm_length_m / math.sqrt(2.0)
        kf = rot.thrust_coefficient_n_per_radps2
        scatter = rot.thrust_scatter_fraction
        if scatter > 0.0:
            rng = np.random.default_rng(seed)
            dev = np.clip(rng.standard_normal(4) * scatter, -3 * scatter, 3 * scatter)
            e1, e2, e3, e4 = (float(e) for e in dev)
            kfs = (kf * (1.0 + e1), kf * (1.0 + e2), kf * (1.0 + e3), kf * (1.0 + e4))
        else:
            kfs = (kf, kf, kf, kf)
        self.rotor_thrust_coefficients: tuple[float, float, float, float] = kfs
        self._kf1, self._kf2, self._kf3, self._kf4 = kfs
        self._d = d
        self._c = rot.torque_coefficient_nm_per_radps2 / kf
        self._km = rot.torque_coefficient_nm_per_radps2
        self._mass = body.mass_kg
        self._g = airframe.physics.gravity_mps2
        self._inertia = (ixx, iyy, izz)
        clx, cly, clz = airframe.drag.linear_n_per_mps
        cqx, cqy, cqz = airframe.drag.quadratic_n_per_mps2
        self._k = (
            1.0 / body.mass_kg,
            self._g,
            clx,
            cly,
            clz,
            cqx,
            cqy,
            cqz,
            (iyy - izz) / ixx,
            (izz - ixx) / iyy,
            (ixx - iyy) / izz,
            1.0 / ixx,
            1.0 / iyy,
            1.0 / izz,
        )
        tau_m = rot.time_constant_s
        self._e_half = math.exp(-0.5 * h / tau_m)
        self._e_full = self._e_half * self._e_half
        self._kv = rot.speed_per_volt_radps_per_v
        self._w_idle = rot.idle_speed_radps
        self.battery = None if airframe.power.battery is None else Battery(airframe.power.battery)
        self._voltage = (
            airframe.power.supply_voltage_v if self.battery is None else self.battery.voltage_v
        )
        self._w_max = self._kv * self._voltage
        # state
        px, py, pz = (float(c) for c in position_ned_m)
        vx, vy, vz = (float(c) for c in velocity_ned_mps)
        qw, qx, qy, qz = _normalised(quaternion_wxyz)
        p, q, r = (float(c) for c in body_rates_rps)
        landed = pz >= 0.0
        if landed:
            pz = 0.0
            vx = vy = vz = p = q = r = 0.0
            qw, qx, qy, qz = _level(qw, qx, qy, qz)
        self._x: tuple[float, ...] = (px, py, pz, vx, vy, vz, qw, qx, qy, qz, p, q, r)
        if rotor_speeds_radps is None:
            rotor_speeds_radps = (0.0, 0.0, 0.0, 0.0) if landed else self.hover_rotor_speeds()
        self._w: tuple[float, float, float, float] = tuple(  # type: ignore[assignment]
            min(max(float(w), 0.0), self._w_max) for w in rotor_speeds_radps
        )
        self.landed = landed
        self.steps = 0

    # -- read-outs -----------------------------------------------------------------------
    @property
    def x(self) -> tuple[float, ...]:
        """``(px, py, pz, vx, vy, vz, qw, qx, qy, qz, p, q, r)``."""
        return self._x

    @property
    def position(self) -> Vec3:
        x = self._x
        return (x[0], x[1], x[2])

    @property
    def velocity(self) -> Vec3:
        x = self._x
        return (x[3], x[4], x[5])

    @property
    def quaternion(self) -> Quat:
        x = self._x
        return (x[6], x[7], x[8], x[9])

    @property
    def body_rates(self) -> Vec3:
        x = self._x
        return (x[10], x[11], x[12])

    @property
    def rotor_speeds(self) -> tuple[float, float, float, float]:
        return self._w

    @property
    def voltage_v(self) -> float:
        """Motor supply voltage now, V."""
        return self._voltage

    @property
    def max_rotor_speed_radps(self) -> float:
        """Top rotor speed the supply allows now, rad/s."""
        return self._w_max

    @property
    def idle_rotor_speed_radps(self) -> float:
        return self._w_idle

    def rotor_thrusts(self) -> tuple[float, float, float, float]:
        """Per-rotor thrust now, N."""
        w1, w2, w3, w4 = self._w
        return (self._kf1 * w1 * w1, self._kf2 * w2 * w2, self._kf3 * w3 * w3, self._kf4 * w4 * w4)

    def thrust_n(self) -> float:
        """Total rotor thrust now, N."""
        return sum(self.rotor_thrusts())

    def hover_rotor_speeds(self) -> tuple[float, float, float, float]:
        """Rotor speeds that each carry a quarter of the weight, rad/s."""
        f = 0.25 * self._mass * self._g
        return (
            math.sqrt(f / self._kf1),
            math.sqrt(f / self._kf2),
            math.sqrt(f / self._kf3),
            math.sqrt(f / self._kf4),
        )

    def accel_now(self, wind_ned_mps: Vec3 = (0.0, 0.0, 0.0)) -> Vec3:
        """Acceleration (NED) the current state and rotor speeds give, m/s^2 (0 if landed)."""
        if self.landed:
            return (0.0, 0.0, 0.0)
        _, _, _, vx, vy, vz, qw, qx, qy, qz, p, q, r = self._x
        t, tx, ty, tz = self._forces(*self._w)
        d = _derivative(vx, vy, vz, qw, qx, qy, qz, p, q, r, t, tx, ty, tz, *wind_ned_mps, self._k)
        return (d[0], d[1], d[2])

    def shaft_power_w(self) -> float:
        """Mechanical power the rotors absorb now (drag torque times speed), W."""
        w1, w2, w3, w4 = self._w
        km = self._km
        return km * (w1 * w1 * w1 + w2 * w2 * w2 + w3 * w3 * w3 + w4 * w4 * w4)

    def _forces(self, w1: float, w2: float, w3: float, w4: float) -> tuple[float, ...]:
        f1 = self._kf1 * w1 * w1
        f2 = self._kf2 * w2 * w2
        f3 = self._kf3 * w3 * w3
        f4 = self._kf4 * w4 * w4
        d = self._d
        return (
            f1 + f2 + f3 + f4,
            d * (-f1 + f2 + f3 - f4),
            d * (f1 - f2 + f3 - f4),
            self._c * (f1 + f2 - f3 - f4),
        )

    # -- supply --------------------------------------------------------------------------
    def update_supply(self, dt_s: float) -> float:
        """Advance the battery (if any) by ``dt_s`` at the present load; return the voltage."""
        if self.battery is not None:
            self._voltage = self.battery.update(self.shaft_power_w(), dt_s)
            self._w_max = self._kv * self._voltage
        return self._voltage

    # -- the step ------------------------------------------------------------------------
    def step(
        self, c1: float, c2: float, c3: float, c4: float, wx: float, wy: float, wz: float
    ) -> None:
        """Advance one physics step ``dt_s`` with rotor speed commands ``c`` (rad/s) under
        the wind ``(wx, wy, wz)`` (NED, m/s), held over the step."""
        lo = self._w_idle
        hi = self._w_max
        # the ESC's range (an inline clamp: min/max calls cost more than the arithmetic);
        # "not >=" also sends a NaN command to idle
        if not c1 >= lo:
            c1 = lo
        elif c1 > hi:
            c1 = hi
        if not c2 >= lo:
            c2 = lo
        elif c2 > hi:
            c2 = hi
        if not c3 >= lo:
            c3 = lo
        elif c3 > hi:
            c3 = hi
        if not c4 >= lo:
            c4 = lo
        elif c4 > hi:
            c4 = hi
        w1, w2, w3, w4 = self._w
        eh = self._e_half
        ef = self._e_full
        d1 = w1 - c1
        d2 = w2 - c2
        d3 = w3 - c3
        d4 = w4 - c4
        m1 = c1 + d1 * eh
        m2 = c2 + d2 * eh
        m3 = c3 + d3 * eh
        m4 = c4 + d4 * eh
        n1 = c1 + d1 * ef
        n2 = c2 + d2 * ef
        n3 = c3 + d3 * ef
        n4 = c4 + d4 * ef
        self._w = (n1, n2, n3, n4)
        self.steps += 1
        kf1 = self._kf1
        kf2 = self._kf2
        kf3 = self._kf3
        kf4 = self._kf4
        d = self._d
        c = self._c
        # thrust and torques at t + h (needed first: it decides take-off)
        f1 = kf1 * n1 * n1
        f2 = kf2 * n2 * n2
        f3 = kf3 * n3 * n3
        f4 = kf4 * n4 * n4
        t_e = f1 + f2 + f3 + f4
        if self.landed:
            if t_e <= self._mass * self._g:
                return  # resting on the ground
            self.landed = False
        x_e = d * (-f1 + f2 + f3 - f4)
        y_e = d * (f1 - f2 + f3 - f4)
        z_e = c * (f1 + f2 - f3 - f4)
        # at t
        f1 = kf1 * w1 * w1
        f2 = kf2 * w2 * w2
        f3 = kf3 * w3 * w3
        f4 = kf4 * w4 * w4
        t_0 = f1 + f2 + f3 + f4
        x_0 = d * (-f1 + f2 + f3 - f4)
        y_0 = d * (f1 - f2 + f3 - f4)
        z_0 = c * (f1 + f2 - f3 - f4)
        # at t + h/2
        f1 = kf1 * m1 * m1
        f2 = kf2 * m2 * m2
        f3 = kf3 * m3 * m3
        f4 = kf4 * m4 * m4
        t_m = f1 + f2 + f3 + f4
        x_m = d * (-f1 + f2 + f3 - f4)
        y_m = d * (f1 - f2 + f3 - f4)
        z_m = c * (f1 + f2 - f3 - f4)

        px, py, pz, vx, vy, vz, qw, qx, qy, qz, p, q, r = self._x
        k = self._k
        h = self.dt_s
        hh = 0.5 * h
        der = _derivative
        a1x, a1y, a1z, b1w, b1x, b1y, b1z, o1p, o1q, o1r = der(
            vx, vy, vz, qw, qx, qy, qz, p, q, r, t_0, x_0, y_0, z_0, wx, wy, wz, k
        )
        v2x = vx + hh * a1x
        v2y = vy + hh * a1y
        v2z = vz + hh * a1z
        a2x, a2y, a2z, b2w, b2x, b2y, b2z, o2p, o2q, o2r = der(
            v2x, v2y, v2z,
            qw + hh * b1w, qx + hh * b1x, qy + hh * b1y, qz + hh * b1z,
            p + hh * o1p, q + hh * o1q, r + hh * o1r,
            t_m, x_m, y_m, z_m, wx, wy, wz, k,
        )  # fmt: skip
        v3x = vx + hh * a2x
        v3y = vy + hh * a2y
        v3z = vz + hh * a2z
        a3x, a3y, a3z, b3w, b3x, b3y, b3z, o3p, o3q, o3r = der(
            v3x, v3y, v3z,
            qw + hh * b2w, qx + hh * b2x, qy + hh * b2y, qz + hh * b2z,
            p + hh * o2p, q + hh * o2q, r + hh * o2r,
            t_m, x_m, y_m, z_m, wx, wy, wz, k,
        )  # fmt: skip
        v4x = vx + h * a3x
        v4y = vy + h * a3y
        v4z = vz + h * a3z
        a4x, a4y, a4z, b4w, b4x, b4y, b4z, o4p, o4q, o4r = der(
            v4x, v4y, v4z,
            qw + h * b3w, qx + h * b3x, qy + h * b3y, qz + h * b3z,
            p + h * o3p, q + h * o3q, r + h * o3r,
            t_e, x_e, y_e, z_e, wx, wy, wz, k,
        )  # fmt: skip
        h6 = h / 6.0
        px += h6 * (vx + 2.0 * (v2x + v3x) + v4x)
        py += h6 * (vy + 2.0 * (v2y + v3y) + v4y)
        pz += h6 * (vz + 2.0 * (v2z + v3z) + v4z)
        vx += h6 * (a1x + 2.0 * (a2x + a3x) + a4x)
        vy += h6 * (a1y + 2.0 * (a2y + a3y) + a4y)
        vz += h6 * (a1z + 2.0 * (a2z + a3z) + a4z)
        qw += h6 * (b1w + 2.0 * (b2w + b3w) + b4w)
        qx += h6 * (b1x + 2.0 * (b2x + b3x) + b4x)
        qy += h6 * (b1y + 2.0 * (b2y + b3y) + b4y)
        qz += h6 * (b1z + 2.0 * (b2z + b3z) + b4z)
        p += h6 * (o1p + 2.0 * (o2p + o3p) + o4p)
        q += h6 * (o1q + 2.0 * (o2q + o3q) + o4q)
        r += h6 * (o1r + 2.0 * (o2r + o3r) + o4r)
        n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw *= n
        qx *= n
        qy *= n
        qz *= n
        if pz >= 0.0:  # touched the ground during this step
            pz = 0.0
            vx = vy = vz = p = q = r = 0.0
            qw, qx, qy, qz = _level(qw, qx, qy, qz)
            self.landed = True
        self._x = (px, py, pz, vx, vy, vz, qw, qx, qy, qz, p, q, r)

    def set_state(
        self,
        *,
        position_ned_m: Vec3 | None = None,
        velocity_ned_mps: Vec3 | None = None,
        quaternion_wxyz: Quat | None = None,
        body_rates_rps: Vec3 | None = None,
        rotor_speeds_radps: tuple[float, float, float, float] | None = None,
    ) -> None:
        """Overwrite parts of the state (tests, resets); ground rules still apply."""
        px, py, pz, vx, vy, vz, qw, qx, qy, qz, p, q, r = self._x
        if position_ned_m is not None:
            px, py, pz = (float(c) for c in position_ned_m)
        if velocity_ned_mps is not None:
            vx, vy, vz = (float(c) for c in velocity_ned_mps)
        if quaternion_wxyz is not None:
            qw, qx, qy, qz = _normalised(quaternion_wxyz)
        if body_rates_rps is not None:
            p, q, r = (float(c) for c in body_rates_rps)
        if rotor_speeds_radps is not None:
            self._w = tuple(  # type: ignore[assignment]
                min(max(float(w), 0.0), self._w_max) for w in rotor_speeds_radps
            )
        self.landed = pz >= 0.0
        if self.landed:
            pz = 0.0
            vx = vy = vz = p = q = r = 0.0
            qw, qx, qy, qz = _level(qw, qx, qy, qz)
        self._x = (px, py, pz, vx, vy, vz, qw, qx, qy, qz, p, q, r)


def _normalised(q: Quat | tuple[float, ...]) -> Quat:
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"quaternion must be finite and non-zero, got {q}")
    return (w / n, x / n, y / n, z / n)


def _level(qw: float, qx: float, qy: float, qz: float) -> Quat:
    """The level attitude with the same yaw (rotation about NED z only)."""
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
