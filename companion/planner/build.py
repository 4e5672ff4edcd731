"""The planner a mission asks for, its fuzzy system compiled (or taken from the table
cache)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from companion.mission.models import Mission
from companion.planner.paths import build_path
from companion.planner.planner import Planner

__all__ = ["PlannerKind", "build_planner"]

PlannerKind = Literal["fpid", "classic"]


def build_planner(
    mission: Mission, kind: PlannerKind | None = None, *, fis_cache_dir: Path | None = None
) -> Planner:
    """The mission's planner (or the one ``kind`` asks for), fuzzy system compiled/cached."""
    cfg = mission.planner
    if kind is not None and kind != cfg.kind:
        cfg = cfg.model_copy(update={"kind": kind})
    fis = None
    if cfg.kind == "fpid":
        from companion.fuzzy import compile_fis, load_fuzzy_config  # noqa: PLC0415

        fis = compile_fis(load_fuzzy_config(cfg.fuzzy_path()), cache_dir=fis_cache_dir)
    return Planner(cfg, mission.limits, mission.workspace, build_path(mission.path), fis)
