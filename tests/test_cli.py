"""The command line a person sees: no Gym banner from d3rlpy's ``import gym``, and
progress bars (steps, rate, ETA) only when stdout is a terminal: run in a real
pseudo-terminal they appear, through a pipe (DVC's logs, CI) they do not."""

from __future__ import annotations

import fcntl
import os
import pty
import select
import struct
import subprocess
import sys
import termios
from pathlib import Path

import pytest
import yaml
from _tracked import write_tracked

REPO = Path(__file__).resolve().parents[1]
BANNER = "Gym has been unmaintained"


def _env(tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PIPELINE_PROGRESS"}
    return {**env, "PYTHONPATH": str(REPO), "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}", "TERM": "xterm"}


def _in_pty(cmd: list[str], env: dict[str, str], timeout_s: float = 300) -> tuple[int, str]:
    """Run ``cmd`` with stdout and stderr on a pseudo-terminal; return (exit code, everything it drew)."""
    master, slave = pty.openpty()
    # A real terminal has a size; a fresh pty is 0x0, where tqdm draws an empty bar.
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, close_fds=True)
    os.close(slave)
    chunks = []
    try:
        while True:
            ready, _, _ = select.select([master], [], [], timeout_s)
            if not ready:
                proc.kill()
                raise AssertionError(f"{cmd} produced nothing for {timeout_s} s")
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: the child closed the terminal
                break
            if not data:
                break
            chunks.append(data)
    finally:
        os.close(master)
    return proc.wait(timeout=60), b"".join(chunks).decode(errors="replace")


@pytest.fixture(scope="module")
def stage_inputs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("cli")
    tracked = write_tracked(root / "tracked", n_episodes=6, test_ids=(5,))
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    # d3rlpy: the backend that draws a progress bar (the stacked one has none yet).
    params["train"]["td3plusbc"].update(
        n_steps=60, n_steps_per_epoch=20, checkpoint_every_steps=20, hidden_units=16, n_layers=2, batch_size=32,
    )  # fmt: skip
    params["train"]["execution"].update(backend="d3rlpy", precision="fp32", torch_threads=1)
    params["augment"]["min_cut_frames"] = 2
    params["experiments"] = {
        "soft-2x-a2p5-s0": {"study": "cli", "material": "soft", "ratio": 2, "alpha": 2.5, "seed": 0, "strategy": "intra"}
    }
    params["train_groups"] = {"soft-2": {"material": "soft", "ratio": 2}}
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    return root, tracked


def _commands(root: Path, tracked: Path, tag: str) -> list[list[str]]:
    params = str(root / "params.yaml")
    dataset = root / f"datasets-{tag}" / "soft-2"
    return [
        [sys.executable, "-m", "stages.augment", "--params", params, "--material", "soft", "--ratio", "2", "--tracked", str(tracked), "--out", str(dataset)],
        [sys.executable, "-m", "stages.train", "--params", params, "--group", "soft-2", "--dataset", str(dataset), "--out", str(root / f"models-{tag}" / "soft-2")],
    ]  # fmt: skip


@pytest.mark.slow
def test_stages_in_a_terminal_show_progress_and_no_gym_banner(stage_inputs: tuple[Path, Path], tmp_path: Path) -> None:
    root, tracked = stage_inputs
    augment, train = _commands(root, tracked, "tty")
    for cmd, bar in ((augment, "augment: 100%"), (train, "train soft-2x-a2p5-s0: 100%")):
        code, drawn = _in_pty(cmd, _env(tmp_path))
        assert code == 0, drawn[-3000:]
        assert bar in drawn and "\r" in drawn, drawn[-3000:]
        assert BANNER not in drawn
    assert "step/s" in drawn or "s/step" in drawn  # the train bar shows its rate


@pytest.mark.slow
def test_stages_in_a_pipe_show_no_bar_and_no_gym_banner(stage_inputs: tuple[Path, Path], tmp_path: Path) -> None:
    root, tracked = stage_inputs
    for cmd in _commands(root, tracked, "pipe"):
        proc = subprocess.run(cmd, cwd=REPO, env=_env(tmp_path), capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        out = proc.stdout + proc.stderr
        assert BANNER not in out
        assert "100%|" not in out and "\r" not in out
    assert "60 steps" in proc.stdout  # the stage's own summary line is still printed
    assert (root / "models-pipe" / "soft-2" / "soft-2x-a2p5-s0" / "policy.pt").is_file()  # <out>/<run>/


@pytest.mark.slow
def test_other_warnings_still_show(tmp_path: Path) -> None:
    """Only gym's notice is dropped: a warning raised after importing the pipeline still reaches stderr."""
    code = "import pipeline.train.d3rlpy_backend, warnings; warnings.warn('a different warning')"
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=_env(tmp_path), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "a different warning" in proc.stderr and BANNER not in proc.stderr
