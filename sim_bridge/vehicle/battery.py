"""Battery: voltage that sags with load (series resistance) and with discharge.

Open-circuit voltage is linear in the state of charge ``s``:
``V_oc = n (V_empty + (V_full - V_empty) s)``. The motors draw an electrical power
``P = P_shaft / eta``; with series resistance ``R`` the terminal voltage solves
``V = V_oc - R P / V``, i.e. ``V = (V_oc + sqrt(V_oc^2 - 4 R P)) / 2`` (if the pack cannot
deliver ``P`` at all, the voltage collapses to ``V_oc / 2``, the maximum-power point). The
charge drains as ``ds/dt = -I / C`` with ``I = P / V``. It is advanced at the controller's
outer-loop rate: the pack is slow next to the rotors.
"""

from __future__ import annotations

import math

from sim_bridge.vehicle.airframe import BatteryConfig

__all__ = ["Battery"]


class Battery:
    """A discharging pack (module docstring)."""

    __slots__ = ("_cfg", "_charge", "current_a", "voltage_v")

    def __init__(self, config: BatteryConfig) -> None:
        self._cfg = config
        self._charge = config.initial_charge_fraction
        self.current_a = 0.0
        self.voltage_v = self.open_circuit_voltage_v

    @property
    def charge_fraction(self) -> float:
        """State of charge, 0..1."""
        return self._charge

    @property
    def open_circuit_voltage_v(self) -> float:
        c = self._cfg
        return c.cells * (
            c.empty_cell_voltage_v + (c.full_cell_voltage_v - c.empty_cell_voltage_v) * self._charge
        )

    def update(self, shaft_power_w: float, dt_s: float) -> float:
        """Draw ``shaft_power_w`` for ``dt_s``; return the terminal voltage, V."""
        c = self._cfg
        p = max(shaft_power_w, 0.0) / c.efficiency
        v_oc = self.open_circuit_voltage_v
        disc = v_oc * v_oc - 4.0 * c.internal_resistance_ohm * p
        v = 0.5 * (v_oc + math.sqrt(disc)) if disc > 0.0 else 0.5 * v_oc
        i = p / v
        self._charge = max(0.0, self._charge - i * dt_s / (3600.0 * c.capacity_ah))
        self.voltage_v = v
        self.current_a = i
        return v
