"""Position and velocity loops: a SET_POSITION_TARGET_LOCAL_NED setpoint -> thrust vector.

Runs at the outer-loop rate (``ControllerConfig.outer_loop_rate_hz``), like PX4's
``mc_pos_control``. Per NED axis the setpoint selects a mode, as PX4 offboard does:

=============================  ====================================================
finite fields on the axis      control
=============================  ====================================================
position (+ velocity, accel)   P on position -> velocity (+ velocity feed-forward)
velocity (+ accel)             velocity setpoint
accel only                     the acceleration is used as is (no velocity loop)
nothing                        hold the position the axis had when it lost its setpoint
=============================  ====================================================

``hold`` overrides everything: the controller latches a stop point (the current position
plus the braking distance ``v |v| / (2 a_brake)``) and the current yaw, and holds them.
Non-finite values (NaN, inf) count as "not commanded".

The velocity setpoint is limited (horizontal norm, climb, descent); the velocity PID with
acceleration feed-forward gives ``a_sp``; the thrust vector is ``F = m (a_sp - g e_z)``,
limited in this priority: at least the minimum thrust upward, the vertical part up to the
maximum thrust less a horizontal margin, then the horizontal part within the tilt limit and
what is left of the maximum thrust (PX4's ``PositionControl`` priorities). The velocity
integrator uses back-calculation anti-windup: it integrates ``e - (a_sp - a_achieved)/kp``,
so it stops growing as soon as the thrust vector is limited.
"""

from __future__ import annotations

import math
import struct

from sim_bridge.control.config import ControllerConfig
from sim_bridge.control.model import ControlModel
from sim_bridge.plant import TargetLocalNed

__all__ = ["AxisMode", "PositionController"]

_MAX_ERR_M = 1.0e6  # position errors beyond this are clipped (keeps every value finite)
_TWO_DOUBLES = struct.Struct("<dd")


class AxisMode:
    """Per-axis control mode (plain ints, for speed)."""

    POSITION = 0
    VELOCITY = 1
    ACCEL = 2


_YAW_ABS = 0
_YAW_RATE = 1
_YAW_HOLD = 2


def _finite(x: float) -> bool:
    return math.isfinite(x)


