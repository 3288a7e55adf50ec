#!/usr/bin/env bash
# The main job on the default small config: set up, then run it.
# Writes its results under out/ (pictures, mesh, JSON summaries).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m jaxbroncho.main "$@"
