"""The PX4-style multicopter cascade, assembled from its swappable pieces.

::

    target ─▶ PositionController ─▶ thrust vector F, yaw ─▶ attitude setpoint (q_sp, |F|)
              (outer rate, 50 Hz)                                 │
    q, ω ──▶ AttitudeController ─▶ rate sp ─▶ RateController ─▶ τ ─▶ QuadXMixer ─▶ ω_rotor cmd
             (inner rate = physics rate, e.g. 250 Hz)

Loop rates follow PX4's split: position and velocity control run at the outer rate
(:meth:`MulticopterController.update_outer`, once per ``outer_loop_rate_hz`` period), the
attitude, rate and mixer at the inner rate (:meth:`update_inner`, every physics step). The
outer loop's output (attitude setpoint and collective thrust) is held between its updates.
Measurements are the true state (a perfect estimator); the SITL of the next issue can put an
estimator in front.
"""

from __future__ import annotations

import math

from sim_bridge.control.attitude import AttitudeController, attitude_from_thrust
from sim_bridge.control.config import ControllerConfig
from sim_bridge.control.mixer import QuadXMixer
from sim_bridge.control.model import ControlModel
from sim_bridge.control.position import PositionController
from sim_bridge.control.rate import RateController
from sim_bridge.plant import TargetLocalNed

__all__ = ["MulticopterController"]


class MulticopterController:
    """Position -> velocity -> acceleration -> attitude -> rate -> torque -> rotor speeds."""

    def __init__(
        self,
        config: ControllerConfig,
        model: ControlModel,
        *,
        inner_dt_s: float,
        outer_dt_s: float,
    ) -> None:
        self.config = config
        self.model = model
        self.position = PositionController(config, model, outer_dt_s)
        self.attitude = AttitudeController(config.attitude)
        self.rate = RateController(config.rate, model, inner_dt_s)
        self.mixer = QuadXMixer(model)
        self._thrust_n = model.mass_kg * model.gravity_mps2
        self._kf = model.thrust_coefficient_n_per_radps2
        self.attitude_setpoint: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @property
    def thrust_setpoint_n(self) -> float:
        """Collective thrust the outer loop asks for, N."""
        return self._thrust_n

    def set_rotor_limits(self, min_speed_radps: float, max_speed_radps: float) -> None:
        """What the motors can reach now (rad/s); the thrust limits follow from it."""
        kf = self._kf
        f_min = kf * min_speed_radps * min_speed_radps
        f_max = kf * max_speed_radps * max_speed_radps
        self.mixer.set_rotor_limits(f_min, f_max)
        self.position.set_max_thrust(4.0 * f_max)

    def set_target(
        self,
        target: TargetLocalNed,
        position: tuple[float, float, float],
        velocity: tuple[float, float, float],
        yaw_rad: float,
    ) -> None:
        """Take a SET_POSITION_TARGET_LOCAL_NED-style setpoint (see PositionController)."""
        self.position.set_target(target, position, velocity, yaw_rad)

    def hold_here(
        self, position: tuple[float, float, float], velocity: tuple[float, float, float], yaw: float
    ) -> None:
        self.position.hold_here(position, velocity, yaw)

    def preload(
        self,
        q_sp: tuple[float, float, float, float],
        thrust_n: float,
        velocity_integrals_mps2: tuple[float, float, float],
    ) -> None:
        """Start from a trim: attitude setpoint, collective thrust, velocity integrators."""
        self.attitude_setpoint = q_sp
        self.attitude.set_setpoint(q_sp, 0.0)
        self._thrust_n = thrust_n
        self.position.set_integrals(*velocity_integrals_mps2)

    def reset_integrals(self) -> None:
        """Zero every integrator (the vehicle is on the ground)."""
        self.position.reset_integrals()
        self.rate.reset()

    def update_outer(
        self,
        position: tuple[float, float, float],
        velocity: tuple[float, float, float],
        *,
        landed: bool = False,
    ) -> None:
        """Position/velocity loops; sets the attitude setpoint and collective thrust.

        ``landed``: the integrators are zeroed and held (PX4's land detector does this), so
        nothing winds up while the vehicle sits on the ground.
        """
        if landed:
            self.reset_integrals()
        fx, fy, fz, yaw_sp, yaw_rate = self.position.update(
            position, velocity, integrate=not landed
        )
        q_sp = attitude_from_thrust(fx, fy, fz, yaw_sp)
        self.attitude_setpoint = q_sp
        self.attitude.set_setpoint(q_sp, yaw_rate)
        self._thrust_n = math.sqrt(fx * fx + fy * fy + fz * fz)

    def update_inner(
        self,
        qw: float,
        qx: float,
        qy: float,
        qz: float,
        p: float,
        q: float,
        r: float,
    ) -> tuple[float, float, float, float]:
        """Attitude, rate and mixer: rotor speed commands (rad/s) for the current state."""
        p_sp, q_sp, r_sp = self.attitude.update(qw, qx, qy, qz)
        mixer = self.mixer
        tx, ty, tz = self.rate.update(
            p_sp, q_sp, r_sp, p, q, r, mixer.saturated_roll_pitch, mixer.saturated_yaw
        )
        return mixer.mix(self._thrust_n, tx, ty, tz)
