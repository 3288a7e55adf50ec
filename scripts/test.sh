#!/usr/bin/env bash
# Set up, lint, and run the test suite (small configs; about 10 minutes on 2 cores).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/python -m ruff check jaxbroncho tests
exec .venv/bin/python -m pytest "$@"
