"""The scenario's obstacles in simulated time (pure, deterministic).

``World.advance_to(t)`` moves every obstacle to time ``t`` (never backwards) and
``snapshot()`` returns them as one :class:`~companion.planner.types.ObstacleSet`. Linear and
circular motion are evaluated in closed form; bouncing motion is integrated in fixed steps
of at most ``max_step_s`` with specular reflection off the workspace's cylindrical wall,
floor and ceiling (the obstacle's surface, not its centre, touches them), so the result
does not depend on how often the world is advanced beyond that step.
"""

from __future__ import annotations

import math

import numpy as np

from companion.mission.models import BouncingMotion, CircularMotion, LinearMotion, ObstacleConfig
from companion.planner.limits import GeofenceConfig
from companion.planner.types import ObstacleSet

__all__ = ["World"]


class World:
    def __init__(
        self, obstacles: list[ObstacleConfig], workspace: GeofenceConfig, max_step_s: float = 0.02
    ) -> None:
        self._cfg = list(obstacles)
        self._ws = workspace
        self._max_step = max_step_s
        n = len(self._cfg)
        self._t = 0.0
        self._pos = np.array([o.center_ned_m for o in self._cfg], dtype=np.float64).reshape(n, 3)
        self._vel = np.zeros((n, 3))
        self._radius = np.array([o.radius_m for o in self._cfg], dtype=np.float64)
        self._hh = np.array([o.half_height_m for o in self._cfg], dtype=np.float64)
        self._radius_l = self._radius.tolist()
        self._hh_l = self._hh.tolist()
        # closed-form movers: (index, kind, constants), evaluated with plain floats
        self._circles: list[tuple[int, float, float, float, float, float]] = []
        self._lines: list[tuple[int, float, float, float, float, float, float]] = []
        self._bouncing = [
            i for i, o in enumerate(self._cfg) if isinstance(o.motion, BouncingMotion)
        ]
        for i, o in enumerate(self._cfg):
            m = o.motion
            if isinstance(m, LinearMotion | BouncingMotion):
                self._vel[i] = m.velocity_ned_mps
        for i, o in enumerate(self._cfg):
            m = o.motion
            if isinstance(m, CircularMotion):
                w = m.speed_mps / m.radius_m * (1.0 if m.clockwise else -1.0)
                th0 = math.radians(m.start_angle_deg)
                self._circles.append((i, m.center_ne_m[0], m.center_ne_m[1], m.radius_m, w, th0))
                self._pos[i, 2] = o.center_ned_m[2]
            elif isinstance(m, LinearMotion):
                x0, y0, z0 = o.center_ned_m
                vx, vy, vz = m.velocity_ned_mps
                self._lines.append((i, x0, y0, z0, vx, vy, vz))
        self._eval_closed_form(0.0)
        self._snapshot = ObstacleSet(
            tuple(o.id for o in self._cfg), self._pos, self._vel, self._radius, self._hh
        )

    @property
    def t_s(self) -> float:
        return self._t

    @property
    def configs(self) -> list[ObstacleConfig]:
        return self._cfg

    def snapshot(self) -> ObstacleSet:
        """The obstacles now. The arrays are the world's own: read them, do not keep them."""
        return self._snapshot

    def copy_snapshot(self) -> ObstacleSet:
        s = self._snapshot
        return ObstacleSet(
            s.ids,
            s.center_ned_m.copy(),
            s.velocity_ned_mps.copy(),
            s.radius_m.copy(),
            s.half_height_m.copy(),
        )

    def advance_to(self, t_s: float) -> None:
        if t_s < self._t:
            raise ValueError(f"world cannot go back in time ({t_s} < {self._t})")
        if self._bouncing:
            while self._t < t_s:
                h = min(self._max_step, t_s - self._t)
                self._bounce_step(h)
                self._t += h
        self._t = t_s
        if self._circles or self._lines:
            self._eval_closed_form(t_s)

    def _eval_closed_form(self, t: float) -> None:
        pos, vel = self._pos, self._vel
        for i, x0, y0, z0, vx, vy, vz in self._lines:
            pos[i] = (x0 + vx * t, y0 + vy * t, z0 + vz * t)
        for i, cn, ce, r, w, th0 in self._circles:
            th = th0 + w * t
            c, s = math.cos(th), math.sin(th)
            pos[i, 0] = cn + r * c
            pos[i, 1] = ce + r * s
            vel[i] = (-r * w * s, r * w * c, 0.0)

    def _bounce_step(self, h: float) -> None:
        ws = self._ws
        cn, ce = ws.center_ne_m
        pos, vel = self._pos, self._vel
        for i in self._bouncing:
            px, py, pz = pos[i].tolist()
            vx, vy, vz = vel[i].tolist()
            px += vx * h
            py += vy * h
            pz += vz * h
            r = self._radius_l[i]
            hh = self._hh_l[i]
            dn, de = px - cn, py - ce
            rad = math.sqrt(dn * dn + de * de)
            lim = ws.radius_m - r
            if rad > lim and rad > 1e-9:
                un, ue = dn / rad, de / rad
                vn = vx * un + vy * ue
                if vn > 0.0:
                    vx -= 2.0 * vn * un
                    vy -= 2.0 * vn * ue
                back = 2.0 * lim - rad if rad < 2.0 * lim else 0.0
                px = cn + un * back
                py = ce + ue * back
            top = -(ws.max_altitude_m - r - hh)  # z of the highest allowed centre
            bot = -(ws.min_altitude_m + r + hh)
            if pz < top:
                pz = 2.0 * top - pz
                vz = abs(vz)
            elif pz > bot:
                pz = 2.0 * bot - pz
                vz = -abs(vz)
            pos[i] = (px, py, pz)
            vel[i] = (vx, vy, vz)
