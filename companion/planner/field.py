"""The potential field (paper eq 6-9), vectorised over obstacles.

Attraction (eq 7) toward the nominal-path reference point ``q_d``::

    U_att = 1/2 k_a |q - q_d|^2          F_att = -grad U_att = -k_a (q - q_d)

Repulsion (eq 8) from each obstacle, Khatib's form on the distance ``d`` from the
vehicle's surface to the obstacle's surface, inside the influence distance ``d0``::

    U_rep = 1/2 k_b (1/d - 1/d0)^2  (d <= d0)      F_rep = k_b (1/d - 1/d0) / d^2 * n

where ``n`` is the unit vector from the obstacle's closest point to the vehicle (so
``grad d = n``). ``d0 = max(rx * nf, d0_min)``: the obstacle radius times the scaling
factor of the paper's pseudocode, with a floor so that small obstacles (birds) still have a
usable field.

Moving obstacles: the field is evaluated at the distance predicted ``closing_horizon_s``
ahead along the closing speed ``c = max(0, -(v - v_obs) . n)``, i.e.
``d_eff = d - closing_horizon_s * c``. A bird flying at the vehicle therefore pushes
earlier and harder than a tree at the same distance, and an obstacle moving away pushes no
more than a static one. ``c`` is held constant in the gradient (it is a velocity, not a
function of position), so the force stays the analytic gradient of eq 8 at ``d_eff``.

``d_eff`` is floored at ``d_min`` so the force is finite even in contact; the planner's
acceleration limits bound it further. Units: k_a in 1/s^2, k_b in m^4/s^2, so both forces
are accelerations (m/s^2) of a unit mass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from companion.planner.types import SCALAR_MAX_OBSTACLES, FloatArray, ObstacleSet

__all__ = [
    "SCALAR_MAX_OBSTACLES",
    "RepulsionParams",
    "RepulsionResult",
    "attractive_force",
    "repulsive_force",
]


@dataclass(frozen=True, slots=True)
class RepulsionParams:
    scale_factor: float  # nf: d0 = radius * nf
    d0_min_m: float  # floor of the influence distance
    d_min_m: float  # floor of the (effective) distance, keeps the force finite
    vehicle_radius_m: float
    closing_horizon_s: float  # look-ahead along the closing speed


class RepulsionResult(NamedTuple):
    fx: float  # sum over obstacles, m/s^2
    fy: float
    fz: float
    min_clearance_m: float  # surface-to-surface, negative in collision; inf without obstacles
    active: int  # obstacles inside their influence distance
    potential: float  # U_rep (eq 8, summed), for tests and diagnostics
    near_nx: float = 0.0  # unit normal (obstacle -> vehicle) of the nearest obstacle
    near_ny: float = 0.0
    near_nz: float = 0.0


def attractive_force(position: FloatArray, reference: FloatArray, k_a: float) -> FloatArray:
    """Eq 7's gradient: ``-k_a (q - q_d)``."""
    return k_a * (reference - position)


_EMPTY = RepulsionResult(0.0, 0.0, 0.0, math.inf, 0, 0.0)


def repulsive_force(
    position: FloatArray,
    velocity: FloatArray,
    obstacles: ObstacleSet,
    k_b: float,
    params: RepulsionParams,
) -> RepulsionResult:
    """Sum of eq 8's forces over every obstacle."""
    n = obstacles.count
    if n == 0:
        return _EMPTY
    if n <= SCALAR_MAX_OBSTACLES:
        return _repulsion_scalar(position, velocity, obstacles, k_b, params)
    return _repulsion_numpy(position, velocity, obstacles, k_b, params)


def _repulsion_scalar(
    position: FloatArray,
    velocity: FloatArray,
    obstacles: ObstacleSet,
    k_b: float,
    params: RepulsionParams,
) -> RepulsionResult:
    px, py, pz = position.tolist()
    vx, vy, vz = velocity.tolist()
    centers = obstacles.center_ned_m.tolist()
    vels = obstacles.velocity_ned_mps.tolist()
    radii, hhs = obstacles.shape_lists()
    nf = params.scale_factor
    d0_min = params.d0_min_m
    d_min = params.d_min_m
    rv = params.vehicle_radius_m
    horizon = params.closing_horizon_s
    fx = fy = fz = 0.0
    pot = 0.0
    active = 0
    min_c = math.inf
    mx = my = mz = 0.0
    for (cx, cy, cz), (ux, uy, uz), r, hh in zip(centers, vels, radii, hhs, strict=True):
        rx = px - cx
        ry = py - cy
        rz = pz - cz
        if rz > hh:
            rz -= hh
        elif rz < -hh:
            rz += hh
        else:
            rz = 0.0
        dist = math.sqrt(rx * rx + ry * ry + rz * rz)
        if dist < 1e-9:
            nx, ny, nz = 0.0, 0.0, -1.0
        else:
            nx, ny, nz = rx / dist, ry / dist, rz / dist
        clearance = dist - r - rv
        if clearance < min_c:
            min_c = clearance
            mx, my, mz = nx, ny, nz
        d0 = max(r * nf, d0_min)
        closing = -((vx - ux) * nx + (vy - uy) * ny + (vz - uz) * nz)
        d_eff = clearance - horizon * closing if closing > 0.0 else clearance
        d_eff = max(d_eff, d_min)
        if d_eff < d0:
            inv = 1.0 / d_eff
            excess = inv - 1.0 / d0
            mag = k_b * excess * inv * inv
            fx += mag * nx
            fy += mag * ny
            fz += mag * nz
            pot += excess * excess
            active += 1
    return RepulsionResult(fx, fy, fz, min_c, active, 0.5 * k_b * pot, mx, my, mz)


def _repulsion_numpy(
    position: FloatArray,
    velocity: FloatArray,
    obstacles: ObstacleSet,
    k_b: float,
    params: RepulsionParams,
) -> RepulsionResult:
    rel = position - obstacles.center_ned_m  # (N, 3)
    hh = obstacles.half_height_m
    rel[:, 2] -= np.clip(rel[:, 2], -hh, hh)  # closest point on the vertical segment
    dist = np.sqrt(np.einsum("ij,ij->i", rel, rel))
    on_axis = dist < 1e-9
    if on_axis.any():  # exactly on the axis: push up (away from the ground)
        rel[on_axis] = (0.0, 0.0, -1.0)
        dist[on_axis] = 1.0
        normals = rel / dist[:, None]
        dist[on_axis] = 0.0
    else:
        normals = rel / dist[:, None]
    clearance = dist - obstacles.radius_m - params.vehicle_radius_m
    i_near = int(clearance.argmin())
    min_c = float(clearance[i_near])
    mx, my, mz = normals[i_near].tolist()
    d0 = np.maximum(obstacles.radius_m * params.scale_factor, params.d0_min_m)
    closing = np.einsum("ij,ij->i", obstacles.velocity_ned_mps - velocity, normals)
    np.maximum(closing, 0.0, out=closing)
    d_eff = np.maximum(clearance - params.closing_horizon_s * closing, params.d_min_m)
    inside = d_eff < d0
    if not inside.any():
        return RepulsionResult(0.0, 0.0, 0.0, min_c, 0, 0.0, mx, my, mz)
    inv = 1.0 / d_eff[inside]
    excess = inv - 1.0 / d0[inside]
    mag = k_b * excess * inv * inv
    fx, fy, fz = (mag @ normals[inside]).tolist()
    potential = 0.5 * k_b * float(excess @ excess)
    return RepulsionResult(fx, fy, fz, min_c, int(inside.sum()), potential, mx, my, mz)
