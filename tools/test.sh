#!/usr/bin/env bash
# The whole test suite on a fresh machine: sets up .venv from the lock (requirements/dev.txt),
# makes sure the services the integration tests need are installed, then runs ruff (lint and
# format), mypy and pytest.
# Extra arguments go to pytest (e.g. `tools/test.sh -m slow`, `tools/test.sh -k fuzzy`).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
tools/bootstrap.sh dev
# Mosquitto: the MQTT tests start their own broker on a free port from this binary;
# openssl makes the throw-away CA of the TLS test.
need=""
if ! command -v mosquitto >/dev/null 2>&1 && [ ! -x /usr/sbin/mosquitto ]; then need="mosquitto"; fi
if ! command -v openssl >/dev/null 2>&1; then need="$need openssl"; fi
if [ -n "$need" ]; then
    echo "installing$need (apt-get)" >&2
    # shellcheck disable=SC2086
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $need) >&2
fi
echo "== ruff"
.venv/bin/ruff check companion sim_bridge fpid_harness tests tools
echo "== ruff format"
.venv/bin/ruff format --check companion sim_bridge fpid_harness tests tools
echo "== mypy"
.venv/bin/mypy
echo "== pytest"
# Two workers (pytest-xdist, work stealing): the default tier is CPU-bound and serial it
# takes about 6 minutes on 2 cores. PYTEST_WORKERS=0 runs it in this process.
.venv/bin/python -m pytest -n "${PYTEST_WORKERS:-2}" --dist worksteal "$@"
