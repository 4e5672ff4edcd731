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

from companion.planner.limits import GeofenceConfig
from companion.planner.types import ObstacleSet
from companion.scenario.models import BouncingMotion, CircularMotion, LinearMotion, ObstacleConfig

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
        self._moving = [i for i, o in enumerate(self._cfg) if o.motion is not None]
        self._bouncing = [
            i for i, o in enumerate(self._cfg) if isinstance(o.motion, BouncingMotion)
        ]
        for i, o in enumerate(self._cfg):
            m = o.motion
            if isinstance(m, LinearMotion | BouncingMotion):
                self._vel[i] = m.velocity_ned_mps
        self._p0 = self._pos.copy()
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
            s.ids, s.center_ned_m.copy(), s.velocity_ned_mps.copy(), s.radius_m.copy(),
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
        if self._moving:
            self._eval_closed_form(t_s)

    def _eval_closed_form(self, t: float) -> None:
        for i in self._moving:
            m = self._cfg[i].motion
            if isinstance(m, LinearMotion):
                v = m.velocity_ned_mps
                self._pos[i, 0] = self._p0[i, 0] + v[0] * t
                self._pos[i, 1] = self._p0[i, 1] + v[1] * t
                self._pos[i, 2] = self._p0[i, 2] + v[2] * t
            elif isinstance(m, CircularMotion):
                w = m.speed_mps / m.radius_m * (1.0 if m.clockwise else -1.0)
                th = math.radians(m.start_angle_deg) + w * t
                c, s = math.cos(th), math.sin(th)
                self._pos[i, 0] = m.center_ne_m[0] + m.radius_m * c
                self._pos[i, 1] = m.center_ne_m[1] + m.radius_m * s
                self._pos[i, 2] = self._p0[i, 2]
                self._vel[i, 0] = -m.radius_m * w * s
                self._vel[i, 1] = m.radius_m * w * c
                self._vel[i, 2] = 0.0

    def _bounce_step(self, h: float) -> None:
        ws = self._ws
        cn, ce = ws.center_ne_m
        for i in self._bouncing:
            p = self._pos[i]
            v = self._vel[i]
            p += v * h
            r = self._radius[i]
            hh = self._hh[i]
            dn, de = p[0] - cn, p[1] - ce
            rad = math.hypot(dn, de)
            lim = ws.radius_m - r
            if rad > lim and rad > 1e-9:
                un, ue = dn / rad, de / rad
                vn = v[0] * un + v[1] * ue
                if vn > 0.0:
                    v[0] -= 2.0 * vn * un
                    v[1] -= 2.0 * vn * ue
                p[0] = cn + un * (2.0 * lim - rad) if rad < 2 * lim else cn
                p[1] = ce + ue * (2.0 * lim - rad) if rad < 2 * lim else ce
            top = -(ws.max_altitude_m - r - hh)  # z of the highest allowed centre
            bot = -(ws.min_altitude_m + r + hh)
            if p[2] < top:
                p[2] = 2.0 * top - p[2]
                v[2] = abs(v[2])
            elif p[2] > bot:
                p[2] = 2.0 * bot - p[2]
                v[2] = -abs(v[2])
