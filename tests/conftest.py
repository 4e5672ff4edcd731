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


def pytest_configure(config: pytest.Config) -> None:
    """Keep the test run from reading or writing the user's ~/.cache.

    Set before collection, since test modules compile the fuzzy system at import.
    """
    os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="fpid-test-cache-")


def pytest_unconfigure(config: pytest.Config) -> None:
    shutil.rmtree(os.environ.get("XDG_CACHE_HOME", ""), ignore_errors=True)


@pytest.fixture(scope="session")
def configs() -> Path:
    return CONFIGS
