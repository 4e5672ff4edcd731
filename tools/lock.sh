#!/usr/bin/env bash
# Refresh the dependency lock in requirements/ from pyproject.toml (and requirements/*.in):
# every version pinned, with the hashes of every file PyPI has for it, for every platform
# (x86_64 and aarch64 Linux, the Raspberry Pi and Jetson included). Run it after changing
# a dependency, commit what it changes, and the next `tools/test.sh` installs exactly that.
#   tools/lock.sh            keep the pinned versions that still fit, add what is new
#   tools/lock.sh --upgrade  move every package to its newest version that fits
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
uv_version="0.13.15"
tool=".lockenv"
if [ ! -x "$tool/bin/uv" ] || [ "$("$tool/bin/uv" --version | cut -d' ' -f2)" != "$uv_version" ]; then
    python3 -m venv "$tool"
    "$tool/bin/python" -m pip install --quiet "uv==$uv_version" 2> >(grep -v '^WARNING: Location' >&2)
fi
uv="$tool/bin/uv"
common=(--universal --python-version 3.11 --generate-hashes --quiet --no-header
        --index-url https://pypi.org/simple "$@")
# Each set includes the build backend (requirements/build.in), so that the project itself
# is built from the lock too (pip --no-build-isolation).
# runtime: what `companion run` needs (`pip install .` on the aircraft)
"$uv" pip compile pyproject.toml requirements/build.in "${common[@]}" -o requirements/runtime.txt
# runtime + the sim and bench extras (`companion sim`, `companion bench`)
"$uv" pip compile pyproject.toml requirements/build.in --extra sim --extra bench "${common[@]}" -o requirements/bench.txt
# everything: all extras and the dev tools (tools/test.sh, CI)
"$uv" pip compile pyproject.toml requirements/build.in --all-extras "${common[@]}" -o requirements/dev.txt
# MAVProxy, headless (installed with --no-deps)
"$uv" pip compile requirements/mavproxy.in --no-deps "${common[@]}" -o requirements/mavproxy.txt
echo "lock refreshed: requirements/{runtime,bench,dev,mavproxy}.txt" >&2
