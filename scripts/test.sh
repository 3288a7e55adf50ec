#!/usr/bin/env bash
# Set up, lint, and run the test suite (small configs; most of its time is XLA compiling,
# which runs on one core, so two pytest workers share the files: JAXBRONCHO_TEST_WORKERS,
# default 2; 0 runs in this process. The persistent cache in .cache/ makes reruns faster).
# loadgroup: tests/conftest.py makes each file a work unit, puts files that share a
# compiled session fixture in one unit, and orders the units heaviest first (which
# --no-loadscope-reorder keeps).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/python -m ruff check .  # the package, tests, scripts and notebooks
exec .venv/bin/python -m pytest -n "${JAXBRONCHO_TEST_WORKERS:-2}" --dist loadgroup --no-loadscope-reorder "$@"
