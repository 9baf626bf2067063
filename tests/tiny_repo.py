"""The tiny-profile baseline that the end-to-end and cluster tests share.

One `dvc repro` of ``profiles/tiny.yaml`` on a copy of the working tree
(``git ls-files -co``), committed with its dvc.lock, per test session
(:func:`build_tiny_baseline`, the ``tiny_baseline`` fixture of conftest.py).
Each test module works on its own copy (:func:`copy_repo`: the git history,
the DVC cache and the workspace), so no module sees another's edits.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent


@dataclass(frozen=True)
class TinyBaseline:
    root: Path  # the reproduced, committed repository (do not modify: copy it)
    output: str  # stdout + stderr of its `dvc repro`


def base_env(**extra: str) -> dict[str, str]:
    """This venv first on PATH, offscreen MuJoCo, a git identity."""
    return {
        **os.environ,
        "PATH": f"{VENV_BIN}:{os.environ.get('PATH', '/usr/bin:/bin')}",
        "MUJOCO_GL": "osmesa",
        "GIT_AUTHOR_NAME": "t",
        "GIT_AUTHOR_EMAIL": "t@t",
        "GIT_COMMITTER_NAME": "t",
        "GIT_COMMITTER_EMAIL": "t@t",
        **extra,
    }


def run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: int = 900) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc


def sweep_repo(tmp_path: Path, env: dict[str, str], push: bool = True) -> tuple[Path, Path]:
    """A committed git + DVC repository ``tmp_path/repo`` with a bare origin ``tmp_path/remote.git``
    (pushed unless ``push`` is false) and a default DVC remote ``../store``: what a sweep needs."""
    repo, bare = tmp_path / "repo", tmp_path / "remote.git"
    dvc = str(VENV_BIN / "dvc")
    steps = [
        (["git", "init", "-q", "-b", "main", str(repo)], tmp_path),
        (["git", "init", "-q", "--bare", str(bare)], tmp_path),
        ([dvc, "init", "-q"], repo),
        ([dvc, "remote", "add", "-d", "store", "../store"], repo),
        (["git", "remote", "add", "origin", str(bare)], repo),
        (["git", "commit", "-qm", "init"], repo),
    ]
    if push:
        steps.append((["git", "push", "-q", "origin", "main"], repo))
    for cmd, cwd in steps:
        subprocess.run(cmd, cwd=cwd, env=env, check=True, capture_output=True)
    return repo, bare


def copy_worktree(root: Path) -> None:
    """The files git would see here (tracked and untracked, not ignored), into ``root``."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.split()
    for rel in files:
        src = REPO / rel
        if src.is_file():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, root / rel)


def build_tiny_baseline(root: Path) -> TinyBaseline:
    """Copy, apply the tiny profile, commit, `dvc repro`, commit the results (branch ``main``)."""
    env = base_env(MLFLOW_TRACKING_URI=f"sqlite:///{root.parent}/baseline-mlflow.db")
    copy_worktree(root)
    run(["git", "init", "-q", "-b", "main"], root, env)
    run([sys.executable, "-m", "pipeline.tools.preset", "tiny", "--in-place"], root, env)  # a throwaway copy
    run(["git", "add", "-A"], root, env)
    run(["git", "commit", "-qm", "tiny"], root, env)
    proc = run([str(VENV_BIN / "dvc"), "repro"], root, env, timeout=1200)
    run(["git", "add", "-A"], root, env)
    run(["git", "commit", "-qm", "tiny baseline"], root, env)
    return TinyBaseline(root, proc.stdout + proc.stderr)


def shared_baseline(shared: Path) -> TinyBaseline:
    """The baseline in ``shared``: built there under a lock by the first caller (process or
    thread), read by the others; a folder left by a failed build is rebuilt."""
    from filelock import FileLock

    shared.mkdir(parents=True, exist_ok=True)
    done = shared / "output.txt"
    with FileLock(f"{shared}.lock"):
        if not done.exists():
            if (shared / "repo").exists():
                shutil.rmtree(shared / "repo")
            done.write_text(build_tiny_baseline(shared / "repo").output)
    return TinyBaseline(shared / "repo", done.read_text())


def copy_repo(src: Path, dest: Path) -> Path:
    """A working copy of a baseline: its git history, DVC cache and workspace."""
    shutil.copytree(src, dest, symlinks=True)
    return dest


if __name__ == "__main__":  # the test session's background build (tests/conftest.py)
    shared_baseline(Path(sys.argv[1]))
