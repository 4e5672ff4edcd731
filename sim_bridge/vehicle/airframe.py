"""Airframe parameters (pydantic, one model per concern), loaded from ``configs/airframes``.

An :class:`AirframeConfig` is everything the quadrotor plant needs: the rigid body, the
rotors and motors, the power supply (an ideal supply or a battery), the aerodynamic drag,
the physics rate and the flight controller's gains (``[controller]``, a
:class:`~sim_bridge.control.config.ControllerConfig`). Derived figures (hover thrust,
maximum thrust, eq 3's ``k_t``, thrust-to-weight) are properties, so the file holds only
independent values.

Frames: body FRD, principal axes; rotors in PX4's quad-X order (see
:mod:`sim_bridge.control.mixer`).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

from pydantic import Field, model_validator

from companion.config import StrictModel, config_dir, load_toml_model
from sim_bridge.control.config import ControllerConfig
from sim_bridge.control.model import ControlModel

__all__ = [
    "DEFAULT_AIRFRAME",
    "AirframeConfig",
    "BatteryConfig",
    "BodyConfig",
    "DragConfig",
    "PhysicsConfig",
    "PowerConfig",
    "RotorConfig",
    "default_airframe",
    "load_airframe",
]

DEFAULT_AIRFRAME = "quad450"

Vec3 = tuple[float, float, float]


class BodyConfig(StrictModel):
    """Rigid body."""

    mass_kg: float = Field(gt=0, description="take-off mass (battery and payload included), kg")
    inertia_kgm2: Vec3 = Field(
        description="principal moments of inertia about body FRD x, y, z, kg m^2"
    )
    arm_length_m: float = Field(
        gt=0, description="centre of mass to each rotor axis, m (quad X: rotors at +-45 deg)"
    )

    @model_validator(mode="after")
    def _inertia_physical(self) -> BodyConfig:
        ix, iy, iz = self.inertia_kgm2
        if min(ix, iy, iz) <= 0:
            raise ValueError(f"inertia_kgm2 must be > 0 on every axis, got {self.inertia_kgm2}")
        if ix + iy < iz or iy + iz < ix or iz + ix < iy:
            raise ValueError(
                f"inertia_kgm2 {self.inertia_kgm2} breaks the triangle inequality "
                "(no rigid body has it)"
            )
        return self


class RotorConfig(StrictModel):
    """Rotors and motors: ``f = k_f w^2``, ``q = k_m w^2``, first-order speed lag."""

    thrust_coefficient_n_per_radps2: float = Field(
        gt=0, description="k_f: rotor thrust per rotor speed squared, N/(rad/s)^2"
    )
    torque_coefficient_nm_per_radps2: float = Field(
        gt=0, description="k_m: rotor drag torque per rotor speed squared, N m/(rad/s)^2"
    )
    time_constant_s: float = Field(gt=0, description="first-order motor speed lag, s")
    speed_per_volt_radps_per_v: float = Field(
        gt=0,
        description="loaded motor constant: the top rotor speed is this times the supply "
        "voltage, (rad/s)/V",
    )
    idle_speed_radps: float = Field(
        0.0, ge=0, description="lowest rotor speed the ESC commands while armed, rad/s"
    )
    thrust_scatter_fraction: float = Field(
        0.0,
        ge=0,
        lt=0.2,
        description="std of the per-rotor k_f spread drawn from the plant's seed "
        "(manufacturing scatter), fraction of k_f",
    )


class BatteryConfig(StrictModel):
    """Li-ion/LiPo pack: linear open-circuit voltage in charge, series resistance."""

    cells: int = Field(ge=1, le=14, description="cells in series, -")
    capacity_ah: float = Field(gt=0, description="capacity, A h")
    full_cell_voltage_v: float = Field(4.2, gt=0, description="open-circuit cell voltage full, V")
    empty_cell_voltage_v: float = Field(
        3.5, gt=0, description="open-circuit cell voltage at 0 % charge, V"
    )
    internal_resistance_ohm: float = Field(ge=0, description="pack series resistance, ohm")
    initial_charge_fraction: float = Field(
        1.0, gt=0, le=1, description="state of charge at start, -"
    )
    efficiency: float = Field(
        0.75, gt=0, le=1, description="shaft power / electrical power (motor and ESC), -"
    )

    @model_validator(mode="after")
    def _voltages_ordered(self) -> BatteryConfig:
        if self.empty_cell_voltage_v >= self.full_cell_voltage_v:
            raise ValueError("empty_cell_voltage_v must be below full_cell_voltage_v")
        return self


class PowerConfig(StrictModel):
    """Motor supply: an ideal source at ``supply_voltage_v``, or a battery."""

    supply_voltage_v: float = Field(
        16.8, gt=0, description="voltage of the ideal supply (V_max of eq 3) if no battery, V"
    )
    battery: BatteryConfig | None = Field(
        None, description="a battery instead of the ideal supply (V_max: full pack voltage)"
    )

    @property
    def max_voltage_v(self) -> float:
        """``V_max`` of eq 3, V."""
        if self.battery is None:
            return self.supply_voltage_v
        return self.battery.cells * self.battery.full_cell_voltage_v


class DragConfig(StrictModel):
    """Aerodynamic drag on the airspeed ``v - wind``, in body axes.

    ``F_b = -(c_lin + c_quad |u|) * u`` per body axis, ``u`` the airspeed in body FRD.
    """

    linear_n_per_mps: Vec3 = Field(
        (0.0, 0.0, 0.0), description="linear (rotor/induced) drag per body axis, N/(m/s)"
    )
    quadratic_n_per_mps2: Vec3 = Field(
        (0.0, 0.0, 0.0),
        description="quadratic (parasitic, 0.5 rho Cd A) drag per body axis, N/(m/s)^2",
    )

    @model_validator(mode="after")
    def _non_negative(self) -> DragConfig:
        if min(self.linear_n_per_mps) < 0 or min(self.quadratic_n_per_mps2) < 0:
            raise ValueError("drag coefficients must be >= 0")
        return self


class PhysicsConfig(StrictModel):
    """Integration."""

    rate_hz: float = Field(
        250.0, ge=50.0, le=20_000.0, description="fixed RK4 step rate of the dynamics, Hz"
    )
    gravity_mps2: float = Field(9.80665, gt=0, description="gravitational acceleration, m/s^2")


class AirframeConfig(StrictModel):
    """A whole vehicle: body, rotors, power, drag, physics rate and flight controller."""

    name: str = Field(description="airframe name")
    body: BodyConfig = Field(description="rigid body: kg, kg m^2, m")
    rotors: RotorConfig = Field(description="rotors and motors: N/(rad/s)^2, s, (rad/s)/V")
    power: PowerConfig = Field(PowerConfig(), description="motor supply: V, A h, ohm")
    drag: DragConfig = Field(DragConfig(), description="drag on the airspeed: N/(m/s)")
    physics: PhysicsConfig = Field(PhysicsConfig(), description="integration: Hz, m/s^2")
    controller: ControllerConfig = Field(
        ControllerConfig(), description="the flight controller's gains and limits"
    )

    @model_validator(mode="after")
    def _consistent(self) -> AirframeConfig:
        if self.controller.outer_loop_rate_hz > self.physics.rate_hz:
            raise ValueError(
                f"controller.outer_loop_rate_hz ({self.controller.outer_loop_rate_hz}) must not "
                f"exceed physics.rate_hz ({self.physics.rate_hz})"
            )
        if self.rotors.idle_speed_radps >= self.max_rotor_speed_radps:
            raise ValueError("rotors.idle_speed_radps must be below the top rotor speed")
        return self

    # -- derived figures -----------------------------------------------------------------
    @property
    def weight_n(self) -> float:
        return self.body.mass_kg * self.physics.gravity_mps2

    @property
    def max_rotor_speed_radps(self) -> float:
        """Top rotor speed at ``V_max``, rad/s."""
        return self.rotors.speed_per_volt_radps_per_v * self.power.max_voltage_v

    @property
    def max_thrust_n(self) -> float:
        """Total thrust at ``V_max`` (all rotors at top speed), N."""
        w = self.max_rotor_speed_radps
        return 4.0 * self.rotors.thrust_coefficient_n_per_radps2 * w * w

    @property
    def thrust_per_volt_n_per_v(self) -> float:
        """``k_t`` of eq 3 (``F_t <= k_t V_max``), N/V."""
        return self.max_thrust_n / self.power.max_voltage_v

    @property
    def thrust_to_weight(self) -> float:
        return self.max_thrust_n / self.weight_n

    @property
    def hover_rotor_speed_radps(self) -> float:
        return math.sqrt(self.weight_n / (4.0 * self.rotors.thrust_coefficient_n_per_radps2))

    def control_model(self) -> ControlModel:
        """What the flight controller is told about this vehicle."""
        r = self.rotors
        return ControlModel(
            mass_kg=self.body.mass_kg,
            inertia_kgm2=self.body.inertia_kgm2,
            arm_length_m=self.body.arm_length_m,
            thrust_coefficient_n_per_radps2=r.thrust_coefficient_n_per_radps2,
            torque_to_thrust_m=r.torque_coefficient_nm_per_radps2
            / r.thrust_coefficient_n_per_radps2,
            gravity_mps2=self.physics.gravity_mps2,
        )


def load_airframe(path: Path | str) -> AirframeConfig:
    """Load and validate an airframe TOML file."""
    return load_toml_model(AirframeConfig, path)


@functools.cache
def default_airframe() -> AirframeConfig:
    """The shipped default airframe (``configs/airframes/quad450.toml``; immutable, cached)."""
    return load_airframe(config_dir() / "airframes" / f"{DEFAULT_AIRFRAME}.toml")
