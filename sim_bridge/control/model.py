"""What the controller knows of the vehicle: mass, inertia and rotor geometry.

The cascade is model-based in the way PX4 is once it is tuned: the velocity loop outputs an
acceleration that the mass turns into a thrust vector, the rate loop outputs an angular
acceleration that the inertia turns into a torque, and the mixer inverts the rotor
geometry. The vehicle builds a :class:`ControlModel` from its airframe; a SITL or a test can
give the controller a deliberately wrong one.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ControlModel"]


@dataclass(frozen=True, slots=True)
class ControlModel:
    """Vehicle parameters used by the controller and mixer (SI, body FRD)."""

    mass_kg: float
    inertia_kgm2: tuple[float, float, float]  # principal moments about body x, y, z
    arm_length_m: float  # centre of mass to rotor axis (quad X: rotors at +-45 deg)
    thrust_coefficient_n_per_radps2: float  # k_f: rotor thrust = k_f w^2
    torque_to_thrust_m: float  # k_m / k_f: rotor drag torque per newton of thrust
    gravity_mps2: float = 9.80665

    def __post_init__(self) -> None:
        if self.mass_kg <= 0 or min(self.inertia_kgm2) <= 0 or self.arm_length_m <= 0:
            raise ValueError("mass, inertia and arm length must be > 0")
        if self.thrust_coefficient_n_per_radps2 <= 0 or self.torque_to_thrust_m <= 0:
            raise ValueError("thrust coefficient and torque-to-thrust ratio must be > 0")
