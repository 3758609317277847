#!/usr/bin/env bash
# Set up the project virtualenv at .venv (Python 3.12) and install lerobot-prefpi into it.
#
# Works on a fresh machine: finds Python 3.12 (PATH, then pyenv), creates the venv, installs
# the dependencies and the project (editable, with the test extra). To skip the ~10 minute
# dependency install on a machine that has done it before, the dependency venv lives in a cache
# outside the clone, keyed by a hash of pyproject.toml's dependency tables, and .venv links to it:
#   PREFPI_VENV_CACHE   cache folder (default: ~/.cache/lerobot-prefpi); set to "off" to build
#                       a plain .venv in the project root instead.
# Idempotent: re-running it only re-installs the project itself (seconds).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
root="$(pwd)"

find_python() {
  local c
  for c in python3.12 "$(command -v pyenv >/dev/null 2>&1 && echo "$(pyenv root)/versions/3.12"*/bin/python3.12 | tr ' ' '\n' | tail -n 1)" \
           "$HOME"/.pyenv/versions/3.12*/bin/python3.12 /usr/bin/python3.12 /usr/local/bin/python3.12; do
    [ -n "$c" ] || continue
    if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys, venv; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then
      "$c" -c 'import sys; print(sys.executable)'; return 0
    fi
  done
  return 1
}

if [ -x .venv/bin/python ] && .venv/bin/python -c 'import lerobot, mujoco' 2>/dev/null; then
  venv="$root/.venv"
else
  py="$(PYENV_VERSION=3.12.1 find_python || PYENV_VERSION= find_python)" || {
    echo "setup: Python 3.12 not found (LeRobot 0.6.1 needs Python >= 3.12). Install it, e.g. 'pyenv install 3.12'." >&2
    exit 1
  }
  key="$("$py" - <<'PY'
import hashlib, json, tomllib
p = tomllib.load(open("pyproject.toml", "rb"))["project"]
deps = {k: p.get(k) for k in ("requires-python", "dependencies", "optional-dependencies")}
print(hashlib.sha256(json.dumps(deps, sort_keys=True).encode()).hexdigest()[:16])
PY
)"
  cache="${PREFPI_VENV_CACHE:-$HOME/.cache/lerobot-prefpi}"
  if [ "$cache" = off ]; then venv="$root/.venv"; else venv="$cache/venv-$key"; fi
  if [ ! -f "$venv/.deps-complete" ]; then
    echo "setup: creating $venv with $py (first time: installs LeRobot 0.6.1 + torch, ~10 min)"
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
    touch "$venv/.deps-complete"
  fi
  if [ "$venv" != "$root/.venv" ]; then rm -rf .venv; ln -s "$venv" .venv; fi
fi
.venv/bin/python -m pip install -q --no-deps --no-build-isolation -e "$root" 2>/dev/null \
  || .venv/bin/python -m pip install -q --no-deps -e "$root"
echo "setup: ready ($(readlink -f .venv))"
