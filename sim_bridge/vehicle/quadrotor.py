"""The 6-DOF quadrotor plant: :class:`QuadrotorDynamics` flown by the PX4-style cascade.

:class:`QuadrotorPlant` implements :class:`sim_bridge.plant.Plant`. One ``step(target, dt,
wind)`` is one control period of the caller (the planner's tick, e.g. 20 ms):

1. the wind is sampled once, at the start of the period and the current position, and held
   over it (zero-order hold; the wind models are smooth on this time scale);
2. the setpoint goes to the controller (per-axis position/velocity/acceleration modes,
   ``hold``: see :mod:`sim_bridge.control.position`);
3. the physics runs ``dt / h`` fixed RK4 steps (``h = 1 / physics.rate_hz``; a remainder is
   carried to the next call, so simulated time never drifts). Every step runs the inner
   loop (attitude, rate, mixer) and one integration step; every ``rate_hz /
   outer_loop_rate_hz`` steps the outer loop (position, velocity) and the supply (battery
   voltage, rotor-speed limit) are updated first, as on a PX4 vehicle.

The plant starts airborne in hover, holding its initial position, when the initial position
is above the ground (z < 0), else landed with the rotors stopped. Airborne, it is trimmed for
the air it meets at its first step, as a vehicle that has been hovering there would be: the
attitude and rotor speeds that balance weight and drag on the airspeed ``v0 - wind`` (a
fixed-point iteration on the body-axis drag), and the velocity integrators holding that
drag (what they would have converged to). Its state is the truth (no sensor noise);
``seed`` draws the per-rotor thrust scatter, if the airframe has any, so a run is a
deterministic function of its seeds.

Pure and synchronous: no sockets, no clock, no I/O in ``step``.
"""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.control.attitude import attitude_from_thrust
from sim_bridge.control.cascade import MulticopterController
from sim_bridge.plant import FloatArray, PlantState, TargetLocalNed, WindModel
from sim_bridge.vehicle.airframe import AirframeConfig, default_airframe
from sim_bridge.vehicle.dynamics import QuadrotorDynamics

__all__ = ["QuadrotorPlant"]

Vec3 = tuple[float, float, float]
_STOPPED = (0.0, 0.0, 0.0, 0.0)


def _vec3(v: FloatArray | Vec3 | list[float], name: str) -> Vec3:
    a = tuple(float(c) for c in v)
    if len(a) != 3 or not all(math.isfinite(c) for c in a):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return (a[0], a[1], a[2])


