#!/usr/bin/env bash
# Set up the project virtualenv at .venv (Python 3.12) and install lerobot-prefpi into it.
#
# Works on a fresh machine: finds Python 3.12 (PATH, then pyenv), creates the venv, installs
# the dependencies and the project (editable, with the test extra). To skip the ~10 minute
# dependency install on a machine that has done it before, the dependencies live in a venv cached
# outside the clone, keyed by a hash of what it installs from pyproject.toml (dependencies + the
# test extra). The clone's .venv is a small venv of its own layered on that cache (a .pth file
# adds the cache's site-packages; the dependencies' commands get .venv/bin wrappers), and the
# project is installed into .venv only: several clones share one cache without any of them
# pointing another's commands at its sources.
#   PREFPI_VENV_CACHE   cache folder (default: ~/.cache/lerobot-prefpi); set to "off" to build
#                       a plain, complete .venv in the project root instead.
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
# A plain .venv replaces an older setup's link into the cache (never install into the cache through it).
if [ "$cache" = off ] && [ -L .venv ]; then rm .venv; fi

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
if [ "$venv" != "$root/.venv" ]; then
  # An older setup installed the project into the cache itself (and linked .venv to it): undo that.
  if "$venv/bin/python" -m pip show -q lerobot_policy_prefpi >/dev/null 2>&1; then
    "$venv/bin/python" -m pip uninstall -y -q lerobot_policy_prefpi
  fi
  site_of() { "$1" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])'; }
  deps_site="$(site_of "$venv/bin/python")"
  layer="import site; site.addsitedir('$deps_site')"
  if [ -L .venv ] || [ ! -f .venv/pyvenv.cfg ] || [ "$(cat "$(site_of .venv/bin/python 2>/dev/null || echo /nonexistent)/_prefpi_deps.pth" 2>/dev/null)" != "$layer" ]; then
    rm -rf .venv
    "$py" -m venv .venv
    echo "$layer" > "$(site_of .venv/bin/python)/_prefpi_deps.pth"
  fi
  # The dependencies' commands (lerobot-train, torchrun, accelerate, pytest, ...) run on .venv's python.
  for f in "$venv"/bin/*; do
    name="$(basename "$f")"
    case "$name" in python*|pip*|activate*|Activate*) continue ;; esac
    [ -f "$f" ] && head -n 1 "$f" | grep -q "^#!$venv/bin/python" || continue
    { echo "#!$root/.venv/bin/python"; tail -n +2 "$f"; } > ".venv/bin/$name.tmp"
    chmod +x ".venv/bin/$name.tmp"; mv ".venv/bin/$name.tmp" ".venv/bin/$name"
  done
  # ruff (the test extra's linter, run by scripts/test.sh) is a native binary, not a script: link it as it is.
  if [ -x "$venv/bin/ruff" ]; then ln -sfn "$venv/bin/ruff" .venv/bin/ruff; fi
fi
.venv/bin/python -m pip install -q --no-deps --no-build-isolation -e "$root" 2>/dev/null \
  || .venv/bin/python -m pip install -q --no-deps -e "$root"
# FFmpeg's shared libraries for LeRobot's video decoding (torchcodec); one line if not possible.
bash scripts/install_ffmpeg.sh
echo "setup: ready ($root/.venv$([ "$venv" != "$root/.venv" ] && echo ", dependencies from $venv"))"
