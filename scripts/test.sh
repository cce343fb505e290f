#!/usr/bin/env bash
# Runs the whole test suite. Installs what it needs first (venv, pinned
# packages, Debian packages for the firmware tests where it may).
# Extra arguments go to pytest, e.g. scripts/test.sh -k calibration
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/bootstrap.sh" --test
. "$root/scripts/ros-env.sh"
venv="${CTSDR_VENV:-$root/.venv}"
cd "$root"
echo "[test] ROS_DOMAIN_ID=$ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE" >&2
exec "$venv/bin/python" -m pytest "$@"