class PositionController:
    """Outer loops of the cascade (module docstring)."""

    def __init__(self, config: ControllerConfig, model: ControlModel, dt_s: float) -> None:
        if dt_s <= 0:
            raise ValueError(f"outer loop period must be > 0, got {dt_s}")
        self._dt = dt_s
        pos = config.position
        vel = config.velocity
        thr = config.thrust
        self._kp_pos = (pos.kp_xy_per_s, pos.kp_xy_per_s, pos.kp_z_per_s)
        self._kp_vel = (vel.kp_xy_per_s, vel.kp_xy_per_s, vel.kp_z_per_s)
        self._ki_vel = (vel.ki_xy_per_s2, vel.ki_xy_per_s2, vel.ki_z_per_s2)
        self._kd_vel = (vel.kd_xy, vel.kd_xy, vel.kd_z)
        self._i_lim = (vel.max_integral_xy_mps2, vel.max_integral_xy_mps2, vel.max_integral_z_mps2)
        self._aff_lim = vel.max_accel_ff_mps2
        self._vmax_xy = pos.max_speed_xy_mps
        self._vmax_up = pos.max_climb_mps
        self._vmax_down = pos.max_descent_mps
        self._a_brake = pos.brake_accel_mps2
        self._max_yaw_rate = config.attitude.max_rate_yaw_rps
        self._tan_tilt = math.tan(thr.max_tilt_rad)
        self._min_frac = thr.min_thrust_fraction
        self._max_frac = thr.max_thrust_fraction
        self._xy_margin = thr.xy_margin_fraction
        self._m = model.mass_kg
        self._g = model.gravity_mps2
        self._t_max = self._max_frac * 4.0 * model.mass_kg * model.gravity_mps2
        self._t_min = 0.0
        self.set_max_thrust(2.0 * model.mass_kg * model.gravity_mps2)
        # setpoint, per axis
        self._mode = [AxisMode.POSITION] * 3
        self._p_sp = [0.0, 0.0, 0.0]
        self._v_ff = [0.0, 0.0, 0.0]
        self._a_ff = [0.0, 0.0, 0.0]
        self._axis_latched = [False, False, False]
        self._holding = False
        self._yaw_mode = _YAW_HOLD
        self._yaw_sp = 0.0
        self._yaw_rate = 0.0
        self._yaw_latched = False
        self._taken: bytes | None = None  # the setpoint last taken, as its bytes
        # state
        self._i = [0.0, 0.0, 0.0]
        self._v_prev: tuple[float, float, float] | None = None
        self.velocity_setpoint: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.accel_setpoint: tuple[float, float, float] = (0.0, 0.0, 0.0)

    # -- configuration at run time -------------------------------------------------------
    def set_max_thrust(self, max_collective_thrust_n: float) -> None:
        """The collective thrust the rotors can make now (N); the limits are fractions of it."""
        if not max_collective_thrust_n > 0:
            raise ValueError(f"max thrust must be > 0, got {max_collective_thrust_n}")
        self._t_max = self._max_frac * max_collective_thrust_n
        self._t_min = self._min_frac * max_collective_thrust_n

    def reset_integrals(self) -> None:
        """Zero the velocity integrators (on the ground, PX4's land detector does this)."""
        self._i = [0.0, 0.0, 0.0]

    def set_integrals(self, ax: float, ay: float, az: float) -> None:
        """Preload the velocity integrators (m/s^2, NED, clamped), e.g. with a trim."""
        lim = self._i_lim
        self._i = [min(max(a, -m), m) for a, m in zip((ax, ay, az), lim, strict=True)]

    @property
    def integrals(self) -> tuple[float, float, float]:
        """The velocity integrators, m/s^2 (NED)."""
        return (self._i[0], self._i[1], self._i[2])

    @property
    def modes(self) -> tuple[int, int, int]:
        """The :class:`AxisMode` of each NED axis."""
        return (self._mode[0], self._mode[1], self._mode[2])

    @property
    def yaw_setpoint_rad(self) -> float:
        return self._yaw_sp

    # -- setpoint ------------------------------------------------------------------------
    def set_target(
        self,
        target: TargetLocalNed,
        position: tuple[float, float, float],
        velocity: tuple[float, float, float],
        yaw_rad: float,
    ) -> None:
        """Take a new setpoint; ``position``/``velocity``/``yaw`` are the current state."""
        if target.hold:
            if not self._holding:
                self._latch_hold(position, velocity, yaw_rad)
            return
        # the same setpoint again (every tick, most of the time) changes nothing: taking a
        # setpoint is idempotent once taken (what it latches stays latched, the yaw modes
        # switch only once), and nothing else writes what it sets but a hold
        key = (
            target.position_m.tobytes()
            + target.velocity_mps.tobytes()
            + target.accel_mps2.tobytes()
            + _TWO_DOUBLES.pack(target.yaw_rad, target.yaw_rate_rps)
        )
        if key == self._taken and not self._holding:
            return
        self._taken = key
        self._holding = False
        # every tick (the same target most of the time): plain floats, locals, no calls
        # beyond isfinite
        finite = math.isfinite
        aff = self._aff_lim
        mode = self._mode
        p_sp = self._p_sp
        v_ff = self._v_ff
        a_ff = self._a_ff
        latched = self._axis_latched
        for k, p, v, a in zip(
            (0, 1, 2),
            target.position_m.tolist(),
            target.velocity_mps.tolist(),
            target.accel_mps2.tolist(),
            strict=True,
        ):
            p = float(p)  # noqa: PLW2901 (an int element would be kept as an int)
            v = float(v)  # noqa: PLW2901
            a = min(max(float(a), -aff), aff) if finite(a) else math.nan  # noqa: PLW2901
            if finite(p):
                mode[k] = AxisMode.POSITION
                p_sp[k] = p
                v_ff[k] = v if finite(v) else 0.0
                a_ff[k] = a if finite(a) else 0.0
                latched[k] = False
            elif finite(v):
                mode[k] = AxisMode.VELOCITY
                v_ff[k] = v
                a_ff[k] = a if finite(a) else 0.0
                latched[k] = False
            elif finite(a):
                mode[k] = AxisMode.ACCEL
                a_ff[k] = a
                latched[k] = False
            elif not latched[k]:
                mode[k] = AxisMode.POSITION
                p_sp[k] = position[k]
                v_ff[k] = 0.0
                a_ff[k] = 0.0
                latched[k] = True
        yaw = float(target.yaw_rad)
        rate = float(target.yaw_rate_rps)
        rate = min(max(rate, -self._max_yaw_rate), self._max_yaw_rate) if _finite(rate) else rate
        if _finite(yaw):
            self._yaw_mode = _YAW_ABS
            self._yaw_sp = yaw
            self._yaw_rate = rate if _finite(rate) else 0.0
        elif _finite(rate):
            if self._yaw_mode != _YAW_RATE:
                self._yaw_sp = yaw_rad
            self._yaw_mode = _YAW_RATE
            self._yaw_rate = rate
        elif self._yaw_mode != _YAW_HOLD:
            self._yaw_mode = _YAW_HOLD
            self._yaw_sp = yaw_rad
            self._yaw_rate = 0.0

    def hold_here(
        self, position: tuple[float, float, float], velocity: tuple[float, float, float], yaw: float
    ) -> None:
        """Hold (brake to a stop point, then keep it), as ``TargetLocalNed(hold=True)``."""
        self._latch_hold(position, velocity, yaw)

    def _latch_hold(
        self, position: tuple[float, float, float], velocity: tuple[float, float, float], yaw: float
    ) -> None:
        self._taken = None
        s = 0.5 / self._a_brake
        for k in range(3):
            v = velocity[k]
            self._mode[k] = AxisMode.POSITION
            self._p_sp[k] = position[k] + v * abs(v) * s
            self._v_ff[k] = 0.0
            self._a_ff[k] = 0.0
            self._axis_latched[k] = False
        self._yaw_mode = _YAW_HOLD
        self._yaw_sp = yaw
        self._yaw_rate = 0.0
        self._holding = True

    # -- the loops -----------------------------------------------------------------------
    def update(
        self,
        position: tuple[float, float, float],
        velocity: tuple[float, float, float],
        *,
        integrate: bool = True,
    ) -> tuple[float, float, float, float, float]:
        """One outer-loop period: ``(Fx, Fy, Fz)`` thrust (N, NED), yaw sp, yaw-rate ff.

        ``integrate=False`` holds the velocity integrators (on the ground).
        """
        dt = self._dt
        m0, m1, m2 = self._mode
        if self._v_prev is None:
            self._v_prev = velocity
        vprev = self._v_prev
        self._v_prev = velocity
        px, py, pz = position
        vx, vy, vz = velocity
        p_sp, v_ff, a_ff = self._p_sp, self._v_ff, self._a_ff
        kp_pos = self._kp_pos
        pos_mode, vel_mode, acc_mode = AxisMode.POSITION, AxisMode.VELOCITY, AxisMode.ACCEL
        # 1. velocity setpoint (the three axes written out: this runs every outer period)
        s0 = s1 = s2 = 0.0
        if m0 == pos_mode:
            s0 = kp_pos[0] * min(max(p_sp[0] - px, -_MAX_ERR_M), _MAX_ERR_M) + v_ff[0]
        elif m0 == vel_mode:
            s0 = v_ff[0]
        if m1 == pos_mode:
            s1 = kp_pos[1] * min(max(p_sp[1] - py, -_MAX_ERR_M), _MAX_ERR_M) + v_ff[1]
        elif m1 == vel_mode:
            s1 = v_ff[1]
        if m2 == pos_mode:
            s2 = kp_pos[2] * min(max(p_sp[2] - pz, -_MAX_ERR_M), _MAX_ERR_M) + v_ff[2]
        elif m2 == vel_mode:
            s2 = v_ff[2]
        vmax = self._vmax_xy
        if acc_mode not in (m0, m1):
            n = math.hypot(s0, s1)
            if n > vmax:
                s0 *= vmax / n
                s1 *= vmax / n
        else:
            s0 = min(max(s0, -vmax), vmax)
            s1 = min(max(s1, -vmax), vmax)
        s2 = min(max(s2, -self._vmax_up), self._vmax_down)
        vsp = (s0, s1, s2)
        # 2. velocity PID + feed-forward -> acceleration setpoint
        kp_vel, ki, kd = self._kp_vel, self._i, self._kd_vel
        e0 = e1 = e2 = 0.0
        if m0 == acc_mode:
            c0 = a_ff[0]
        else:
            e0 = s0 - vx
            c0 = kp_vel[0] * e0 + ki[0] - kd[0] * ((vx - vprev[0]) / dt) + a_ff[0]
        if m1 == acc_mode:
            c1 = a_ff[1]
        else:
            e1 = s1 - vy
            c1 = kp_vel[1] * e1 + ki[1] - kd[1] * ((vy - vprev[1]) / dt) + a_ff[1]
        if m2 == acc_mode:
            c2 = a_ff[2]
        else:
            e2 = s2 - vz
            c2 = kp_vel[2] * e2 + ki[2] - kd[2] * ((vz - vprev[2]) / dt) + a_ff[2]
        acc = (c0, c1, c2)
        err_v = (e0, e1, e2)
        mode = (m0, m1, m2)
        # 3. thrust vector with tilt and thrust limits (vertical first)
        m = self._m
        fx = m * acc[0]
        fy = m * acc[1]
        up = m * (self._g - acc[2])
        t_max = self._t_max
        up = max(up, self._t_min)
        h = math.hypot(fx, fy)
        marg = min(h, self._xy_margin * t_max)
        up = min(up, math.sqrt(t_max * t_max - marg * marg))
        h_max = min(up * self._tan_tilt, math.sqrt(max(t_max * t_max - up * up, 0.0)))
        if h > h_max:
            s = h_max / h
            fx *= s
            fy *= s
        # 4. integrate with back-calculation anti-windup
        achieved = (fx / m, fy / m, self._g - up / m)
        for k in range(3):
            if mode[k] == AxisMode.ACCEL or not integrate:
                continue
            kp = self._kp_vel[k]
            e = err_v[k]
            if kp > 0.0:
                e -= (acc[k] - achieved[k]) / kp
            lim = self._i_lim[k]
            self._i[k] = min(max(self._i[k] + self._ki_vel[k] * e * dt, -lim), lim)
        if self._yaw_mode == _YAW_RATE:
            self._yaw_sp = math.remainder(self._yaw_sp + self._yaw_rate * dt, math.tau)
        self.velocity_setpoint = (vsp[0], vsp[1], vsp[2])
        self.accel_setpoint = achieved
        return (fx, fy, -up, self._yaw_sp, self._yaw_rate)
