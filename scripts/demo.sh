#!/usr/bin/env bash
# The main job: a short simulated trial set through the trial runner (ctsdr demo is
# ctsdr trial with demo defaults), no hardware needed: one bag per trial, the table
# beside the paper's Table I, the figures. Installs what it needs first. Extra
# arguments go to 'ctsdr demo' (--help lists them).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/bootstrap.sh"
. "$root/scripts/ros-env.sh"
venv="${CTSDR_VENV:-$root/.venv}"
cd "$root"
exec "$venv/bin/ctsdr" demo "$@"
