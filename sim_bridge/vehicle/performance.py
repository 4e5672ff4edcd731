"""Trim and performance figures of an airframe, from the same equations the plant flies.

* :func:`trim_in_wind`: the attitude and thrust that hold the vehicle still in a steady
  wind (nose into the wind, tilted about the body y axis), found by solving the force
  balance of :mod:`sim_bridge.vehicle.dynamics` (drag on the airspeed in body axes, so the
  tilt changes the drag) with a 2x2 Newton iteration;
* :func:`max_holdable_wind_mps`: the strongest steady horizontal wind the flight controller
  can hold position against: the trim must fit inside the controller's tilt limit and its
  thrust limits (maximum collective thrust, vertical priority with the horizontal margin),
  found by bisection;
* :func:`climb_rate_limit_mps`: the steady climb rate at full thrust, where eq 3's cap
  ``F_t <= k_t V_max`` balances weight plus drag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim_bridge.vehicle.airframe import AirframeConfig
from sim_bridge.vehicle.dynamics import _derivative

__all__ = ["Trim", "climb_rate_limit_mps", "max_holdable_wind_mps", "trim_in_wind"]


@dataclass(frozen=True, slots=True)
class Trim:
    """Steady hover in wind: tilt (rad), thrust (N) and whether the controller can do it."""

    tilt_rad: float
    thrust_n: float
    thrust_fraction: float  # of the airframe's maximum thrust
    feasible: bool


def _drag_k(af: AirframeConfig) -> tuple[float, ...]:
    b = af.body
    ix, iy, iz = b.inertia_kgm2
    return (
        1.0 / b.mass_kg,
        af.physics.gravity_mps2,
        *af.drag.linear_n_per_mps,
        *af.drag.quadratic_n_per_mps2,
        (iy - iz) / ix,
        (iz - ix) / iy,
        (ix - iy) / iz,
        1.0 / ix,
        1.0 / iy,
        1.0 / iz,
    )


def _accel(
    k: tuple[float, ...],
    theta: float,
    thrust: float,
    wind_along: float,
    wind_down: float,
) -> tuple[float, float]:
    """(a_along, a_down) for pitch ``theta`` (nose up positive) with the wind along +x."""
    q = (math.cos(0.5 * theta), 0.0, math.sin(0.5 * theta), 0.0)
    d = _derivative(
        0.0, 0.0, 0.0, *q, 0.0, 0.0, 0.0, thrust, 0.0, 0.0, 0.0, wind_along, 0.0, wind_down, k
    )
    return (d[0], d[2])


def trim_in_wind(
    af: AirframeConfig, horizontal_wind_mps: float, vertical_wind_mps: float = 0.0
) -> Trim:
    """Trim for a steady wind (horizontal speed, and down component, NED), vehicle still."""
    k = _drag_k(af)
    theta = 0.0
    thrust = af.weight_n
    for _ in range(50):
        ax, az = _accel(k, theta, thrust, horizontal_wind_mps, vertical_wind_mps)
        if abs(ax) < 1e-12 and abs(az) < 1e-12:
            break
        e = 1e-7
        ax1, az1 = _accel(k, theta + e, thrust, horizontal_wind_mps, vertical_wind_mps)
        ax2, az2 = _accel(k, theta, thrust + e, horizontal_wind_mps, vertical_wind_mps)
        j11, j21 = (ax1 - ax) / e, (az1 - az) / e
        j12, j22 = (ax2 - ax) / e, (az2 - az) / e
        det = j11 * j22 - j12 * j21
        if det == 0.0:
            break
        theta -= (j22 * ax - j12 * az) / det
        thrust -= (-j21 * ax + j11 * az) / det
    tilt = abs(theta)
    ctl = af.controller.thrust
    t_max = ctl.max_thrust_fraction * af.max_thrust_n
    up = thrust * math.cos(tilt)
    hor = thrust * math.sin(tilt)
    marg = min(hor, ctl.xy_margin_fraction * t_max)
    feasible = (
        tilt <= ctl.max_tilt_rad + 1e-12
        and up <= math.sqrt(max(t_max * t_max - marg * marg, 0.0))
        and thrust <= t_max
    )
    return Trim(tilt, thrust, thrust / af.max_thrust_n, feasible)


def max_holdable_wind_mps(af: AirframeConfig, vertical_wind_mps: float = 0.0) -> float:
    """Strongest steady horizontal wind whose trim the controller's limits allow, m/s."""
    lo, hi = 0.0, 1.0
    if not trim_in_wind(af, 0.0, vertical_wind_mps).feasible:
        return 0.0
    while trim_in_wind(af, hi, vertical_wind_mps).feasible:
        lo, hi = hi, 2.0 * hi
        if hi > 1e3:
            return math.inf
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if trim_in_wind(af, mid, vertical_wind_mps).feasible:
            lo = mid
        else:
            hi = mid
    return lo


def climb_rate_limit_mps(af: AirframeConfig, thrust_n: float | None = None) -> float:
    """Steady vertical climb speed, level, at ``thrust_n`` (default: all rotors at the top
    speed, ``k_t V_max``): thrust = weight + vertical drag, m/s."""
    t = af.max_thrust_n if thrust_n is None else thrust_n
    excess = t - af.weight_n
    if excess <= 0.0:
        return 0.0
    cl = af.drag.linear_n_per_mps[2]
    cq = af.drag.quadratic_n_per_mps2[2]
    if cq == 0.0:
        return math.inf if cl == 0.0 else excess / cl
    return (-cl + math.sqrt(cl * cl + 4.0 * cq * excess)) / (2.0 * cq)
