#!/usr/bin/env bash
# Creates (or refreshes) the project's virtual environment so that a fresh
# Debian/Ubuntu machine with only Python 3.11+ can run the rig and the tests.
# Usage: scripts/bootstrap.sh [--test | --print-digests]
#   --test  also installs the test tools and the Debian packages the
#           firmware-in-the-loop tests need (listed in scripts/apt-packages.txt).
#   --print-digests  prints the digests the venv's stamps must hold, changes nothing.
# The venv lives in $CTSDR_VENV (default: .venv in the repository). An install is
# skipped while its stamp file holds the digest of the files it was made from; a test
# install (requirements-test.txt pulls in requirements.txt) also serves the runtime.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${CTSDR_VENV:-$root/.venv}"
want_test=0
[ "${1:-}" = "--test" ] && want_test=1

digest_of() {
  # the package folders too: setup.py finds them, and the editable install maps only the
  # ones that existed when it ran (a new one would not import until the next install)
  { cat "$root/requirements.txt" "$1" "$root/setup.py" "$root/setup.cfg"
    (cd "$root" && ls -1 -- */__init__.py); } | sha256sum | cut -d' ' -f1
}
runtime_digest="$(digest_of "$root/requirements.txt")"
test_digest="$(digest_of "$root/requirements-test.txt")"
if [ "${1:-}" = "--print-digests" ]; then
  echo "runtime $runtime_digest"
  echo "test $test_digest"
  exit 0
fi

say() { echo "[bootstrap] $*" >&2; }
can_apt() { [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; }
apt_updated=0
apt_install() {
  if [ $apt_updated = 0 ]; then
    DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null
    apt_updated=1
  fi
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

py="${PYTHON:-python3}"
if ! command -v "$py" >/dev/null 2>&1; then
  say "no $py on PATH: install Python 3.11 or newer first"; exit 1
fi
if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  say "$py is $("$py" -V 2>&1); ctsdr needs Python 3.11 or newer"; exit 1
fi

if [ ! -x "$venv/bin/python" ]; then
  if ! "$py" -c 'import venv, ensurepip' >/dev/null 2>&1; then
    if can_apt; then
      say "installing python3-venv"; apt_install python3-venv
    else
      say "Python's venv module is missing: run 'sudo apt-get install python3-venv'"; exit 1
    fi
  fi
  say "creating $venv"
  "$py" -m venv "$venv"
fi

runtime_stamp="$venv/.ctsdr-stamp"
test_stamp="$venv/.ctsdr-stamp-test"
stamp_holds() { [ -f "$1" ] && [ "$(cat "$1")" = "$2" ]; }
reqs="$root/requirements.txt"
stamp="$runtime_stamp"
digest="$runtime_digest"
if [ $want_test = 1 ]; then
  reqs="$root/requirements-test.txt"
  stamp="$test_stamp"
  digest="$test_digest"
fi
up_to_date=0
stamp_holds "$stamp" "$digest" && up_to_date=1
# what scripts/test.sh installed covers the demo too: no second pip run for it
[ $want_test = 0 ] && stamp_holds "$test_stamp" "$test_digest" && up_to_date=1
if [ $up_to_date = 0 ]; then
  say "installing pinned Python dependencies (first run takes a few minutes)"
  # This machine's pip config may list local package folders that are absent; pip warns
  # once per package about them. The lines are noise, so they are filtered.
  pip_quiet() {
    "$venv/bin/python" -m pip install -q --disable-pip-version-check "$@" 2>&1 \
      | { grep -v "^WARNING: Location '.*' is ignored" || true; }
  }
  pip_quiet -r "$reqs"
  pip_quiet --no-deps -e "$root"
  echo "$digest" > "$stamp"
fi

if [ $want_test = 1 ] && [ -f "$root/scripts/apt-packages.txt" ]; then
  missing=()
  while read -r pkg; do
    case "$pkg" in ''|'#'*) continue ;; esac
    dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
  done < "$root/scripts/apt-packages.txt"
  if [ ${#missing[@]} -gt 0 ]; then
    if can_apt; then
      say "installing Debian packages for firmware-in-the-loop tests: ${missing[*]}"
      apt_install "${missing[@]}" || say "WARNING: apt-get failed; firmware tests will be skipped"
    else
      say "WARNING: Debian packages missing (${missing[*]}): firmware-in-the-loop tests will be SKIPPED."
      say "         Install them with: sudo apt-get install ${missing[*]}"
    fi
  fi
fi
