#!/usr/bin/env bash
# Idempotent set-up on Debian: apt packages, a venv in .venv, pinned Python deps by role.
#   bash scripts/setup.sh             # runtime: requirements.lock (what scripts/repro.sh needs)
#   bash scripts/setup.sh --cluster   # + requirements-cluster.lock (Ray sweep, MLflow auth server)
#   bash scripts/setup.sh --dev       # + requirements-dev.lock and the cluster lock (tests, lint)
#   bash scripts/setup.sh --test      # --dev + Chromium for the browser tests (scripts/test.sh)
set -euo pipefail
cd "$(dirname "$0")/.."

mode=${1:-}
LOCKS=(requirements.lock)
case "$mode" in
  "") ;;
  --cluster) LOCKS+=(requirements-cluster.lock) ;;
  --dev | --test) LOCKS+=(requirements-dev.lock requirements-cluster.lock) ;;
  *) echo "error: setup.sh: unknown option '$mode' (give none, --cluster, --dev or --test)" >&2; exit 2 ;;
esac

APT_PKGS=(libosmesa6 libgl1 libgomp1 git)
if [[ $mode == --test ]]; then APT_PKGS+=(chromium); fi

missing=()
for p in "${APT_PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  echo "setup: installing apt packages: ${missing[*]}"
  SUDO=""; [[ $(id -u) -ne 0 ]] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
if [[ ! -x .venv/bin/python ]]; then
  echo "setup: creating .venv"
  "$PY" -m venv .venv
fi
# Reinstall only when a lock this mode needs (or pyproject.toml) changed since the last successful
# install: the stamp holds one hash per lock file installed, so running the runtime set-up after
# --test (scripts/repro.sh after scripts/test.sh) installs nothing.
stamp=.venv/.requirements.sha256
[[ -f $stamp ]] || : >"$stamp"
todo=()
for lock in "${LOCKS[@]}" pyproject.toml; do
  line="$(sha256sum "$lock")"
  grep -qxF "$line" "$stamp" || todo+=("$lock")
done
if ((${#todo[@]})); then
  echo "setup: installing Python packages (${LOCKS[*]}; torch==2.13.0 CPU)"
  .venv/bin/python -m pip install -q --upgrade pip
  args=()
  for lock in "${LOCKS[@]}"; do args+=(-r "$lock"); done
  .venv/bin/python -m pip install -q "${args[@]}"
  .venv/bin/python -m pip install -q --no-deps --no-build-isolation -e .
  for lock in "${LOCKS[@]}" pyproject.toml; do
    sed -i "\\|  $lock\$|d" "$stamp"
    sha256sum "$lock" >>"$stamp"
  done
fi
# The Rerun viewer would otherwise try to send usage analytics.
.venv/bin/rerun analytics disable >/dev/null 2>&1 || true
