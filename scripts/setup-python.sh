#!/usr/bin/env bash
# Creates the project's Python environment for the Python simulator client
# (clients/python) and its Gymnasium example: a venv in .venv (git-ignored;
# FGRL_VENV overrides), with the pinned packages of
# clients/python/requirements.txt and the client itself (`pip install -e`).
#
# Idempotent: when the venv exists and was made from the same requirements,
# pyproject.toml and Python, the script only checks that the packages import
# (well under a second) and exits. Otherwise it (re)installs into the venv.
# The last line printed on stdout is the venv's python, e.g.
#   PY=$(scripts/setup-python.sh | tail -n1)
# Needs python3 (3.11 or newer; PYTHON overrides) with the venv module
# (Debian: apt-get install python3-venv) and PyPI.
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)
VENV=${FGRL_VENV:-$ROOT/.venv}
PYTHON=${PYTHON:-python3}
CLIENT="$ROOT/clients/python"
REQ="$CLIENT/requirements.txt"
STAMP="$VENV/.fgrl-setup-stamp"
IMPORTS="import fgrl_client, iceoryx2, numpy, gymnasium, mujoco"

log() { echo "setup-python: $*" >&2; }
die() { log "$*"; exit 1; }

command -v "$PYTHON" >/dev/null 2>&1 ||
  die "$PYTHON not found: install Python 3.11 or newer (Debian: apt-get install python3 python3-venv), or set PYTHON=/path/to/python3"
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' ||
  die "$("$PYTHON" --version 2>&1) is too old: the client's pinned numpy and the example need Python 3.11 or newer (set PYTHON=...)"

hash_of() {
  if command -v sha256sum >/dev/null 2>&1; then sha256sum | cut -d' ' -f1; else shasum -a 256 | cut -d' ' -f1; fi
}
WANT=$({ cat "$REQ" "$CLIENT/pyproject.toml"; "$PYTHON" -c 'import sys; print(sys.version)'; echo "$CLIENT"; } | hash_of)

if [ -x "$VENV/bin/python" ] && [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$WANT" ] &&
  "$VENV/bin/python" -c "$IMPORTS" 2>/dev/null; then
  log "up to date ($VENV)"
  echo "$VENV/bin/python"
  exit 0
fi

if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  log "creating the venv $VENV with $("$PYTHON" --version 2>&1)"
  rm -rf "$VENV"
  "$PYTHON" -m venv "$VENV" ||
    die "'$PYTHON -m venv' failed: install the venv module (Debian: apt-get install python3-venv)"
fi
rm -f "$STAMP"
log "installing the pinned packages of ${REQ#"$ROOT"/}"
"$VENV/bin/python" -m pip install --disable-pip-version-check --quiet --no-compile -r "$REQ" ||
  die "pip could not install ${REQ#"$ROOT"/} (is PyPI reachable?)"
log "installing the client (editable) from ${CLIENT#"$ROOT"/}"
"$VENV/bin/python" -m pip install --disable-pip-version-check --quiet --no-deps \
  --no-build-isolation -e "$CLIENT" ||
  die "pip could not install the client from $CLIENT"
"$VENV/bin/python" -c "$IMPORTS" || die "the venv's packages do not import"
echo "$WANT" >"$STAMP"
log "ready ($VENV)"
echo "$VENV/bin/python"
