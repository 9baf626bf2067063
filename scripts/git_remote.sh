#!/usr/bin/env bash
# The git remote of a sweep: a bare repository every node can clone and push experiment refs to.
#
#   bash scripts/git_remote.sh init /nfs/dlo.git                 # create it (once), add it as remote `cluster`, push HEAD
#   bash scripts/git_remote.sh init /nfs/dlo.git --name lab
#   bash scripts/git_remote.sh serve /srv/git --port 9418        # git daemon on 127.0.0.1: git://127.0.0.1:9418/<repo>.git
#   bash scripts/git_remote.sh serve /srv/git --host 0.0.0.0     # ... for the other nodes (no authentication!)
#
# Any bare repository the nodes reach works: a path on a shared file system
# (NFS), ssh://host/path/dlo.git (the usual choice between machines), or an
# existing forge. `serve` runs `git daemon` with pushes enabled and no
# authentication at all: for a trusted lab network only; prefer ssh.
# `init` is safe to run again: an existing repository is kept.
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)

usage() { sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'; }

CMD=${1:-}; shift || true
TARGET=${1:-}; shift || true
NAME=cluster
HOST=127.0.0.1
PORT=9418
while (($#)); do
  case "$1" in
    --name) NAME=$2; shift 2 ;;
    --host) HOST=$2; shift 2 ;;
    --port) PORT=$2; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "git_remote: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
[[ -n $TARGET ]] || { usage; exit 2; }
# A value starting with `-` would be a git option (--upload-pack=<command> runs it); every git call
# below also has `--` before its positionals.
for value in "$TARGET" "$NAME" "$HOST"; do
  [[ $value != -* ]] || { echo "git_remote: '$value' starts with '-', which git would read as an option" >&2; exit 2; }
done

case "$CMD" in
  init)
    if [[ ! -d $TARGET ]]; then
      git init -q --bare -- "$TARGET"
      echo "git_remote: created bare repository $TARGET"
    fi
    TARGET=$(cd "$TARGET" && pwd)
    if git -C "$REPO" remote get-url -- "$NAME" >/dev/null 2>&1; then
      echo "git_remote: remote $NAME is $(git -C "$REPO" remote get-url -- "$NAME")"
    else
      git -C "$REPO" remote add -- "$NAME" "$TARGET"
      echo "git_remote: added remote $NAME -> $TARGET"
    fi
    git -C "$REPO" push -q -- "$NAME" HEAD
    echo "git_remote: pushed HEAD; submit with: python -m pipeline.tools.sweep submit --git-remote $NAME ..."
    ;;
  serve)
    mkdir -p "$TARGET"
    TARGET=$(cd "$TARGET" && pwd)
    echo "git_remote: serving $TARGET/*.git at git://$HOST:$PORT/ (pushes enabled, no authentication)" >&2
    exec git daemon --reuseaddr --export-all --enable=receive-pack --base-path="$TARGET" --listen="$HOST" --port="$PORT" -- "$TARGET"
    ;;
  *) usage; exit 2 ;;
esac
