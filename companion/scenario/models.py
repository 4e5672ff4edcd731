"""Scenario files: ``configs/scenarios/*.toml``, validated with pydantic (extra="forbid").

A scenario is everything needed to fly one mission in simulation: the workspace (the
geofence), the nominal path, the obstacles (static, or moving: linear, circular, bouncing
inside the workspace), the wind, the vehicle limits, the planner and its settings, the
duration and the seed. :func:`load_scenario` names the field and the rule that a bad file
breaks.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, model_validator

from companion.config import StrictModel, config_dir, read_toml, validate_model
from companion.planner.limits import GeofenceConfig, LimitsConfig
from companion.planner.paths import PathConfig, build_path
from companion.planner.planner import PlannerConfig
from sim_bridge.vehicle.pointmass import PointMassConfig
from sim_bridge.wind import WindConfig

__all__ = [
    "BouncingMotion",
    "CircularMotion",
    "LinearMotion",
    "ObstacleConfig",
    "Scenario",
    "load_scenario",
    "resolve_scenario_path",
]

Vec3 = tuple[float, float, float]


class LinearMotion(StrictModel):
    kind: Literal["linear"] = "linear"
    velocity_ned_mps: Vec3 = Field(description="constant velocity, m/s")


class CircularMotion(StrictModel):
    """A horizontal circle at the obstacle's altitude (its ``center_ned_m`` z)."""

    kind: Literal["circular"] = "circular"
    center_ne_m: tuple[float, float] = Field(description="circle centre N, E, m")
    radius_m: float = Field(gt=0, description="m")
    speed_mps: float = Field(gt=0, description="m/s along the circle")
    clockwise: bool = True
    start_angle_deg: float = Field(0.0, description="from north")


class BouncingMotion(StrictModel):
    """Straight flight that reflects off the workspace's wall, floor and ceiling."""

    kind: Literal["bouncing"] = "bouncing"
    velocity_ned_mps: Vec3 = Field(description="initial velocity, m/s")


Motion = Annotated[LinearMotion | CircularMotion | BouncingMotion, Field(discriminator="kind")]


class ObstacleConfig(StrictModel):
    """A vertical capsule: radius around a vertical segment (sphere when half_height is 0)."""

    id: str = Field(min_length=1, max_length=64)
    center_ned_m: Vec3 = Field(description="segment centre at t=0 (ignored by circular), m")
    radius_m: float = Field(gt=0, le=100, description="m")
    half_height_m: float = Field(0.0, ge=0, description="vertical half extent of the axis, m")
    motion: Motion | None = None
    transponder: bool = Field(False, description="broadcasts ADS-B (for the SITL)")

    @property
    def moving(self) -> bool:
        return self.motion is not None


class Scenario(StrictModel):
    name: str = Field(min_length=1)
    description: str = ""
    seed: int = Field(0, ge=0)
    duration_s: float = Field(gt=0, le=86_400, description="time limit, s")
    goal_tolerance_m: float = Field(2.0, gt=0, description="end-of-path tolerance, m")
    initial_position_ned_m: Vec3 | None = Field(None, description="default: the path start")
    workspace: GeofenceConfig = GeofenceConfig()
    limits: LimitsConfig = LimitsConfig()
    path: PathConfig
    obstacles: list[ObstacleConfig] = Field(default_factory=list)
    wind: WindConfig = WindConfig()
    planner: PlannerConfig = PlannerConfig()
    point_mass: PointMassConfig = PointMassConfig()

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        ids = [o.id for o in self.obstacles]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"obstacle ids must be unique, repeated: {', '.join(dup)}")
        ws = self.workspace
        p0 = self.start_position()
        if not ws.contains(*p0):
            raise ValueError(f"initial position {p0} is outside the workspace")
        path = build_path(self.path)
        n = max(2, min(2000, int(path.duration_s / 0.5)))
        for k in range(n + 1):
            tau = path.duration_s * k / n
            q = path.sample(tau)[0]
            if not ws.contains(*q):
                shown = tuple(round(c, 2) for c in q)
                raise ValueError(f"path leaves the workspace at path time {tau:.1f} s: {shown}")
        return self

    def start_position(self) -> Vec3:
        if self.initial_position_ned_m is not None:
            return self.initial_position_ned_m
        return build_path(self.path).sample(0.0)[0]


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A scenario by file path, or by name from ``configs/scenarios/NAME.toml``."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or len(p.parts) > 1:
        return p
    return config_dir() / "scenarios" / f"{p.name}.toml"


def load_scenario(name_or_path: str | Path) -> Scenario:
    path = resolve_scenario_path(name_or_path)
    data = read_toml(path)
    if "name" not in data:
        data["name"] = path.stem
    return validate_model(Scenario, data, str(path))
