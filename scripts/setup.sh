#!/usr/bin/env bash
# Create .venv and install jaxbroncho (editable, with test tools). Safe to run
# again: it reinstalls only when pyproject.toml changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for cand in python3.11 python3 python; do
    if command -v "$cand" >/dev/null 2>&1; then PY=$cand; break; fi
  done
fi
[ -n "$PY" ] || { echo "setup: no python3 found (need Python 3.11)" >&2; exit 1; }
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
stamp=.venv/.jaxbroncho-installed
want=$(sha1sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing jaxbroncho and its dependencies into .venv"
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -e ".[dev]"
  echo "$want" > "$stamp"
fi
# The viewer's browser test (tests/viewer/test_browser.py) drives Debian's Chromium
# through Selenium; it skips, saying so, where there is none. Installed with apt when
# this runs as root and neither is there yet (about 300 MB; JAXBRONCHO_NO_BROWSER=1
# skips it).
if [ -z "${JAXBRONCHO_NO_BROWSER:-}" ] && ! command -v chromedriver >/dev/null 2>&1 \
   && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "setup: installing chromium and chromium-driver (apt) for the viewer's browser test"
  apt_install() {
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
      chromium chromium-driver >/dev/null 2>&1
  }
  apt_install || { apt-get update -q >/dev/null 2>&1 && apt_install; } \
    || echo "setup: could not install chromium; the viewer's browser test will skip" >&2
fi
