#!/usr/bin/env bash
# `dvc plots show` as a page that draws offline (no CDN): the plots of dvc.yaml's `plots:`.
#
#   bash scripts/plots.sh                          # -> dvc_plots/index.html (git-ignored)
#   bash scripts/plots.sh -o /tmp/plots            # another folder
#   bash scripts/plots.sh reports/plots/aug_sweep.csv   # any `dvc plots show` argument passes through
#   bash scripts/plots.sh diff [REV ...]           # `dvc plots diff` (workspace vs HEAD, or experiments)
#
# Run it in the DVC repo (the repo root, or a `dvc exp` workspace). DVC's own
# page loads Vega from cdn.jsdelivr.net, so it is blank without internet; this
# renders with pipeline/report/vendor/plots.html (`--html-template`) and copies
# the vendored Vega, Vega-Lite and Vega-Embed (pipeline/report/vendor/README.md)
# next to the page. The folder opens from file:// on any machine.
# DVC: $DVC, else the repo's .venv/bin/dvc, else dvc on PATH.
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)
VENDOR=$REPO/pipeline/report/vendor

usage() { sed -n '2,14p' "$0" | sed 's/^# \{0,1\}//'; }

OUT=dvc_plots
CMD=show
if [[ ${1:-} == diff ]]; then
    CMD=diff
    shift
fi
ARGS=()
while [[ $# -gt 0 ]]; do
    case $1 in
        -o | --out)
            [[ $# -ge 2 ]] || { echo "error: $1 needs a folder" >&2; exit 2; }
            OUT=$2
            shift 2
            ;;
        -h | --help) usage; exit 0 ;;
        *) ARGS+=("$1"); shift ;;
    esac
done
DVC=${DVC:-$REPO/.venv/bin/dvc}
[[ -x $DVC ]] || DVC=dvc

"$DVC" plots "$CMD" --html-template "$VENDOR/plots.html" -o "$OUT" "${ARGS[@]}"
mkdir -p "$OUT/vendor"
cp "$VENDOR"/vega.min.js "$VENDOR"/vega-lite.min.js "$VENDOR"/vega-embed.min.js "$VENDOR"/LICENSE.* "$OUT/vendor/"
