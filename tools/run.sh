#!/usr/bin/env bash
# The main job on a fresh machine: sets up .venv, then runs the `companion` command.
# With no arguments it runs the demo: sim-bridge and the companion flying the paper
# scenario in lockstep over loopback UDP (out/demo/flight.tlog and metrics.json).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
tools/bootstrap.sh dev >&2
if [ "$#" -eq 0 ]; then
    set -- demo --scenario paper --out out/demo
fi
exec .venv/bin/companion "$@"
