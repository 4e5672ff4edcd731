#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment in .venv and install the project
# with the extras given as arguments (e.g. `tools/bootstrap.sh dev plot`).
# Idempotent: re-installs only when pyproject.toml changed since the last install.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
py="${PYTHON:-python3}"
if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    echo "error: Python >= 3.11 is required ($py is $("$py" --version 2>&1))" >&2
    exit 2
fi
if [ ! -x .venv/bin/python ]; then
    "$py" -m venv .venv
fi
extras="$(IFS=,; echo "$*")"
spec="."
[ -n "$extras" ] && spec=".[${extras}]"
stamp=".venv/.installed-$(sha256sum pyproject.toml | cut -c1-16)-${extras:-none}"
if [ ! -f "$stamp" ]; then
    .venv/bin/python -m pip install --quiet --upgrade pip >/dev/null 2>&1 || true
    # pip's "Location ... is ignored" lines about this machine's local indexes are noise
    .venv/bin/python -m pip install --quiet -e "$spec" 2> >(grep -v '^WARNING: Location' >&2)
    rm -f .venv/.installed-*
    touch "$stamp"
fi
# Byte-compile the project's own modules (the editable install leaves them as source). With
# PYTHONDONTWRITEBYTECODE set, as on this project's CI machine, every process would
# otherwise compile them again at start-up: about 0.14 s each, twice per `companion demo`.
# Up-to-date files are skipped, so this costs little when nothing changed.
.venv/bin/python -m compileall -q companion sim_bridge >/dev/null
