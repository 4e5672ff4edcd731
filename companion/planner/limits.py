"""Limits on every setpoint, and the cylindrical geofence (paper section 2.3).

Acceleration (NED, m/s^2, the kinematic acceleration the setpoint asks for). The specific
thrust the vehicle must produce is ``f = a - g e_z`` (e_z points down), so
``|f| = sqrt(a_xy^2 + (g - a_z)^2)``. The limits, applied in this order, each only clamping
``a_z`` into its interval or shrinking ``|a_xy|`` (never turning it):

1. vertical: ``-a_up <= a_z <= a_down``, where ``a_up = min(max_accel_up, f_max - g)`` and
   ``f_max = k_t V_max / m`` is eq 3's thrust bound as a specific force (times a margin
   kept for attitude control);
2. lateral acceleration, eq 4: ``|a_xy| <= a_lat_max``;
3. tilt: the thrust vector leans ``atan(|a_xy| / (g - a_z))``, so
   ``|a_xy| <= (g - a_z) tan(tilt_max)``;
4. thrust, eq 3: ``|a_xy| <= sqrt(f_max^2 - (g - a_z)^2)`` (vertical keeps priority: the
   altitude is the safety-critical axis).

Velocity: ``|v_xy| <= v_h_max`` (scaled, direction kept), ``-v_up <= v_z <= v_down``.

Geofence: a vertical cylinder (centre, radius) between two altitudes, with a margin. A
setpoint never asks for more outward speed than the vehicle can brake to zero before the
margin: ``v_out <= sqrt(2 a_brake dist)``, and the point where straight-line braking from
the commanded horizontal velocity would stop, ``p + v |v| / (2 a_brake)``, lies inside the
margin too (a tangential velocity also leaves a circle); at or beyond the margin it asks
for inward motion. ``a_brake`` is a fraction of the limited accelerations, so the braking
is within limits too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from pydantic import Field, model_validator

from companion.config import StrictModel

__all__ = [
    "GRAVITY_MPS2",
    "Fence",
    "FenceClip",
    "GeofenceConfig",
    "Limits",
    "LimitsConfig",
    "fence_limit_velocity",
    "limit_accel",
    "limit_velocity",
    "setpoint_violations",
]

GRAVITY_MPS2 = 9.80665


class LimitsConfig(StrictModel):
    """Dynamic limits of the vehicle, enforced on every setpoint."""

    max_speed_horizontal_mps: float = Field(8.0, gt=0, description="m/s")
    max_speed_up_mps: float = Field(3.0, gt=0, description="m/s")
    max_speed_down_mps: float = Field(2.0, gt=0, description="m/s")
    max_accel_lateral_mps2: float = Field(4.0, gt=0, description="eq 4, m/s^2")
    max_accel_up_mps2: float = Field(4.0, gt=0, description="m/s^2 (also capped by thrust)")
    max_accel_down_mps2: float = Field(
        3.0, gt=0, lt=GRAVITY_MPS2, description="m/s^2, < g so thrust stays positive"
    )
    max_tilt_deg: float = Field(35.0, gt=0, lt=80, description="max roll/tilt angle, deg")
    mass_kg: float = Field(1.5, gt=0, description="vehicle mass, kg")
    thrust_coefficient_n_per_v: float = Field(
        2.0, gt=0, description="eq 3's k_t: total thrust per volt of motor voltage, N/V"
    )
    max_voltage_v: float = Field(16.8, gt=0, description="eq 3's V_max, V")
    thrust_margin: float = Field(
        0.8, gt=0, le=1, description="fraction of eq 3's thrust the planner may use"
    )

    @property
    def max_specific_thrust_mps2(self) -> float:
        """Eq 3 as an acceleration: ``margin * k_t V_max / m``."""
        return (
            self.thrust_margin * self.thrust_coefficient_n_per_v * self.max_voltage_v / self.mass_kg
        )

    @property
    def effective_accel_up_mps2(self) -> float:
        return min(self.max_accel_up_mps2, self.max_specific_thrust_mps2 - GRAVITY_MPS2)

    @model_validator(mode="after")
    def _thrust_can_hover(self) -> LimitsConfig:
        f = self.max_specific_thrust_mps2
        if f <= GRAVITY_MPS2 * 1.05:
            msg = (
                f"thrust_margin * thrust_coefficient_n_per_v * max_voltage_v / mass_kg = "
                f"{f:.2f} m/s^2: must exceed 1.05 g so the vehicle can hover and climb"
            )
            raise ValueError(msg)
        return self


class GeofenceConfig(StrictModel):
    """Cylindrical workspace: vertical axis through (north, east), between two altitudes."""

    center_ne_m: tuple[float, float] = Field((0.0, 0.0), description="axis position N, E, m")
    radius_m: float = Field(50.0, gt=0, description="m")
    min_altitude_m: float = Field(2.0, ge=0, description="above the local origin, m")
    max_altitude_m: float = Field(60.0, gt=0, description="above the local origin, m")
    margin_m: float = Field(1.0, ge=0, description="braking must end this far inside, m")
    brake_fraction: float = Field(
        0.5, gt=0, le=1, description="fraction of the accel limits used to plan fence braking"
    )
    return_speed_gain_per_s: float = Field(
        1.0, gt=0, description="inward speed per metre beyond the margin, 1/s"
    )

    @model_validator(mode="after")
    def _sane(self) -> GeofenceConfig:
        if self.max_altitude_m - self.min_altitude_m <= 2 * self.margin_m:
            msg = "max_altitude_m - min_altitude_m must exceed twice margin_m"
            raise ValueError(msg)
        if self.radius_m <= self.margin_m:
            msg = "radius_m must exceed margin_m"
            raise ValueError(msg)
        return self

    def contains(self, north: float, east: float, down: float) -> bool:
        dn = north - self.center_ne_m[0]
        de = east - self.center_ne_m[1]
        alt = -down
        return (
            dn * dn + de * de <= self.radius_m * self.radius_m
            and self.min_altitude_m <= alt <= self.max_altitude_m
        )


@dataclass(frozen=True, slots=True)
class Limits:
    """:class:`LimitsConfig` with the derived constants computed once (hot-path form)."""

    config: LimitsConfig
    speed_h: float
    speed_up: float
    speed_down: float
    accel_lat: float
    accel_up: float  # min(max_accel_up, f_max - g)
    accel_down: float
    tan_tilt: float
    f_max: float  # eq 3 as a specific force, margin applied

    @staticmethod
    def of(cfg: LimitsConfig) -> Limits:
        return Limits(
            cfg,
            cfg.max_speed_horizontal_mps,
            cfg.max_speed_up_mps,
            cfg.max_speed_down_mps,
            cfg.max_accel_lateral_mps2,
            cfg.effective_accel_up_mps2,
            cfg.max_accel_down_mps2,
            math.tan(math.radians(cfg.max_tilt_deg)),
            cfg.max_specific_thrust_mps2,
        )


def limit_accel(ax: float, ay: float, az: float, lim: Limits) -> tuple[float, float, float]:
    """Clamp an acceleration setpoint into every limit (see the module docstring)."""
    if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)):
        return 0.0, 0.0, 0.0
    if az < -lim.accel_up:
        az = -lim.accel_up
    elif az > lim.accel_down:
        az = lim.accel_down
    vert = GRAVITY_MPS2 - az  # > 0 since max_accel_down < g
    f_max = lim.f_max
    cap = min(
        lim.accel_lat,
        vert * lim.tan_tilt,
        math.sqrt(max(f_max * f_max - vert * vert, 0.0)),
    )
    h = math.hypot(ax, ay)
    if h > cap:
        s = cap / h
        ax *= s
        ay *= s
    return ax, ay, az


def limit_velocity(vx: float, vy: float, vz: float, lim: Limits) -> tuple[float, float, float]:
    """Clamp a velocity setpoint into the speed limits (horizontal scaled, vertical clamped)."""
    if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)):
        return 0.0, 0.0, 0.0
    h = math.hypot(vx, vy)
    cap = lim.speed_h
    if h > cap:
        s = cap / h
        vx *= s
        vy *= s
    if vz < -lim.speed_up:
        vz = -lim.speed_up
    elif vz > lim.speed_down:
        vz = lim.speed_down
    return vx, vy, vz


def _allowed_outward(dist: float, a_brake: float, return_gain: float) -> float:
    """Largest outward speed that can still be braked to zero within ``dist``."""
    if dist > 0.0:
        return math.sqrt(2.0 * a_brake * dist)
    return return_gain * dist  # beyond the margin: negative, i.e. come back in


class FenceClip(NamedTuple):
    """A velocity after the fence, and which fence constraints clipped it."""

    vx: float
    vy: float
    vz: float
    radial_normal: tuple[float, float] | None  # outward unit normal if the wall clipped
    top: bool  # the ceiling clipped the upward speed
    bottom: bool  # the floor clipped the downward speed

    @property
    def clipped(self) -> bool:
        return self.radial_normal is not None or self.top or self.bottom


@dataclass(frozen=True, slots=True)
class Fence:
    """:class:`GeofenceConfig` with its braking constants computed once (hot-path form)."""

    config: GeofenceConfig
    cx: float
    cy: float
    radius_in: float  # radius - margin: braking ends here
    alt_top: float  # max altitude - margin
    alt_bottom: float  # min altitude + margin
    a_brake_h: float
    a_brake_top: float  # downward braking available below the ceiling
    a_brake_bottom: float  # upward braking available above the floor
    return_gain: float

    @staticmethod
    def of(cfg: GeofenceConfig, lim: Limits) -> Fence:
        b = cfg.brake_fraction
        return Fence(
            cfg,
            cfg.center_ne_m[0],
            cfg.center_ne_m[1],
            cfg.radius_m - cfg.margin_m,
            cfg.max_altitude_m - cfg.margin_m,
            cfg.min_altitude_m + cfg.margin_m,
            b * lim.accel_lat,
            b * lim.accel_down,
            b * lim.accel_up,
            cfg.return_speed_gain_per_s,
        )


def fence_limit_velocity(
    px: float,
    py: float,
    pz: float,
    vx: float,
    vy: float,
    vz: float,
    fence: Fence,
) -> FenceClip:
    """Clip the outward components of a velocity setpoint at the fence."""
    normal: tuple[float, float] | None = None
    top = bottom = False
    dx = px - fence.cx
    dy = py - fence.cy
    r = math.sqrt(dx * dx + dy * dy)
    gain = fence.return_gain
    if r > 1e-6:
        ux = dx / r
        uy = dy / r
        allowed = _allowed_outward(fence.radius_in - r, fence.a_brake_h, gain)
        v_out = vx * ux + vy * uy
        if v_out > allowed:
            corr = v_out - allowed
            vx -= corr * ux
            vy -= corr * uy
            normal = (ux, uy)
        # braking in a straight line from here must stop inside the wall too (a tangential
        # velocity also leaves a circle): the stop point p + v |v| / (2 a) within radius_in
        sp2 = vx * vx + vy * vy
        if sp2 > 1e-12 and r < fence.radius_in:
            sp = math.sqrt(sp2)
            reach = sp / (2.0 * fence.a_brake_h)  # stop point = p + reach * v
            sx = dx + reach * vx
            sy = dy + reach * vy
            r_in = fence.radius_in
            if sx * sx + sy * sy > r_in * r_in:
                # the largest stopping distance k along u = v/|v| that stays inside
                wx, wy = vx / sp, vy / sp
                pu = dx * wx + dy * wy
                k = -pu + math.sqrt(max(pu * pu - r * r + r_in * r_in, 0.0))
                scale = math.sqrt(2.0 * fence.a_brake_h * k) / sp
                vx *= scale
                vy *= scale
                normal = (ux, uy)
    alt = -pz
    # top: upward speed (-vz) limited by the distance to the ceiling, braking downward
    allowed_up = _allowed_outward(fence.alt_top - alt, fence.a_brake_top, gain)
    if -vz > allowed_up:
        vz = -allowed_up
        top = True
    # bottom: downward speed limited by the distance to the floor, braking upward
    allowed_down = _allowed_outward(alt - fence.alt_bottom, fence.a_brake_bottom, gain)
    if vz > allowed_down:
        vz = allowed_down
        bottom = True
    return FenceClip(vx, vy, vz, normal, top, bottom)


def setpoint_violations(
    velocity: tuple[float, float, float],
    accel: tuple[float, float, float],
    lim: Limits,
    tol: float = 1e-6,
) -> list[str]:
    """Names of the limits a setpoint breaks (empty when it holds every one)."""
    vx, vy, vz = velocity
    ax, ay, az = accel
    if not (
        math.isfinite(vx)
        and math.isfinite(vy)
        and math.isfinite(vz)
        and math.isfinite(ax)
        and math.isfinite(ay)
        and math.isfinite(az)
    ):
        return ["non_finite"]
    vert = GRAVITY_MPS2 - az
    a_lat = math.sqrt(ax * ax + ay * ay)
    h2 = vx * vx + vy * vy
    # fast path (the common case, every tick of a flight): all limits hold
    if (
        h2 <= (lim.speed_h + tol) ** 2
        and -lim.speed_up - tol <= vz <= lim.speed_down + tol
        and a_lat <= lim.accel_lat + tol
        and -lim.accel_up - tol <= az <= lim.accel_down + tol
        and vert > 0.0
        and a_lat <= vert * lim.tan_tilt + tol
        and a_lat * a_lat + vert * vert <= (lim.f_max + tol) ** 2
    ):
        return []
    checks = (
        ("speed_horizontal", math.sqrt(vx * vx + vy * vy) - lim.speed_h),
        ("speed_up", -vz - lim.speed_up),
        ("speed_down", vz - lim.speed_down),
        ("accel_lateral", a_lat - lim.accel_lat),
        ("accel_up", -az - lim.accel_up),
        ("accel_down", az - lim.accel_down),
        # tilt: atan(a_lat / vert) <= tilt_max, written without the atan (vert > 0 here)
        ("tilt", a_lat - vert * lim.tan_tilt if vert > 0 else math.inf),
        ("thrust", math.sqrt(a_lat * a_lat + vert * vert) - lim.f_max),
    )
    return [name for name, excess in checks if excess > tol]
