"""The dependency rules of ARCHITECTURE.md, checked on the code: the daemon (``companion``)
never imports the simulator (``sim_bridge``) or the harness (``fpid_harness``), nor the
extras' libraries; a scenario is a mission plus the simulation fields."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

from companion.mission.models import SIMULATION_FIELDS, Mission, load_mission
from sim_bridge.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]
#: what the daemon must not load: the simulator, the harness, and what only extras bring
FORBIDDEN = ("sim_bridge", "fpid_harness", "skfuzzy", "scipy", "networkx", "mavsdk", "matplotlib")
#: the only companion module that may name sim_bridge or fpid_harness, and only inside the
#: functions of the subcommands that need them (imported lazily, after the extra check)
LAZY_ENTRY = ROOT / "companion" / "cli.py"


def _loaded_by(statement: str) -> list[str]:
    code = f"import sys, json\n{statement}\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    loaded: list[str] = json.loads(out.stdout.splitlines()[-1])
    return [m for m in loaded if m.split(".")[0] in FORBIDDEN]


def test_the_daemon_loads_no_simulator_harness_or_extra() -> None:
    assert _loaded_by("import companion.service") == []


def test_the_command_line_loads_none_until_a_subcommand_needs_it() -> None:
    assert _loaded_by("import companion.cli") == []
    assert _loaded_by("from companion.cli import main; main(['check-config'])") == []


def test_the_replay_and_report_load_no_simulator() -> None:
    loaded = _loaded_by(
        "import companion.replay.cli, companion.replay.openloop, companion.report.analysis"
    )
    assert [m for m in loaded if m.startswith(("sim_bridge", "fpid_harness"))] == []


def _top_level_imports(path: Path) -> set[str]:
    """Every package an import statement in ``path`` names, with the function it sits in
    (``""`` at module level)."""
    tree = ast.parse(path.read_text(), str(path))
    found: set[str] = set()

    def visit(node: ast.AST, func: str) -> None:
        for child in ast.iter_child_nodes(node):
            inner = (
                child.name if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) else func
            )
            if isinstance(child, ast.Import):
                found.update(f"{func}:{a.name.split('.')[0]}" for a in child.names)
            elif isinstance(child, ast.ImportFrom) and child.module and child.level == 0:
                found.add(f"{func}:{child.module.split('.')[0]}")
            visit(child, inner)

    visit(tree, "")
    return found


def test_no_companion_module_imports_the_simulator_or_the_harness() -> None:
    offenders = []
    for path in sorted((ROOT / "companion").rglob("*.py")):
        for entry in _top_level_imports(path):
            func, _, package = entry.partition(":")
            if package not in ("sim_bridge", "fpid_harness"):
                continue
            if path == LAZY_ENTRY and func.startswith("_cmd_"):
                continue  # a subcommand's lazy import
            offenders.append(f"{path.relative_to(ROOT)} ({func or 'module level'}): {package}")
    assert offenders == []


def test_a_scenario_is_the_mission_plus_the_simulation_fields() -> None:
    assert set(Scenario.model_fields) - set(Mission.model_fields) == SIMULATION_FIELDS
    assert set(Mission.model_fields) <= set(Scenario.model_fields)


def test_a_scenario_file_read_as_a_mission_is_the_scenarios_mission() -> None:
    for name in ("paper", "crossing", "forest", "trap"):
        scenario = load_scenario(name)
        assert load_mission(name) == scenario.mission()
