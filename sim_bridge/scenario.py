"""Simulation scenarios: ``configs/scenarios/*.toml``, validated with pydantic
(extra="forbid").

A scenario is a mission (``companion.mission``: the workspace, the limits, the nominal path,
the obstacles, the planner) plus what only the simulator needs: the wind, the point-mass
plant, the seed, the duration and the initial position (the mission's
``SIMULATION_FIELDS``). :func:`load_scenario` names the field and the rule that a bad file
breaks.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from companion.config import validate_model
from companion.mission.models import Mission, Vec3, mission_data, resolve_mission_path
from sim_bridge.vehicle.pointmass import PointMassConfig
from sim_bridge.wind import WindConfig

__all__ = ["Scenario", "load_scenario", "resolve_scenario_path"]

#: a scenario is named like a mission: by path, or by name in configs/scenarios/
resolve_scenario_path = resolve_mission_path


class Scenario(Mission):
    """A mission and its simulation (the mission's checks run on the scenario's initial
    position: :meth:`start_position`)."""

    seed: int = Field(0, ge=0)
    duration_s: float = Field(gt=0, le=86_400, description="time limit, s")
    initial_position_ned_m: Vec3 | None = Field(None, description="default: the path start")
    wind: WindConfig = WindConfig()
    point_mass: PointMassConfig = PointMassConfig()

    def start_position(self) -> Vec3:
        if self.initial_position_ned_m is not None:
            return self.initial_position_ned_m
        return super().start_position()

    def mission(self) -> Mission:
        """The scenario's mission alone (what the companion reads from the same file)."""
        return Mission(**{k: getattr(self, k) for k in Mission.model_fields})


def load_scenario(name_or_path: str | Path) -> Scenario:
    path, data = mission_data(name_or_path)
    return validate_model(Scenario, data, str(path))
