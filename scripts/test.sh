#!/usr/bin/env bash
# Quick start 2/2: set up (incl. Chromium), then run the test suite.
# Extra arguments go to pytest (e.g. -m "not slow", -k ingest). Two xdist workers by default
# (PYTEST_WORKERS=1 for one process); each test module stays in one worker (--dist loadfile), so
# its module-scoped fixtures (a collection, a trained model, a Ray cluster) are built once.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
source .venv/bin/activate
export MUJOCO_GL=${MUJOCO_GL:-osmesa}
workers=${PYTEST_WORKERS:-2}
if [[ $workers -gt 1 ]]; then
  python -m pytest -n "$workers" --dist loadfile "$@"
else
  python -m pytest "$@"
fi
