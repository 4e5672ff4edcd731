"""Shared fixtures: the shipped configs, and a fuzzy-table cache private to the test run."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from companion.config import config_dir

# default: the same examples every run (derived from each test's name), so a green run on
# one machine is green on a clean checkout; "explore" (HYPOTHESIS_PROFILE=explore) draws
# new random examples, more of them, to hunt for bugs (a failure prints its seed and the
# falsifying example: add it to the test with @example)
_QUIET = [HealthCheck.too_slow]
settings.register_profile("default", deadline=None, derandomize=True, suppress_health_check=_QUIET)
settings.register_profile("explore", deadline=None, max_examples=300, suppress_health_check=_QUIET)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

CONFIGS = config_dir()

# a real Mosquitto on a free loopback port, per test (tests/mqtt_broker.py)
pytest_plugins = ["tests.mqtt_broker", "tests.flights"]


#: set by the process that made the run's cache; pytest-xdist's workers inherit it
_OWN_CACHE = "FPID_TEST_CACHE"


def pytest_configure(config: pytest.Config) -> None:
    """Keep the test run from reading or writing the user's ~/.cache: one cache for the
    run, made by the main process and shared by its xdist workers (which inherit the
    environment), so the fuzzy tables are compiled once per run (writes are atomic).

    Set before collection, since test modules compile the fuzzy system at import.
    """
    if os.environ.get(_OWN_CACHE) and os.environ.get("PYTEST_XDIST_WORKER"):
        return  # a worker: the main process's cache
    cache = tempfile.mkdtemp(prefix="fpid-test-cache-")
    os.environ["XDG_CACHE_HOME"] = cache
    os.environ[_OWN_CACHE] = cache


def pytest_unconfigure(config: pytest.Config) -> None:
    if os.environ.get("PYTEST_XDIST_WORKER"):
        return  # the main process removes it, after every worker is done
    shutil.rmtree(os.environ.get(_OWN_CACHE, ""), ignore_errors=True)


@pytest.fixture(scope="session")
def configs() -> Path:
    return CONFIGS
