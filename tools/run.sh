#!/usr/bin/env bash
# The main job on a fresh machine: sets up .venv, then runs the `companion` command.
# With no arguments it flies the paper scenario in-process and prints its metrics.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
tools/bootstrap.sh >&2
if [ "$#" -eq 0 ]; then
    set -- sim --scenario configs/scenarios/paper.toml
fi
exec .venv/bin/companion "$@"
