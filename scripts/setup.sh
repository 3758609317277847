#!/usr/bin/env bash
# Set up the project virtualenv at .venv (Python 3.12) and install lerobot-prefpi into it.
#
# Works on a fresh machine: finds Python 3.12 (PATH, then pyenv), creates the venv, installs
# the dependencies and the project (editable, with the test extra). To skip the ~10 minute
# dependency install on a machine that has done it before, the dependency venv lives in a cache
# outside the clone, keyed by a hash of what it installs from pyproject.toml (dependencies + the
# test extra), and .venv links to it:
#   PREFPI_VENV_CACHE   cache folder (default: ~/.cache/lerobot-prefpi); set to "off" to build
#                       a plain .venv in the project root instead.
# Idempotent: when the dependencies are unchanged it only re-installs the project itself (seconds).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
root="$(pwd)"

find_python() {
  local c
  for c in python3.12 "$HOME"/.pyenv/versions/3.12*/bin/python3.12 /usr/bin/python3.12 /usr/local/bin/python3.12; do
    if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys, venv; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then
      "$c" -c 'import sys; print(sys.executable)'; return 0
    fi
  done
  if command -v pyenv >/dev/null 2>&1; then
    for c in "$(pyenv root)"/versions/3.12*/bin/python3.12; do
      [ -x "$c" ] && { echo "$c"; return 0; }
    done
  fi
  return 1
}

py="$(PYENV_VERSION=3.12.1 find_python 2>/dev/null || find_python)" || {
  echo "setup: Python 3.12 not found (LeRobot 0.6.1 needs Python >= 3.12). Install it, e.g. 'pyenv install 3.12'." >&2
  exit 1
}
key="$("$py" - <<'PY'
import hashlib, json, tomllib
p = tomllib.load(open("pyproject.toml", "rb"))["project"]
deps = {"python": p.get("requires-python"), "deps": p["dependencies"], "test": p["optional-dependencies"]["test"]}
print(hashlib.sha256(json.dumps(deps, sort_keys=True).encode()).hexdigest()[:16])
PY
)"
cache="${PREFPI_VENV_CACHE:-$HOME/.cache/lerobot-prefpi}"
if [ "$cache" = off ]; then venv="$root/.venv"; else venv="$cache/venv-$key"; fi

if [ "$(cat "$venv/.deps-key" 2>/dev/null)" != "$key" ]; then
  echo "setup: creating $venv with $py (first time for these dependencies: LeRobot 0.6.1 + torch, ~10 min)"
  # A linked .venv keeps pointing at the old cache until the new one is complete (below).
  rm -rf "$venv"; mkdir -p "$(dirname "$venv")"
  "$py" -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade pip
  # Dependencies only (the project itself is installed below, editable, from this clone).
  "$venv/bin/python" - > "$venv/requirements.txt" <<'PY'
import tomllib
p = tomllib.load(open("pyproject.toml", "rb"))["project"]
print("\n".join(p["dependencies"] + p["optional-dependencies"]["test"]))
PY
  "$venv/bin/python" -m pip install -r "$venv/requirements.txt"
  echo "$key" > "$venv/.deps-key"
fi
if [ "$venv" != "$root/.venv" ] && [ "$(readlink .venv 2>/dev/null)" != "$venv" ]; then
  rm -rf .venv; ln -s "$venv" .venv
fi
.venv/bin/python -m pip install -q --no-deps --no-build-isolation -e "$root" 2>/dev/null \
  || .venv/bin/python -m pip install -q --no-deps -e "$root"
# FFmpeg's shared libraries for LeRobot's video decoding (torchcodec); one line if not possible.
bash scripts/install_ffmpeg.sh
echo "setup: ready ($(readlink -f .venv))"
