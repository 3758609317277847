#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the test suite, offline, on the CPU.
#   bash scripts/test.sh                 # default tiers (slow end-to-end tests excluded)
#   bash scripts/test.sh -m slow         # only the slow end-to-end tests
# Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
# Debian's Chromium + chromedriver for the ranking page's browser tests (CI must have them).
if ! bash scripts/install_browser.sh; then
  if [ "${CI:-}" = true ]; then echo "test.sh: could not install the browser for the ranking-page tests" >&2; exit 1; fi
  echo "test.sh: no browser; the ranking-page browser tests will be skipped (with the reason)" >&2
fi
export MENAGERIE_ROOT="${MENAGERIE_ROOT:-$(cd .. && pwd)/shared/menagerie}"
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled
# Lint first (ruff, from the test extra; its rules are pyproject's [tool.ruff]): any finding fails the run.
if ! .venv/bin/ruff check .; then
  echo "test.sh: ruff check found errors (listed above); fix them (.venv/bin/ruff check .) before the tests run" >&2
  exit 1
fi
set +e
.venv/bin/python -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "test.sh: pytest collected no tests" >&2; exit 1; fi
exit "$rc"
