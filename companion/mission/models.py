"""Mission files, validated with pydantic (extra="forbid").

A mission is what the companion flies: the workspace (the geofence), the vehicle limits,
the nominal path, the obstacles it knows of from its configuration (static, or declared
movers: linear, circular, bouncing inside the workspace, for which it expects a feed) and
the planner with its settings. :func:`load_mission` names the field and the rule that a
bad file breaks.

Mission files live in ``configs/scenarios/``: a simulation scenario (``sim_bridge.scenario``)
is a mission plus the fields only a simulator reads (:data:`SIMULATION_FIELDS`: wind, the
point-mass plant, the seed, the duration, the initial position). The daemon reads such a
file as a mission and leaves those fields to the simulator.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from companion.config import StrictModel, config_dir, read_toml, validate_model
from companion.planner.limits import GeofenceConfig, LimitsConfig
from companion.planner.paths import PathConfig, build_path
from companion.planner.planner import PlannerConfig

__all__ = [
    "SIMULATION_FIELDS",
    "BouncingMotion",
    "CircularMotion",
    "LinearMotion",
    "Mission",
    "ObstacleConfig",
    "load_mission",
    "mission_data",
    "resolve_mission_path",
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


#: the top-level fields of a scenario file that only a simulator reads (sim_bridge's
#: Scenario adds exactly these to the Mission; a test holds the two to it)
SIMULATION_FIELDS = frozenset(
    {"seed", "duration_s", "initial_position_ned_m", "wind", "point_mass"}
)


class Mission(StrictModel):
    name: str = Field(min_length=1)
    description: str = ""
    goal_tolerance_m: float = Field(2.0, gt=0, description="end-of-path tolerance, m")
    workspace: GeofenceConfig = GeofenceConfig()
    limits: LimitsConfig = LimitsConfig()
    path: PathConfig
    obstacles: list[ObstacleConfig] = Field(default_factory=list)
    planner: PlannerConfig = PlannerConfig()

    @model_validator(mode="after")
    def _consistent(self) -> Mission:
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
        """Where the flight starts: the nominal path's start."""
        return build_path(self.path).sample(0.0)[0]


def resolve_mission_path(name_or_path: str | Path) -> Path:
    """A mission (or scenario) by file path, or by name from ``configs/scenarios/NAME.toml``."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or len(p.parts) > 1:
        return p
    return config_dir() / "scenarios" / f"{p.name}.toml"


def mission_data(name_or_path: str | Path) -> tuple[Path, dict[str, Any]]:
    """The file's path and its TOML table, ``name`` defaulting to the file's stem."""
    path = resolve_mission_path(name_or_path)
    data = read_toml(path)
    if "name" not in data:
        data["name"] = path.stem
    return path, data


def load_mission(name_or_path: str | Path) -> Mission:
    """The mission of a mission or scenario file (the simulation fields left out)."""
    path, data = mission_data(name_or_path)
    mission = {k: v for k, v in data.items() if k not in SIMULATION_FIELDS}
    return validate_model(Mission, mission, str(path))
