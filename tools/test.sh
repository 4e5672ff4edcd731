#!/usr/bin/env bash
# The whole test suite on a fresh machine: sets up .venv with the dev extras, makes sure
# the services the integration tests need are installed, then runs ruff, mypy and pytest.
# Extra arguments go to pytest (e.g. `tools/test.sh -m slow`, `tools/test.sh -k fuzzy`).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
tools/bootstrap.sh dev plot
# MAVProxy for the interoperability test, headless: its full install pulls in about 1.1 GB
# (opencv, vtk, wx); without its dependencies it runs beside pymavlink and pyserial.
if [ ! -x .venv/bin/mavproxy.py ]; then
    .venv/bin/python -m pip install --quiet --no-deps "MAVProxy==1.8.75" "pyserial==3.5" \
        2> >(grep -v '^WARNING: Location' >&2)
fi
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
.venv/bin/ruff check companion sim_bridge tests tools
echo "== mypy"
.venv/bin/mypy
echo "== pytest"
.venv/bin/python -m pytest "$@"
