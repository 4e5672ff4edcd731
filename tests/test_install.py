"""A plain install, as a user makes it: the wheel built from this checkout, installed into an
empty virtual environment from the lock, with nothing the dev tools bring in. Each extra
adds what its subcommands import (a module the project forgot to declare fails here, as
``packaging`` for scikit-fuzzy once did), and a subcommand whose extra is missing exits 2
naming the ``pip install`` that fixes it.

Slow (two virtual environments, about a minute and a half): CI runs it in the slow tier.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _run(args: list[str | Path], **kwargs: object) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(  # type: ignore[call-overload,no-any-return]
        [str(a) for a in args], capture_output=True, text=True, env=env, check=False, **kwargs
    )


def _ok(args: list[str | Path], **kwargs: object) -> subprocess.CompletedProcess[str]:
    out = _run(args, **kwargs)
    assert out.returncode == 0, f"{args}: exit {out.returncode}\n{out.stdout}\n{out.stderr}"
    return out


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The project's wheel, built as `pip install .` builds it (the locked backend, no
    build isolation: nothing unpinned is fetched)."""
    out = tmp_path_factory.mktemp("wheel")
    _ok(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", out, "."],
        cwd=ROOT,
    )
    (whl,) = out.glob("fpid_apfm_companion-*.whl")
    return whl


def _venv(path: Path, lock: str, wheel: Path, extras: str = "") -> Path:
    """A new virtual environment with ``requirements/<lock>.txt`` (hashes checked), then the
    wheel with no index: pip must find every requirement the wheel declares already there,
    so the lock and the wheel's metadata agree."""
    venv.EnvBuilder(with_pip=True).create(path)
    py = path / "bin" / "python"
    pip: list[str | Path] = [py, "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    _ok([*pip, "--require-hashes", "-r", ROOT / "requirements" / f"{lock}.txt"])
    _ok([*pip, "--no-index", f"{wheel}{extras}"])
    return path / "bin" / "companion"


def test_the_runtime_install_runs_the_daemon_and_the_simulation_only(
    wheel: Path, tmp_path: Path
) -> None:
    companion = _venv(tmp_path / "runtime", "runtime", wheel)
    py = tmp_path / "runtime" / "bin" / "python"
    check = _ok([companion, "check-config"], cwd=tmp_path)
    assert "configuration OK" in check.stdout
    assert "scenario paper" in check.stdout  # the configs ship inside the wheel
    _ok([companion, "run", "--help"], cwd=tmp_path)
    sim = _ok([companion, "sim", "--scenario", "crossing", "--json"], cwd=tmp_path)
    assert '"completed": true' in sim.stdout
    # none of the extras' libraries is there: the daemon does not need them
    extras = ("skfuzzy", "scipy", "networkx", "mavsdk", "matplotlib", "pytest")
    code = f"import importlib.util as u; print([m for m in {extras!r} if u.find_spec(m)])"
    probe = _ok([py, "-c", code])
    assert probe.stdout.strip() == "[]"
    bench = _run([companion, "bench", "--quick"], cwd=tmp_path)
    assert bench.returncode == 2
    assert "pip install 'fpid-apfm-companion[bench]'" in bench.stderr
    assert "Traceback" not in bench.stderr


def test_the_bench_extra_runs_the_benchmark(wheel: Path, tmp_path: Path) -> None:
    companion = _venv(tmp_path / "bench", "bench", wheel, "[sim,bench]")
    out = _ok([companion, "bench", "--quick", "--json"], cwd=tmp_path, timeout=900)
    figures = json.loads(out.stdout)
    # the skfuzzy oracle, the simulators and the daemon all ran from the installed wheel
    for key in ("fuzzy_speedup", "sim_realtime_factor", "sitl_lockstep_realtime_factor"):
        assert isinstance(figures[key], float | int), (key, figures[key])
    # the real logs the replay figures need are in the source checkout only: said, not hidden
    assert figures["replay_vs_pymavlink"] is None
    assert "source checkout" in figures["replay_problems"][0]
