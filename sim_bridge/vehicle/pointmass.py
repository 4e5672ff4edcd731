"""The point-mass plant: the paper's appendix loop, with an autopilot's velocity loop.

The vehicle is a point of mass ``m`` under gravity, its thrust and aerodynamic drag on the
airspeed ``v_air = v - w`` (w: wind), per unit mass::

    r'' = f + g e_z - c1 v_air - c2 |v_air| v_air

``f`` is the specific thrust. It follows the autopilot's demand with a first-order lag
``tau_thrust_s`` (a stand-in for attitude dynamics), and the demand is bounded by the
vehicle's maximum specific thrust and tilt. The demand comes from a PX4-like velocity loop
on the setpoint (P + I on velocity error, acceleration feed-forward, anti-windup while
saturated); a position setpoint (or ``hold``) adds a P loop on position in front of it.

The physics is sub-stepped at ``physics_rate_hz`` with semi-implicit Euler (the drag is
evaluated at the start of each sub-step). Pure, deterministic, plain floats.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from companion.config import StrictModel
from sim_bridge.plant import FloatArray, PlantState, TargetLocalNed, WindModel

__all__ = ["PointMassConfig", "PointMassPlant"]

G = 9.80665


class PointMassConfig(StrictModel):
    mass_kg: float = Field(1.5, gt=0, description="kg")
    max_thrust_to_weight: float = Field(2.2, gt=1, description="max thrust / (m g)")
    max_tilt_deg: float = Field(40.0, gt=0, lt=89, description="deg")
    drag_linear_per_s: float = Field(0.05, ge=0, description="c1, 1/s")
    drag_quadratic_per_m: float = Field(0.018, ge=0, description="c2, 1/m")
    tau_thrust_s: float = Field(0.08, gt=0, description="thrust/attitude lag, s")
    vel_p_h_per_s: float = Field(1.8, ge=0, description="horizontal velocity P, 1/s")
    vel_i_h_per_s2: float = Field(0.6, ge=0, description="horizontal velocity I, 1/s^2")
    vel_p_v_per_s: float = Field(4.0, ge=0, description="vertical velocity P, 1/s")
    vel_i_v_per_s2: float = Field(2.0, ge=0, description="vertical velocity I, 1/s^2")
    pos_p_per_s: float = Field(0.95, ge=0, description="position P (hold), 1/s")
    physics_rate_hz: float = Field(50.0, gt=0, le=10_000, description="Hz")


class PointMassPlant:
    def __init__(
        self,
        config: PointMassConfig,
        initial_position_ned_m: FloatArray | tuple[float, float, float],
        initial_velocity_ned_mps: FloatArray | tuple[float, float, float] = (0.0, 0.0, 0.0),
        t0_s: float = 0.0,
    ) -> None:
        self.cfg = config
        p = [float(x) for x in initial_position_ned_m]
        v = [float(x) for x in initial_velocity_ned_mps]
        self._p = p
        self._v = v
        self._f = [0.0, 0.0, -G]  # specific thrust, starts in hover
        self._i = [0.0, 0.0, 0.0]  # velocity-loop integrator (m/s^2)
        self._a = [0.0, 0.0, 0.0]
        self._t = t0_s
        self._hold: tuple[float, float, float] | None = None
        self._f_max = config.max_thrust_to_weight * G
        self._tan_tilt = math.tan(math.radians(config.max_tilt_deg))
        self._wind = [0.0, 0.0, 0.0]
        self._dt_cache = math.nan
        self._sub = (1, 0.0, 0.0)
        self._gains = (
            config.vel_p_h_per_s,
            config.vel_p_v_per_s,
            config.vel_i_h_per_s2,
            config.vel_i_v_per_s2,
            config.pos_p_per_s,
            config.drag_linear_per_s,
            config.drag_quadratic_per_m,
        )
        self._state = self._make_state()

    @property
    def state(self) -> PlantState:
        return self._state

    def _make_state(self) -> PlantState:
        fx, fy, fz = self._f
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        tilt = math.acos(min(1.0, max(-1.0, -fz / fn))) if fn > 1e-9 else 0.0
        # attitude: body z (down) along -f, zero yaw; quaternion from e_z to -f/|f|
        if fn > 1e-9:
            bx, by, bz = -fx / fn, -fy / fn, -fz / fn
            # rotation taking (0,0,1) to (bx,by,bz): axis (0,0,1) x b = (-by, bx, 0)
            w = math.sqrt(max(0.0, (1.0 + bz) / 2.0))
            q = (w, -by / (2 * w), bx / (2 * w), 0.0) if w > 1e-9 else (0.0, 1.0, 0.0, 0.0)
        else:
            q = (1.0, 0.0, 0.0, 0.0)
        return PlantState(
            t_s=self._t,
            position_ned_m=np.array(self._p),
            velocity_ned_mps=np.array(self._v),
            accel_ned_mps2=np.array(self._a),
            quaternion_wxyz=np.array(q),
            tilt_rad=tilt,
            landed=False,
            wind_ned_mps=np.array(self._wind),
        )

    def step(self, target: TargetLocalNed, dt_s: float, wind: WindModel) -> PlantState:
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        c = self.cfg
        p, v, f, integ = self._p, self._v, self._f, self._i
        v0x, v0y, v0z = v
        # --- setpoint interpretation (per axis; NaN = unused) ---
        isnan = math.isnan
        if target.hold:
            if self._hold is None:
                self._hold = (p[0], p[1], p[2])
            psx, psy, psz = self._hold
            vsx = vsy = vsz = afx = afy = afz = 0.0
        else:
            self._hold = None
            psx, psy, psz = target.position_m.tolist()
            vsx, vsy, vsz = target.velocity_mps.tolist()
            afx, afy, afz = target.accel_mps2.tolist()
            vsx = 0.0 if isnan(vsx) else vsx
            vsy = 0.0 if isnan(vsy) else vsy
            vsz = 0.0 if isnan(vsz) else vsz
            afx = 0.0 if isnan(afx) else afx
            afy = 0.0 if isnan(afy) else afy
            afz = 0.0 if isnan(afz) else afz
        usx, usy, usz = not isnan(psx), not isnan(psy), not isnan(psz)
        w = wind.sample(self._t, np.array(p))
        wx, wy, wz = w.tolist()
        self._wind = [wx, wy, wz]
        if dt_s != self._dt_cache:
            self._dt_cache = dt_s
            n_sub = max(1, round(dt_s * c.physics_rate_hz))
            h = dt_s / n_sub
            self._sub = (n_sub, h, 1.0 - math.exp(-h / c.tau_thrust_s))
        n_sub, h, alpha = self._sub
        kph, kpv, kih, kiv, kpos, c1, c2 = self._gains
        kih *= h
        kiv *= h
        f_max = self._f_max
        f_max2 = f_max * f_max
        tan_tilt = self._tan_tilt
        px, py, pz = p
        vx, vy, vz = v
        fx, fy, fz = f
        ix, iy, iz = integ
        for _ in range(n_sub):
            ex = vsx + (kpos * (psx - px) if usx else 0.0) - vx
            ey = vsy + (kpos * (psy - py) if usy else 0.0) - vy
            ez = vsz + (kpos * (psz - pz) if usz else 0.0) - vz
            # demanded specific thrust f = a - g e_z, bounded by total thrust and tilt
            dx = afx + kph * ex + ix
            dy = afy + kph * ey + iy
            dz = afz + kpv * ez + iz - G
            vert = -dz
            saturated = False
            if vert < 0.1 * G:  # never demand pushing down: keep some thrust
                vert = 0.1 * G
                saturated = True
            elif vert > f_max:
                vert = f_max
                saturated = True
            dz = -vert
            cap = min(vert * tan_tilt, math.sqrt(max(f_max2 - vert * vert, 0.0)))
            hn = math.sqrt(dx * dx + dy * dy)
            if hn > cap:
                dx *= cap / hn
                dy *= cap / hn
                saturated = True
            if not saturated:  # anti-windup: integrate only while the demand is feasible
                ix += kih * ex
                iy += kih * ey
                iz += kiv * ez
            fx += alpha * (dx - fx)
            fy += alpha * (dy - fy)
            fz += alpha * (dz - fz)
            ax_, ay_, az_ = vx - wx, vy - wy, vz - wz
            k_d = c1 + c2 * math.sqrt(ax_ * ax_ + ay_ * ay_ + az_ * az_)
            vx += (fx - k_d * ax_) * h
            vy += (fy - k_d * ay_) * h
            vz += (fz + G - k_d * az_) * h
            px += vx * h
            py += vy * h
            pz += vz * h
        self._p = [px, py, pz]
        self._v = [vx, vy, vz]
        self._f = [fx, fy, fz]
        self._i = [ix, iy, iz]
        self._t += dt_s
        self._a = [(vx - v0x) / dt_s, (vy - v0y) / dt_s, (vz - v0z) / dt_s]
        self._state = self._make_state()
        return self._state