def _body_z(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """Body z axis in NED: the third column of R(q)."""
    w, x, y, z = q
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


class QuadrotorPlant:
    """Vehicle + flight controller, advanced one control period at a time."""

    def __init__(
        self,
        airframe: AirframeConfig,
        *,
        initial_position_ned_m: FloatArray | Vec3,
        initial_velocity_ned_mps: FloatArray | Vec3 = (0.0, 0.0, 0.0),
        initial_yaw_rad: float = 0.0,
        seed: int = 0,
        t0_s: float = 0.0,
    ) -> None:
        self.airframe = airframe
        p0 = _vec3(initial_position_ned_m, "initial_position_ned_m")
        v0 = _vec3(initial_velocity_ned_mps, "initial_velocity_ned_mps")
        q0 = (math.cos(0.5 * initial_yaw_rad), 0.0, 0.0, math.sin(0.5 * initial_yaw_rad))
        self.dynamics = QuadrotorDynamics(
            airframe, position_ned_m=p0, velocity_ned_mps=v0, quaternion_wxyz=q0, seed=seed
        )
        h = self.dynamics.dt_s
        self._outer_every = max(
            1, round(airframe.physics.rate_hz / airframe.controller.outer_loop_rate_hz)
        )
        self.controller = MulticopterController(
            airframe.controller,
            airframe.control_model(),
            inner_dt_s=h,
            outer_dt_s=self._outer_every * h,
        )
        self._h = h
        self._outer_dt = self._outer_every * h
        self._outer_count = 0
        self._debt = 0.0
        self._t = t0_s
        self._trimmed = False
        self.physics_steps = 0
        self._wind: Vec3 = (0.0, 0.0, 0.0)
        self._accel: Vec3 = (0.0, 0.0, 0.0)
        self.last_rotor_commands: tuple[float, float, float, float] = self.dynamics.rotor_speeds
        dyn = self.dynamics
        self.controller.set_rotor_limits(dyn.idle_rotor_speed_radps, dyn.max_rotor_speed_radps)
        self.controller.hold_here(dyn.position, (0.0, 0.0, 0.0), initial_yaw_rad)
        self.motors_enabled = True
        self._state = self._make_state()

    def set_motors_enabled(self, enabled: bool) -> None:
        """Arm (True) or disarm (False): disarmed, every rotor is commanded to stop."""
        self.motors_enabled = enabled

    @classmethod
    def from_config(
        cls,
        airframe: AirframeConfig | None = None,
        *,
        initial_position_ned_m: FloatArray | Vec3,
        initial_velocity_ned_mps: FloatArray | Vec3 = (0.0, 0.0, 0.0),
        seed: int = 0,
    ) -> QuadrotorPlant:
        """A plant for ``airframe`` (None: the shipped default, ``quad450``)."""
        return cls(
            default_airframe() if airframe is None else airframe,
            initial_position_ned_m=initial_position_ned_m,
            initial_velocity_ned_mps=initial_velocity_ned_mps,
            seed=seed,
        )

    @property
    def state(self) -> PlantState:
        return self._state

    @property
    def t_s(self) -> float:
        return self._t

    @property
    def yaw_rad(self) -> float:
        _, _, _, _, _, _, qw, qx, qy, qz, _, _, _ = self.dynamics.x
        return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))

    def _make_state(self) -> PlantState:
        px, py, pz, vx, vy, vz, qw, qx, qy, qz, _, _, _ = self.dynamics.x
        r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
        ax, ay, az = self._accel
        wx, wy, wz = self._wind
        # one array per state (built every step), the fields are views of its parts
        a = np.array((px, py, pz, vx, vy, vz, ax, ay, az, qw, qx, qy, qz, wx, wy, wz))
        return PlantState(
            t_s=self._t,
            position_ned_m=a[0:3],
            velocity_ned_mps=a[3:6],
            accel_ned_mps2=a[6:9],
            quaternion_wxyz=a[9:13],
            tilt_rad=math.acos(min(1.0, max(-1.0, r33))),
            landed=self.dynamics.landed,
            wind_ned_mps=a[13:16],
        )

    def _trim(self, wx: float, wy: float, wz: float) -> None:
        """Attitude, rotor speeds and velocity integrators for steady flight in this wind."""
        dyn = self.dynamics
        m = self.airframe.body.mass_kg
        g = self.airframe.physics.gravity_mps2
        yaw = self.yaw_rad
        q = dyn.quaternion
        hover = dyn.hover_rotor_speeds()  # thrust m g
        dx = dy = dz = 0.0
        for _ in range(8):  # the drag depends a little on the attitude (body axes): iterate
            dyn.set_state(quaternion_wxyz=q, rotor_speeds_radps=hover)
            ax, ay, az = dyn.accel_now((wx, wy, wz))
            bz = _body_z(q)
            # drag per unit mass: the acceleration less gravity and the hover thrust (-g b_z)
            dx = ax + g * bz[0]
            dy = ay + g * bz[1]
            dz = az + g * bz[2] - g
            q = attitude_from_thrust(-m * dx, -m * dy, -m * (dz + g), yaw)
        thrust = m * math.sqrt(dx * dx + dy * dy + (dz + g) * (dz + g))
        thrust = min(
            thrust, 4.0 * dyn.max_rotor_speed_radps**2 * min(dyn.rotor_thrust_coefficients)
        )
        k1, k2, k3, k4 = dyn.rotor_thrust_coefficients
        f = 0.25 * thrust
        dyn.set_state(
            quaternion_wxyz=q,
            rotor_speeds_radps=(
                math.sqrt(f / k1),
                math.sqrt(f / k2),
                math.sqrt(f / k3),
                math.sqrt(f / k4),
            ),
        )
        # the velocity loop's output at zero error is -drag/m: that is where its integrators
        # would have settled
        self.controller.preload(q, thrust, (-dx, -dy, -dz))

    def step(self, target: TargetLocalNed, dt_s: float, wind: WindModel) -> PlantState:
        """Track ``target`` for ``dt_s`` seconds under ``wind``; return the new state."""
        if not 0.0 <= dt_s < math.inf:
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
        dyn = self.dynamics
        ctrl = self.controller
        x = dyn.x
        w = wind.sample(self._t, self._state.position_ned_m)
        wx, wy, wz = w.tolist()
        wx, wy, wz = float(wx), float(wy), float(wz)
        if not (math.isfinite(wx) and math.isfinite(wy) and math.isfinite(wz)):
            raise ValueError(f"wind model returned a non-finite wind {w!r}")
        self._wind = (wx, wy, wz)
        if not self._trimmed:
            self._trimmed = True
            if not dyn.landed:
                self._trim(wx, wy, wz)
                x = dyn.x
        v_start = (x[3], x[4], x[5])
        ctrl.set_target(target, (x[0], x[1], x[2]), v_start, self.yaw_rad)
        self._debt += dt_s
        h = self._h
        n = int(self._debt / h + 1e-9)
        self._debt -= n * h
        every = self._outer_every
        count = self._outer_count
        outer_dt = self._outer_dt
        inner = ctrl.update_inner
        phys = dyn.step
        c = self.last_rotor_commands
        motors = self.motors_enabled
        for _ in range(n):
            if count == 0:
                x = dyn.x
                dyn.update_supply(outer_dt)
                ctrl.set_rotor_limits(dyn.idle_rotor_speed_radps, dyn.max_rotor_speed_radps)
                ctrl.update_outer((x[0], x[1], x[2]), (x[3], x[4], x[5]), landed=dyn.landed)
                count = every
            count -= 1
            if motors:
                _, _, _, _, _, _, qw, qx, qy, qz, p, q, r = dyn.x
                c = inner(qw, qx, qy, qz, p, q, r)
            else:
                c = _STOPPED
            phys(c[0], c[1], c[2], c[3], wx, wy, wz)
        self._outer_count = count
        self.last_rotor_commands = c
        self.physics_steps += n
        self._t += dt_s
        x = dyn.x
        if dt_s > 0.0:
            self._accel = (
                (x[3] - v_start[0]) / dt_s,
                (x[4] - v_start[1]) / dt_s,
                (x[5] - v_start[2]) / dt_s,
            )
        self._state = self._make_state()
        return self._state
