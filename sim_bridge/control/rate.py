"""Body-rate PID: rate setpoint -> torque (runs at the physics rate).

``alpha = kp e + i - kd d(omega)/dt`` is an angular-acceleration demand (rad/s^2) per axis,
``tau = I alpha`` the torque. The D term acts on the measured rate (no derivative kick on
setpoint steps), differenced over the loop period. The integrator is clamped and frozen on
an axis while the mixer reports that axis saturated (PX4 does the same with the
allocator's saturation flags), so it cannot wind up against a motor limit.
"""

from __future__ import annotations

from sim_bridge.control.config import RateGains
from sim_bridge.control.model import ControlModel

__all__ = ["RateController"]


class RateController:
    """Three-axis rate PID with inertia scaling (module docstring)."""

    __slots__ = (
        "_dt",
        "_ix",
        "_ixx",
        "_iy",
        "_iyy",
        "_iz",
        "_izz",
        "_kd_rp",
        "_ki_dt_rp",
        "_ki_dt_y",
        "_kp_rp",
        "_kp_y",
        "_lim",
        "_p_prev",
        "_q_prev",
        "_r_prev",
    )

    def __init__(self, gains: RateGains, model: ControlModel, dt_s: float) -> None:
        if dt_s <= 0:
            raise ValueError(f"rate loop period must be > 0, got {dt_s}")
        self._dt = dt_s
        self._ixx, self._iyy, self._izz = model.inertia_kgm2
        self._kp_rp = gains.kp_roll_pitch_per_s
        self._ki_dt_rp = gains.ki_roll_pitch_per_s2 * dt_s
        self._kd_rp = gains.kd_roll_pitch / dt_s
        self._kp_y = gains.kp_yaw_per_s
        self._ki_dt_y = gains.ki_yaw_per_s2 * dt_s
        self._lim = gains.max_integral_rad_s2
        self._ix = self._iy = self._iz = 0.0
        self._p_prev = self._q_prev = self._r_prev = 0.0

    def reset(self, p: float = 0.0, q: float = 0.0, r: float = 0.0) -> None:
        """Zero the integrators; take ``(p, q, r)`` as the previous rate (no D kick)."""
        self._ix = self._iy = self._iz = 0.0
        self._p_prev, self._q_prev, self._r_prev = p, q, r

    @property
    def integrals(self) -> tuple[float, float, float]:
        """The integrator states, rad/s^2."""
        return (self._ix, self._iy, self._iz)

    def update(
        self,
        p_sp: float,
        q_sp: float,
        r_sp: float,
        p: float,
        q: float,
        r: float,
        freeze_roll_pitch: bool,
        freeze_yaw: bool,
    ) -> tuple[float, float, float]:
        """Torque (N m, body FRD) for rate setpoint and measured rate (rad/s)."""
        ep = p_sp - p
        eq = q_sp - q
        er = r_sp - r
        kp = self._kp_rp
        kd = self._kd_rp
        ax = kp * ep + self._ix - kd * (p - self._p_prev)
        ay = kp * eq + self._iy - kd * (q - self._q_prev)
        az = self._kp_y * er + self._iz
        self._p_prev = p
        self._q_prev = q
        self._r_prev = r
        lim = self._lim
        if not freeze_roll_pitch:
            k = self._ki_dt_rp
            i = self._ix + k * ep
            if i > lim:
                i = lim
            elif i < -lim:
                i = -lim
            self._ix = i
            i = self._iy + k * eq
            if i > lim:
                i = lim
            elif i < -lim:
                i = -lim
            self._iy = i
        if not freeze_yaw:
            i = self._iz + self._ki_dt_y * er
            if i > lim:
                i = lim
            elif i < -lim:
                i = -lim
            self._iz = i
        return (self._ixx * ax, self._iyy * ay, self._izz * az)
