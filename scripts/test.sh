#!/usr/bin/env bash
# Quick start 2/2: set up (incl. Chromium), then run the test suite.
# Extra arguments go to pytest (e.g. -m "not slow", -k ingest).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
source .venv/bin/activate
export MUJOCO_GL=${MUJOCO_GL:-osmesa}
python -m pytest "$@"
