#!/usr/bin/env bash
# Quick start 2/2: set up (+ the dev and cluster locks, Chromium), then run the tests.
#   bash scripts/test.sh            # all: the full suite, as CI runs it (tiny dvc repro, Ray cluster, browser)
#   bash scripts/test.sh fast       # the fast tier: no subprocess, no rendering, tens of training steps
# Extra arguments go to pytest (e.g. -k ingest, -x). Two xdist workers by default (PYTEST_WORKERS=1
# for one process); each test module stays in one worker (--dist loadfile), so its module-scoped
# fixtures (a collection, a trained model, a Ray cluster) are built once, and the modules run in the
# order tests/conftest.py sets (--no-loadscope-reorder). The 15 slowest tests are always listed.
set -euo pipefail
cd "$(dirname "$0")/.."
tier=all
case "${1:-}" in
  fast | all) tier=$1; shift ;;
esac
if [[ $tier == fast ]]; then
  bash scripts/setup.sh --dev
  export PIPELINE_TEST_TIER=fast
  set -- -m "not slow" "$@"
else
  bash scripts/setup.sh --test
  unset PIPELINE_TEST_TIER
fi
source .venv/bin/activate
export MUJOCO_GL=${MUJOCO_GL:-osmesa}
workers=${PYTEST_WORKERS:-2}
if [[ $workers -gt 1 ]]; then
  python -m pytest -n "$workers" --dist loadfile --no-loadscope-reorder --durations=15 "$@"
else
  python -m pytest --durations=15 "$@"
fi
