"""The FPID-APFM step, and the classic fixed-gain APF baseline.

Theory of operation
-------------------
Every control tick ``step(state, obstacles)`` turns the vehicle state and the obstacles
into one velocity + acceleration setpoint. Inside, in order:

1. **Reference governor.** The nominal path is sampled at path time ``tau``. ``tau``
   advances at the rate of the clock while the vehicle is within ``lead_m`` of the
   reference, slower beyond, and stops at ``max_lead_m``: the reference waits for a vehicle
   that an obstacle, a trap or the wind has held back, instead of running away.
2. **Errors.** ``e = |q - q_d|`` and its rate ``de = (q - q_d) . (v - v_d) / e`` (exact,
   no finite difference), normalised by ``error_scale_m`` / ``error_rate_scale_mps``.
3. **Gains.** FPID-APFM: the compiled fuzzy system maps (e, de) to k_a, k_b, zeta (paper
   section 4). Classic: fixed gains.
4. **Forces.** ``F = F_att(k_a) + F_rep(k_b)`` (eq 7-9, :mod:`companion.planner.field`).
   The FPID planner uses obstacle velocities (closing speed); the classic one does not.
5. **Local minima.** When the vehicle is stalled (slow, far from the reference, inside a
   repulsive field) for ``stall_time_s``, an escape episode starts: the attraction is
   replaced, in the horizontal plane, by boundary following, a velocity of
   ``follow_speed_mps`` along the tangent of the obstacles (the repulsion's direction, or
   the nearest obstacle's normal, turned 90 degrees about the vertical, in one sense of
   rotation per episode: a vortex field) plus a stand-off correction toward
   ``follow_clearance_m``; the repulsion stays. The episode ends once the straight line to
   the reference is clear of obstacles; after ``max_episode_s`` the sense flips. Keeping
   one sense around every obstacle takes the vehicle out of concave traps (a U) the way a
   bug algorithm does. FPID only.
6. **Control law (damping zeta).** A unit mass in the field, damped relative to the
   reference velocity::

       a_cmd = a_d + F + 2 zeta sqrt(k_a) (v_d - v)

   Without obstacles the tracking error then obeys ``e'' + 2 zeta sqrt(k_a) e' + k_a e = 0``:
   ``sqrt(k_a)`` is the natural frequency and ``zeta`` exactly the damping ratio, so a
   higher zeta means a more damped, slower convergence (paper section 4.3).
7. **Limits.** ``a_cmd`` is clamped into the acceleration limits
   (:func:`~companion.planner.limits.limit_accel`); the velocity setpoint integrates it
   from the previous setpoint, ``v_sp = v_sp_prev + a dt``, held within ``leash_mps`` of
   the measured velocity (no wind-up when the vehicle cannot follow), then clipped at the
   geofence (braking distance) and to the speed limits. The acceleration setpoint is the
   limited ``a_cmd`` with any component that pushes against a clipped velocity removed,
   limited again. Non-finite inputs, or a non-finite intermediate, give brake-and-hold.

The setpoint goes to the autopilot as velocity plus acceleration feed-forward
(SET_POSITION_TARGET_LOCAL_NED); the autopilot's own velocity loop closes it.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
from pydantic import Field, model_validator

from companion.config import StrictModel, config_dir
from companion.planner.field import RepulsionParams, RepulsionResult, repulsive_force
from companion.planner.limits import (
    Fence,
    FenceClip,
    GeofenceConfig,
    Limits,
    LimitsConfig,
    fence_limit_velocity,
    limit_accel,
    limit_velocity,
)
from companion.planner.paths import NominalPath
from companion.planner.types import (
    FloatArray,
    ObstacleSet,
    Setpoint,
    SetpointMode,
    VehicleState,
)

__all__ = [
    "EscapeConfig",
    "FixedGains",
    "Planner",
    "PlannerConfig",
    "PlannerDiagnostics",
    "PlannerSnapshot",
    "ReferenceConfig",
    "RepulsionConfig",
]


class FixedGains(StrictModel):
    """Gains of the classic APF baseline (and the fallback if no fuzzy system is given)."""

    k_a: float = Field(0.5, gt=0, description="attractive gain, 1/s^2")
    k_b: float = Field(5.0, gt=0, description="repulsive gain, m^4/s^2")
    zeta: float = Field(1.0, gt=0, description="damping ratio")


class RepulsionConfig(StrictModel):
    scale_factor: float = Field(4.0, gt=0, description="nf: d0 = obstacle radius * nf")
    d0_min_m: float = Field(3.0, gt=0, description="floor of the influence distance d0, m")
    d_min_m: float = Field(0.05, gt=0, description="floor of the distance in eq 8, m")
    closing_horizon_s: float = Field(
        1.5, ge=0, description="look-ahead along the closing speed (FPID only), s"
    )


class ReferenceConfig(StrictModel):
    lead_m: float = Field(4.0, gt=0, description="reference runs at full rate within this, m")
    max_lead_m: float = Field(10.0, gt=0, description="reference stops beyond this, m")

    @model_validator(mode="after")
    def _order(self) -> ReferenceConfig:
        if self.max_lead_m <= self.lead_m:
            raise ValueError("max_lead_m must be greater than lead_m")
        return self


class EscapeConfig(StrictModel):
    enabled: bool = True
    stall_speed_mps: float = Field(0.4, gt=0, description="below this speed counts as stalled")
    stall_time_s: float = Field(2.0, gt=0, description="stalled this long starts an escape")
    min_error_m: float = Field(1.5, gt=0, description="only a stall this far from q_d counts")
    follow_speed_mps: float = Field(1.5, gt=0, description="speed along the obstacle, m/s")
    follow_clearance_m: float = Field(1.5, gt=0, description="stand-off while following, m")
    follow_gain_per_s: float = Field(
        0.8, gt=0, description="stand-off correction: speed per metre of error, 1/s"
    )
    velocity_gain_per_s: float = Field(1.5, gt=0, description="escape velocity loop, 1/s")
    max_episode_s: float = Field(40.0, gt=0, description="then the rotation sense flips, s")
    min_episode_s: float = Field(1.0, ge=0, description="an episode lasts at least this, s")
    clear_margin_m: float = Field(0.5, ge=0, description="line of sight clear by this, m")


class PlannerConfig(StrictModel):
    """Everything the planner needs besides the limits, the geofence and the path."""

    kind: Literal["fpid", "classic"] = "fpid"
    rate_hz: float = Field(50.0, gt=0, le=1000, description="control rate, Hz")
    vehicle_radius_m: float = Field(0.3, ge=0, description="m, for clearance")
    error_scale_m: float = Field(6.0, gt=0, description="e = |error| / this, clipped to 1")
    error_rate_scale_mps: float = Field(
        2.0, gt=0, description="de = d|error|/dt / this, clipped to [-1, 1]"
    )
    leash_mps: float = Field(
        1.5, gt=0, description="max velocity setpoint offset from measured velocity, m/s"
    )
    fuzzy_file: str = Field(
        "fuzzy/default.toml", description="fuzzy system, relative to configs/ or absolute"
    )
    classic_gains: FixedGains = FixedGains()
    repulsion: RepulsionConfig = RepulsionConfig()
    reference: ReferenceConfig = ReferenceConfig()
    escape: EscapeConfig = EscapeConfig()

    def fuzzy_path(self, base: Path | None = None) -> Path:
        p = Path(self.fuzzy_file)
        if p.is_absolute():
            return p
        return (base or config_dir()) / p


class GainSchedule(Protocol):
    """What the FPID planner needs of a fuzzy system: normalised (e, de) -> gains."""

    def evaluate(self, e: float, de: float) -> tuple[float, float, float]: ...


@dataclass(slots=True)
class PlannerDiagnostics:
    """What the planner knew and decided on its last tick."""

    t_s: float = math.nan
    tau_s: float = 0.0
    e_m: float = 0.0
    de_mps: float = 0.0
    e_norm: float = 0.0
    de_norm: float = 0.0
    k_a: float = math.nan
    k_b: float = math.nan
    zeta: float = math.nan
    reference_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    min_clearance_m: float = math.inf
    active_obstacles: int = 0
    escape_active: bool = False
    escape_episodes: int = 0
    fence_clipped: bool = False
    mode: SetpointMode = SetpointMode.TRACK


@dataclass(slots=True)
class _Escape:
    active: bool = False
    stall_s: float = 0.0
    episode_s: float = 0.0
    sense: float = 1.0
    episodes: int = 0


@dataclass(slots=True)
class _State:
    t_prev: float | None = None
    tau: float = 0.0
    ref: tuple[float, float, float] | None = None  # reference point of the last tick
    v_ref: tuple[float, float, float] | None = None
    escape: _Escape = field(default_factory=_Escape)


@dataclass(frozen=True, slots=True)
class PlannerSnapshot:
    """What :meth:`Planner.snapshot` keeps: opaque to callers."""

    state: _State
    diagnostics: PlannerDiagnostics


class Planner:
    """FPID-APFM (``kind="fpid"``) or the classic APF (``kind="classic"``).

    Stateful only in what a control loop must remember: the path time, the previous
    velocity setpoint and the escape episode. Never touches a clock, socket or file.
    """

    def __init__(
        self,
        config: PlannerConfig,
        limits: LimitsConfig,
        fence: GeofenceConfig,
        path: NominalPath,
        fis: GainSchedule | None = None,
    ) -> None:
        self.config = config
        self.limits = limits
        self._lim = Limits.of(limits)
        self._fence = Fence.of(fence, self._lim)
        self.fence = fence
        self.path = path
        fpid = config.kind == "fpid"
        if fpid and fis is None:
            raise ValueError("the fpid planner needs a compiled fuzzy system (fis)")
        self._schedule = fis.evaluate if fpid and fis is not None else None
        rep = config.repulsion
        self._rep = RepulsionParams(
            scale_factor=rep.scale_factor,
            d0_min_m=rep.d0_min_m,
            d_min_m=rep.d_min_m,
            vehicle_radius_m=config.vehicle_radius_m,
            closing_horizon_s=rep.closing_horizon_s if fpid else 0.0,
        )
        self._escape_on = fpid and config.escape.enabled
        self._dt_nominal = 1.0 / config.rate_hz
        self._s = _State()
        self.diagnostics = PlannerDiagnostics()

    # ------------------------------------------------------------------ public
    @property
    def kind(self) -> str:
        return self.config.kind

    @property
    def path_time_s(self) -> float:
        return self._s.tau

    @property
    def path_done(self) -> bool:
        return self._s.tau >= self.path.duration_s

    def reset(self, *, keep_path_time: bool = False) -> None:
        """Forget the loop's state. ``keep_path_time`` keeps the progress along the path
        (``tau``), so a reset mid-flight does not send the vehicle back to the start."""
        tau = self._s.tau
        self._s = _State()
        if keep_path_time:
            self._s.tau = tau
        self.diagnostics = PlannerDiagnostics()

    def snapshot(self) -> PlannerSnapshot:
        """The planner's whole memory between steps (a copy): :meth:`restore` returns to it,
        so a caller can try a step and take it back (the replay does)."""
        return PlannerSnapshot(copy.deepcopy(self._s), copy.copy(self.diagnostics))

    def restore(self, snapshot: PlannerSnapshot) -> None:
        """Back to the memory :meth:`snapshot` took (which stays usable again)."""
        self._s = copy.deepcopy(snapshot.state)
        self.diagnostics = copy.copy(snapshot.diagnostics)

    def brake(self, t_s: float) -> Setpoint:
        """Brake to zero velocity and hold: the answer to stale or bad inputs."""
        self._s.v_ref = None  # re-anchor on the measured velocity when tracking resumes
        self._s.t_prev = t_s
        self.diagnostics.mode = SetpointMode.BRAKE_HOLD
        self.diagnostics.t_s = t_s
        return Setpoint(
            t_s=t_s,
            velocity_ned_mps=np.zeros(3),
            accel_ned_mps2=np.zeros(3),
            yaw_rate_rps=0.0,
            mode=SetpointMode.BRAKE_HOLD,
        )

    def step(self, state: VehicleState, obstacles: ObstacleSet) -> Setpoint:
        """One control tick. Always returns a finite setpoint inside every limit."""
        p = state.position_ned_m
        v = state.velocity_ned_mps
        px, py, pz = p.tolist()
        vx, vy, vz = v.tolist()
        t = state.t_s
        isfinite = math.isfinite
        if not (
            isfinite(t)
            and isfinite(px)
            and isfinite(py)
            and isfinite(pz)
            and isfinite(vx)
            and isfinite(vy)
            and isfinite(vz)
        ):
            return self.brake(t if math.isfinite(t) else 0.0)
        s = self._s
        cfg = self.config
        if s.t_prev is None:
            dt = self._dt_nominal
        else:
            dt = t - s.t_prev
            if dt <= 0.0:
                dt = self._dt_nominal * 1e-3  # duplicate stamp: a tiny step, no jump
            dt = min(dt, 0.5)
        s.t_prev = t

        # 1. reference governor (on the distance to the last tick's reference point)
        ref = cfg.reference
        if s.ref is None:
            s.ref = self.path.sample(s.tau)[0]
        qx, qy, qz = s.ref
        rho = math.sqrt((px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2)
        rate = min(max((ref.max_lead_m - rho) / (ref.max_lead_m - ref.lead_m), 0.0), 1.0)
        s.tau = min(s.tau + rate * dt, self.path.duration_s)
        (qx, qy, qz), (wx, wy, wz), (bx, by, bz) = self.path.sample(s.tau)
        s.ref = (qx, qy, qz)
        wx *= rate
        wy *= rate
        wz *= rate
        r2 = rate * rate
        bx *= r2
        by *= r2
        bz *= r2

        # 2. errors
        ex, ey, ez = px - qx, py - qy, pz - qz
        e = math.sqrt(ex * ex + ey * ey + ez * ez)
        de = (ex * (vx - wx) + ey * (vy - wy) + ez * (vz - wz)) / e if e > 1e-9 else 0.0
        e_n = min(e / cfg.error_scale_m, 1.0)
        de_n = min(max(de / cfg.error_rate_scale_mps, -1.0), 1.0)

        # 3. gains
        if self._schedule is not None:
            k_a, k_b, zeta = self._schedule(e_n, de_n)
        else:
            g = cfg.classic_gains
            k_a, k_b, zeta = g.k_a, g.k_b, g.zeta

        # 4. forces
        fax, fay, faz = -k_a * ex, -k_a * ey, -k_a * ez
        rep = repulsive_force(p, v, obstacles, k_b, self._rep)
        frx, fry, frz = rep.fx, rep.fy, rep.fz
        fx, fy, fz = fax + frx, fay + fry, faz + frz

        # 5. local minima
        esc = s.escape
        # the detector only has work while stalled, escaping or inside a repulsive field
        escaping = (
            self._escape_on and (esc.active or esc.stall_s > 0.0 or rep.active > 0)
        ) and self._escape_update(
            dt,
            e,
            math.hypot(vx, vy),
            rep.active,
            frx,
            fry,
            fax,
            fay,
            p,
            (qx, qy, qz),
            obstacles,
        )

        # 6. control law
        c = 2.0 * zeta * math.sqrt(k_a)
        az = bz + fz + c * (wz - vz)
        if escaping:
            ax, ay = self._follow_accel(vx, vy, rep)
            ax += frx
            ay += fry
        else:
            ax = bx + fx + c * (wx - vx)
            ay = by + fy + c * (wy - vy)

        # 7. limits
        lim = self._lim
        ax, ay, az = limit_accel(ax, ay, az, lim)
        if s.v_ref is None:
            rx, ry, rz = vx, vy, vz
        else:
            rx, ry, rz = s.v_ref
        cx, cy, cz = rx + ax * dt, ry + ay * dt, rz + az * dt
        ox, oy, oz = cx - vx, cy - vy, cz - vz
        off = math.sqrt(ox * ox + oy * oy + oz * oz)
        if off > cfg.leash_mps:
            k = cfg.leash_mps / off
            cx, cy, cz = vx + ox * k, vy + oy * k, vz + oz * k
        clip = fence_limit_velocity(px, py, pz, cx, cy, cz, self._fence)
        sx, sy, sz = limit_velocity(clip.vx, clip.vy, clip.vz, lim)
        if clip.clipped or (sx, sy, sz) != (clip.vx, clip.vy, clip.vz):
            ax, ay, az = _drop_pushing(ax, ay, az, clip, sx, sy, sz)
            # dropping parts only shrinks the lateral part, but moving a_z toward 0 can
            # tighten the tilt and thrust caps: limit again
            ax, ay, az = limit_accel(ax, ay, az, lim)
        if not (
            isfinite(sx)
            and isfinite(sy)
            and isfinite(sz)
            and isfinite(ax)
            and isfinite(ay)
            and isfinite(az)
        ):
            return self.brake(t)
        s.v_ref = (sx, sy, sz)

        d = self.diagnostics
        d.t_s = t
        d.tau_s = s.tau
        d.e_m = e
        d.de_mps = de
        d.e_norm = e_n
        d.de_norm = de_n
        d.k_a, d.k_b, d.zeta = k_a, k_b, zeta
        d.reference_ned_m = (qx, qy, qz)
        d.min_clearance_m = rep.min_clearance_m
        d.active_obstacles = rep.active
        d.escape_active = s.escape.active
        d.escape_episodes = s.escape.episodes
        d.fence_clipped = clip.clipped
        d.mode = SetpointMode.ESCAPE if s.escape.active else SetpointMode.TRACK
        return Setpoint(
            t_s=t,
            velocity_ned_mps=np.array((sx, sy, sz)),
            accel_ned_mps2=np.array((ax, ay, az)),
            yaw_rate_rps=0.0,
            mode=d.mode,
        )

    # ----------------------------------------------------------------- escape
    def _escape_update(
        self,
        dt: float,
        e: float,
        speed_h: float,
        active: int,
        frx: float,
        fry: float,
        fax: float,
        fay: float,
        p: FloatArray,
        q: tuple[float, float, float],
        obstacles: ObstacleSet,
    ) -> bool:
        """Advance the stall detector and the escape episode; True while escaping."""
        cfg = self.config.escape
        es = self._s.escape
        if not es.active:
            stalled = e > cfg.min_error_m and speed_h < cfg.stall_speed_mps and active > 0
            es.stall_s = es.stall_s + dt if stalled else 0.0
            if es.stall_s < cfg.stall_time_s:
                return False
            es.active = True
            es.episode_s = 0.0
            es.episodes += 1
            # circulate toward the side the reference lies on; a tie keeps the last sense
            cross = frx * fay - fry * fax
            if abs(cross) > 1e-6 * (1.0 + math.hypot(frx, fry) * math.hypot(fax, fay)):
                es.sense = -1.0 if cross > 0 else 1.0
        es.episode_s += dt
        if es.episode_s >= cfg.min_episode_s and self._line_of_sight_clear(p, q, obstacles):
            es.active = False
            es.stall_s = 0.0
            return False
        if es.episode_s >= cfg.max_episode_s:
            es.sense = -es.sense
            es.episode_s = 0.0
        return True

    def _follow_accel(self, vx: float, vy: float, rep: RepulsionResult) -> tuple[float, float]:
        """Boundary following: along the obstacles' tangent at a stand-off distance."""
        cfg = self.config.escape
        n = math.hypot(rep.fx, rep.fy)
        if n > 1e-9:
            nx, ny = rep.fx / n, rep.fy / n
        else:
            nh = math.hypot(rep.near_nx, rep.near_ny)
            if nh < 1e-9:
                return 0.0, 0.0
            nx, ny = rep.near_nx / nh, rep.near_ny / nh
        sense = self._s.escape.sense
        # z x n (NED, z down) turns n by +90 deg seen from above
        tx, ty = -ny * sense, nx * sense
        radial = cfg.follow_gain_per_s * (cfg.follow_clearance_m - rep.min_clearance_m)
        radial = max(-cfg.follow_speed_mps, min(cfg.follow_speed_mps, radial))
        ux = cfg.follow_speed_mps * tx + radial * nx
        uy = cfg.follow_speed_mps * ty + radial * ny
        k = cfg.velocity_gain_per_s
        return k * (ux - vx), k * (uy - vy)

    def _line_of_sight_clear(
        self, p: FloatArray, q: tuple[float, float, float], obstacles: ObstacleSet
    ) -> bool:
        """Is the straight segment from ``p`` to ``q`` clear of every obstacle by a margin?

        Obstacles whose bounding sphere cannot reach the segment are dropped first (one
        vectorised pass), then the rest are checked at points 0.25 m apart along it.
        """
        if obstacles.count == 0:
            return True
        qa = np.asarray(q)
        seg = qa - p
        length = float(np.linalg.norm(seg))
        margin = self.config.vehicle_radius_m + self.config.escape.clear_margin_m
        mid = p + 0.5 * seg
        reach = obstacles.radius_m + obstacles.half_height_m + margin + 0.5 * length
        d_mid = np.linalg.norm(obstacles.center_ned_m - mid, axis=1)
        near = d_mid < reach
        if not near.any():
            return True
        centers = obstacles.center_ned_m[near]
        radii = obstacles.radius_m[near]
        hh = obstacles.half_height_m[near][None, :]
        n = max(2, min(200, int(length / 0.25) + 2))
        f = np.linspace(0.0, 1.0, n)[:, None]
        pts = p + f * seg  # (n, 3)
        rel = pts[:, None, :] - centers[None, :, :]  # (n, M, 3)
        rel[..., 2] -= np.clip(rel[..., 2], -hh, hh)
        dist = np.sqrt(np.einsum("ijk,ijk->ij", rel, rel)) - radii[None, :]
        return bool(dist.min() > margin)


def _drop_pushing(
    ax: float,
    ay: float,
    az: float,
    clip: FenceClip,
    sx: float,
    sy: float,
    sz: float,
) -> tuple[float, float, float]:
    """Remove acceleration components that push against a clipped velocity.

    At the fence the outward component goes (the velocity was clipped to what can still be
    braked); at a speed limit the component along the (limited) velocity goes.
    """
    if clip.radial_normal is not None:
        ux, uy = clip.radial_normal
        a_out = ax * ux + ay * uy
        if a_out > 0.0:
            ax -= a_out * ux
            ay -= a_out * uy
    if clip.top and az < 0.0:
        az = 0.0
    if clip.bottom and az > 0.0:
        az = 0.0
    if (sx, sy) != (clip.vx, clip.vy):  # horizontal speed limit
        h = math.hypot(sx, sy)
        if h > 1e-9:
            a_along = (ax * sx + ay * sy) / h
            if a_along > 0.0:
                ax -= a_along * sx / h
                ay -= a_along * sy / h
    if sz != clip.vz and sz * az > 0.0:  # vertical speed limit
        az = 0.0
    return ax, ay, az
