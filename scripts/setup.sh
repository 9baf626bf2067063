#!/usr/bin/env bash
# Idempotent set-up on Debian: apt packages, a venv in .venv, pinned Python deps.
#   bash scripts/setup.sh          # pipeline deps
#   bash scripts/setup.sh --test   # + Chromium for the browser test
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PKGS=(libosmesa6 libusb-1.0-0 libgl1 libgomp1 git)
if [[ "${1:-}" == "--test" ]]; then APT_PKGS+=(chromium); fi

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
# Reinstall only when the lock changed since the last successful install.
stamp=.venv/.requirements.sha256
want=$(sha256sum requirements.lock pyproject.toml | sha256sum | cut -d' ' -f1)
if [[ ! -f $stamp || "$(cat "$stamp")" != "$want" ]]; then
  echo "setup: installing Python packages (requirements.lock; torch==2.13.0 CPU)"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -r requirements.lock
  .venv/bin/python -m pip install -q --no-deps --no-build-isolation -e .
  echo "$want" > "$stamp"
fi
# The Rerun viewer would otherwise try to send usage analytics.
.venv/bin/rerun analytics disable >/dev/null 2>&1 || true
