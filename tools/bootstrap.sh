#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment in .venv and install one locked set of
# dependencies (requirements/SET.txt: every version pinned, every file hashed), then the
# project itself, editable, built from the lock too (no build isolation, so no unpinned
# build backend is fetched). SET is runtime, bench or dev (the default: dev).
#   tools/bootstrap.sh          everything (what tools/test.sh and tools/run.sh use)
#   tools/bootstrap.sh runtime  just what `companion run` imports
# Idempotent: installs again only when the lock or pyproject.toml changed since the last
# install. tools/lock.sh refreshes the lock.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
set_name="${1:-dev}"
lock="requirements/${set_name}.txt"
if [ ! -f "$lock" ]; then
    echo "error: no lock $lock (sets: runtime, bench, dev)" >&2
    exit 2
fi
py="${PYTHON:-python3}"
if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    echo "error: Python >= 3.11 is required ($py is $("$py" --version 2>&1))" >&2
    exit 2
fi
if [ ! -x .venv/bin/python ]; then
    "$py" -m venv .venv
fi
extra_locks=()
[ "$set_name" = dev ] && extra_locks=(requirements/mavproxy.txt)
stamp=".venv/.installed-$(cat pyproject.toml "$lock" "${extra_locks[@]}" | sha256sum | cut -c1-16)-$set_name"
if [ ! -f "$stamp" ]; then
    pip_install() {
        # pip's "Location ... is ignored" lines about this machine's local indexes are noise
        .venv/bin/python -m pip install --quiet --disable-pip-version-check "$@" \
            2> >(grep -v '^WARNING: Location' >&2)
    }
    pip_install --require-hashes -r "$lock"
    if [ "$set_name" = dev ]; then
        # MAVProxy for the interoperability test, headless (its full install pulls in
        # about 1.1 GB: opencv, vtk, wx); it runs beside pymavlink and pyserial
        pip_install --require-hashes --no-deps -r requirements/mavproxy.txt
    fi
    pip_install --no-deps --no-build-isolation -e .
    rm -f .venv/.installed-*
    touch "$stamp"
fi
# Byte-compile the project's own modules (the editable install leaves them as source). With
# PYTHONDONTWRITEBYTECODE set, as on this project's CI machine, every process would
# otherwise compile them again at start-up: about 0.14 s each, twice per `companion demo`.
# Up-to-date files are skipped, so this costs little when nothing changed.
.venv/bin/python -m compileall -q companion sim_bridge fpid_harness >/dev/null
