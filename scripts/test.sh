#!/usr/bin/env bash
# Set up, lint, and run the test suite (small configs; from a clean clone about 24 minutes
# on 2 cores, most of it compilation; the persistent cache in .cache/ makes reruns faster).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/python -m ruff check jaxbroncho tests
exec .venv/bin/python -m pytest "$@"
