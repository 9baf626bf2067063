#!/usr/bin/env bash
# The DVC remote of a sweep: the data store every node pulls inputs from and pushes results to.
#
#   bash scripts/dvc_remote.sh local /nfs/dvc-store             # a folder every node mounts (lab: NFS)
#   bash scripts/dvc_remote.sh s3 s3://dlo/dvc --endpoint https://minio.lab:9000   # S3 or S3-compatible (cloud, MinIO)
#   options: --name cluster (the remote's name), --default (make it the default remote),
#            --project (write .dvc/config, which git tracks, instead of .dvc/config.local)
#
# This is `dvc remote add` (plus `dvc remote modify ... endpointurl` for S3),
# then `dvc push` of what the workspace has, so the nodes find the baseline:
#
#   dvc remote add --local cluster /nfs/dvc-store
#   dvc remote add --local cluster s3://dlo/dvc && dvc remote modify --local cluster endpointurl https://minio.lab:9000
#
# The sweep driver passes the remote's URL and settings (never credentials)
# to every node; S3 credentials come from each node's own environment
# (AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY or ~/.aws). S3 needs DVC's S3
# plugin on every node: pip install dvc-s3 (not in requirements.lock).
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)

usage() { sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; }

KIND=${1:-}; shift || true
URL=${1:-}; shift || true
NAME=cluster
LEVEL=--local
DEFAULT=()
ENDPOINT=""
while (($#)); do
  case "$1" in
    --name) NAME=$2; shift 2 ;;
    --default) DEFAULT=(--default); shift ;;
    --project) LEVEL=--project; shift ;;
    --endpoint) ENDPOINT=$2; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "dvc_remote: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
[[ -n $URL ]] || { usage; exit 2; }

DVC=$REPO/.venv/bin/dvc
[[ -x $DVC ]] || DVC=$(command -v dvc || true)
[[ -n $DVC ]] || { echo "dvc_remote: dvc is not installed; run: bash scripts/setup.sh" >&2; exit 2; }
cd "$REPO"

case "$KIND" in
  local)
    mkdir -p "$URL"
    URL=$(cd "$URL" && pwd)
    "$DVC" remote add "$LEVEL" --force "${DEFAULT[@]}" "$NAME" "$URL"
    ;;
  s3)
    [[ $URL == s3://* ]] || { echo "dvc_remote: an S3 remote's URL starts with s3://, got $URL" >&2; exit 2; }
    "$(dirname "$DVC")/python" -c 'import dvc_s3' 2>/dev/null \
      || { echo "dvc_remote: DVC's S3 plugin is missing: pip install dvc-s3 (on every node)" >&2; exit 2; }
    "$DVC" remote add "$LEVEL" --force "${DEFAULT[@]}" "$NAME" "$URL"
    [[ -n $ENDPOINT ]] && "$DVC" remote modify "$LEVEL" "$NAME" endpointurl "$ENDPOINT"
    ;;
  *) usage; exit 2 ;;
esac
echo "dvc_remote: $NAME -> $URL; pushing the workspace's data"
"$DVC" push --remote "$NAME"
echo "dvc_remote: submit with: python -m pipeline.tools.sweep submit --dvc-remote $NAME ..."
