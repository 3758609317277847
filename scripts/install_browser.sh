#!/usr/bin/env bash
# Install what the ranking page's browser tests need (tests/test_ranking_ui.py), idempotently:
#   - Debian's headless-capable Chromium and the matching chromedriver (apt, as root or via sudo);
#   - Selenium, the Python driver, into the project's .venv.
# Nothing downloads a browser build of its own: Selenium is pointed at /usr/bin/chromium and
# /usr/bin/chromedriver. Run after scripts/setup.sh:  bash scripts/install_browser.sh
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

if ! { [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; }; then
  sudo=""
  if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null 2>&1 || { echo "install_browser: need root (or sudo) for apt-get install chromium chromium-driver" >&2; exit 1; }
    sudo="sudo"
  fi
  echo "install_browser: apt-get install chromium chromium-driver"
  $sudo apt-get update -q
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q chromium chromium-driver
fi

if [ ! -x .venv/bin/python ]; then
  echo "install_browser: .venv missing; run scripts/setup.sh first" >&2; exit 1
fi
if ! .venv/bin/python -c 'import selenium' 2>/dev/null; then
  echo "install_browser: pip install selenium"
  .venv/bin/python -m pip install -q "selenium>=4.20,<5"
fi
echo "install_browser: ready ($(/usr/bin/chromium --version 2>/dev/null | head -n 1); selenium $(.venv/bin/python -c 'import selenium; print(selenium.__version__)'))"
