#!/usr/bin/env bash
# The main job: the whole simulated rig end to end, no hardware needed.
# Installs what it needs first. Extra arguments go to 'ctsdr demo'.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/bootstrap.sh"
. "$root/scripts/ros-env.sh"
venv="${CTSDR_VENV:-$root/.venv}"
cd "$root"
exec "$venv/bin/ctsdr" demo "$@"
