"""Every stage turns an input or environment problem into ONE line naming the key or
path (exit 2), never a traceback; ``--debug`` shows the traceback instead. Built
from real broken inputs: params that slip past a loose check, an output path
under a file, a read-only output folder, a model folder without its config."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from _tracked import write_tracked

from pipeline.edges.cli import run_stage

REPO = Path(__file__).resolve().parents[1]


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip() and "Warning" not in line and "warn(" not in line]
    assert "Traceback" not in err, err
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1, err
    return errors[0]


@pytest.fixture(scope="module")
def tracked(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tracked(tmp_path_factory.mktemp("tracked") / "tracked", n_episodes=4, test_ids=(3,))


@pytest.mark.slow
def test_output_under_a_file_is_one_line_naming_the_path(
    tmp_path: Path,
    tracked: Path,
    write_params: Callable[..., Path],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from stages import augment

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    params = write_params(tmp_path)
    blocker = tmp_path / "datasets"
    blocker.write_text("a file where the datasets folder should be")
    argv = [
        "--params",
        str(params),
        "--material",
        "soft",
        "--ratio",
        "1",
        "--tracked",
        str(tracked),
        "--out",
        str(blocker / "soft-1"),
    ]
    assert run_stage(augment.main, argv) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert str(blocker) in line
    assert blocker.read_text().startswith("a file")  # nothing lost


@pytest.mark.slow
def test_read_only_output_folder_is_one_line_naming_the_path(
    tmp_path: Path, tracked: Path, write_params: Callable[..., Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A real read-only mount (as root, chmod does not stop writes): a read-only bind of a tmp folder."""
    ro = tmp_path / "ro"
    ro.mkdir()
    mounted = subprocess.run(["mount", "--bind", "-o", "ro", str(ro), str(ro)], capture_output=True, text=True)
    if mounted.returncode != 0:
        remount = subprocess.run(["mount", "-o", "remount,bind,ro", str(ro)], capture_output=True, text=True)
        if remount.returncode != 0:
            pytest.skip(f"cannot make a read-only mount here: {mounted.stderr.strip()}")
    try:
        subprocess.run(["mount", "-o", "remount,bind,ro", str(ro)], capture_output=True)
        probe = ro / "probe"
        with pytest.raises(OSError):
            probe.write_text("x")
        params = write_params(tmp_path)
        env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO), "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}"}
        cmd = [sys.executable, "-m", "stages.augment", "--params", str(params), "--material", "soft", "--ratio", "1"]
        cmd += ["--tracked", str(tracked), "--out", str(ro / "soft-1")]
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 2, proc.stderr
        line = _one_error_line(proc.stderr)
        assert str(ro) in line and "Read-only file system" in line
        debug = subprocess.run([*cmd, "--debug"], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
        assert debug.returncode == 1 and "Traceback" in debug.stderr and "Read-only file system" in debug.stderr
    finally:
        subprocess.run(["umount", str(ro)], capture_output=True)


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"tracker.n_points": 17}, "tracker.n_points"),  # used to pass, then ArrowTypeError mid-stage
        ({"tracker.hsv": {"elastic": {"hue": [15, 40]}}}, "tracker.hsv.soft"),  # used to say tracking.hsv
        ({"track": None}, "track: section is null"),
        ({"track": [1, 2]}, "track: expected a mapping"),
    ],
)
def test_track_params_fail_before_any_work_naming_the_key(
    tmp_path: Path, write_params: Callable[..., Path], capsys: pytest.CaptureFixture[str], overrides: dict, key: str
) -> None:
    from stages import track

    params = write_params(tmp_path, overrides)
    out = tmp_path / "tracked"
    argv = ["--params", str(params), "--material", "soft", "--episodes", str(tmp_path / "episodes"), "--out", str(out)]
    assert run_stage(track.main, [*argv, "--metrics", str(tmp_path / "m.json")]) == 2
    assert key in _one_error_line(capsys.readouterr().err)
    assert not out.exists()


def test_duplicate_params_key_is_refused_by_a_stage(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from stages import track

    params = tmp_path / "params.yaml"
    params.write_text((REPO / "params.yaml").read_text() + "\ntrack:\n  workers: 1\n")
    argv = ["--params", str(params), "--material", "soft", "--episodes", str(tmp_path), "--out", str(tmp_path / "o")]
    assert run_stage(track.main, [*argv, "--metrics", str(tmp_path / "m.json")]) == 2
    assert "track: duplicate key" in _one_error_line(capsys.readouterr().err)


def test_model_without_config_json_names_the_file(tmp_path: Path, tracked: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from stages import evaluate_sim

    model = tmp_path / "models" / "nameless"
    model.mkdir(parents=True)
    argv = ["--params", str(REPO / "params.yaml"), "--run", "nameless", "--model", str(model), "--tracked", str(tracked)]
    argv += ["--out", str(tmp_path / "out.json"), "--log-dir", str(tmp_path / "logs")]
    assert run_stage(evaluate_sim.main, argv) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert f"{model / 'config.json'}: not found" in line and "--material" in line


@pytest.mark.parametrize("study", ["..", "../escape", "a/b", "."])
def test_study_names_that_would_escape_are_refused_naming_the_flag(
    tmp_path: Path, tracked: Path, write_params: Callable[..., Path], capsys: pytest.CaptureFixture[str], study: str
) -> None:
    """An MLflow study named ``..`` used to put artifacts in the repository root."""
    from stages import augment

    params = write_params(tmp_path)
    argv = ["--params", str(params), "--material", "soft", "--ratio", "1", "--tracked", str(tracked)]
    assert run_stage(augment.main, [*argv, "--out", str(tmp_path / "soft-1"), "--study", study]) == 2
    assert "--study: must be a plain name" in _one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "soft-1").exists()


def test_sigterm_inside_a_ctypes_call_is_an_interrupt_not_an_error(capsys: pytest.CaptureFixture[str]) -> None:
    """SIGTERM handled while ctypes converts an argument (MuJoCo's and OpenGL's
    bindings) reaches the stage as ``ctypes.ArgumentError``; a stage that wraps
    it in its own error (collect's "session 0, episode 1: ...") still exits 130."""
    import ctypes
    import os
    import signal

    from pipeline.core.errors import DataError

    class Arg:
        @classmethod
        def from_param(cls, obj: object) -> ctypes.c_int:
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(100):  # the handler runs at the next bytecode boundary
                pass
            return ctypes.c_int(1)

    c_abs = ctypes.CDLL(None).abs
    c_abs.argtypes = [Arg]

    def wrapped(argv: object) -> None:
        try:
            c_abs(3)
        except Exception as exc:  # the stage's own wrapping of a failed episode
            raise DataError(f"episode 1: {type(exc).__name__}: {exc}") from exc

    def raw(argv: object) -> None:
        c_abs(3)

    previous = signal.getsignal(signal.SIGTERM)
    try:
        for main in (wrapped, raw):
            assert run_stage(main, []) == 130
            err = capsys.readouterr().err
            assert "interrupted" in err and "error:" not in err, err

        # The flag is per run: a later plain error is an error again.
        def fails(argv: object) -> None:
            raise DataError("bad input")

        assert run_stage(fails, []) == 2
        assert "error: bad input" in capsys.readouterr().err
    finally:
        signal.signal(signal.SIGTERM, previous)
