"""pipeline.cluster.remotes and the git calls of a sweep: a git remote that starts with ``-``
(``--upload-pack=<command>``, which git runs) is refused in one line, and every git call puts
``--`` before its positionals, so the payload runs nothing even where the check is bypassed
(issue 28, item 3)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.cluster.procs import CommandError
from pipeline.cluster.remotes import DvcRemote, check_not_option, remote_refs, resolve_dvc_remote, resolve_git_remote
from pipeline.cluster.spec import expand_sweep
from pipeline.cluster.task import ExperimentJob, NodeInfo, TransientError, _clone, job_problem, run_experiment
from pipeline.core.config import ConfigError
from tests.tiny_repo import base_env, sweep_repo

REPO = Path(__file__).resolve().parents[1]
PAYLOAD = "--upload-pack=touch PWN_git;x@h:y"  # the issue's: git ls-remote ran `touch PWN_git`
SHA = "ab" * 20


def pwned(*roots: Path) -> list[Path]:
    return [p for root in roots for p in root.rglob("PWN*")]


def test_values_starting_with_a_dash_are_one_line_errors() -> None:
    with pytest.raises(ConfigError) as err:
        resolve_git_remote(Path("/nonexistent"), PAYLOAD)  # refused before any git runs
    assert str(err.value).startswith("--git-remote: '--upload-pack=touch PWN_git;x@h:y' starts with '-'")
    assert "\n" not in str(err.value)
    with pytest.raises(ConfigError, match=r"^--dvc-remote: ' -x' starts with '-'"):
        resolve_dvc_remote(Path("/nonexistent"), " -x")
    with pytest.raises(ConfigError, match=r"^flag: '-{57}\.\.\.' starts"):  # a long value is cut
        check_not_option("-" * 200, "flag")
    assert check_not_option("ssh://h/x-y.git", "flag") == "ssh://h/x-y.git"


def test_a_job_with_an_option_for_a_value_never_reaches_git() -> None:
    (spec,) = expand_sweep([])
    good = ExperimentJob(spec, "s", SHA, "/srv/dlo.git", DvcRemote("/srv/dvc"))
    assert job_problem(good) is None
    bad = {
        "git_url": ExperimentJob(spec, "s", SHA, PAYLOAD, DvcRemote("/srv/dvc")),
        "dvc_url": ExperimentJob(spec, "s", SHA, "/srv/dlo.git", DvcRemote("-x@h:y")),
        "commit": ExperimentJob(spec, "s", "--output=x", "/srv/dlo.git", DvcRemote("/srv/dvc")),
    }
    for what, job in bad.items():
        assert job_problem(job), what


@pytest.fixture
def pushed(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """A committed repository with a bare origin (pushed) and a DVC remote, as a sweep needs."""
    env = base_env()
    repo, _ = sweep_repo(tmp_path, env)
    return repo, env


@pytest.mark.slow
def test_upload_pack_payload_through_the_sweep_cli_runs_nothing(pushed: tuple[Path, dict[str, str]], tmp_path: Path) -> None:
    repo, env = pushed
    env = {**env, "MLFLOW_TRACKING_URI": "http://127.0.0.1:1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "pipeline.tools.sweep", "submit", "--address", "127.0.0.2:1", f"--git-remote={PAYLOAD}"]
    proc = subprocess.run([*cmd, "--repo", str(repo)], cwd=repo, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --git-remote: '--upload-pack=touch PWN_git;x@h:y' starts with '-'"), (
        lines
    )
    assert not pwned(tmp_path, REPO)


@pytest.mark.slow
def test_git_calls_take_the_payload_as_a_url_not_an_option(pushed: tuple[Path, dict[str, str]], tmp_path: Path) -> None:
    """Below the check, `--` makes git read the payload as an (invalid) URL: `ls-remote`, `clone`, and a
    configured remote whose url is the payload."""
    repo, env = pushed
    with pytest.raises(CommandError, match="strange hostname"):
        remote_refs(PAYLOAD, "refs/heads/*", cwd=repo)
    (spec,) = expand_sweep([])
    job = ExperimentJob(spec, "s", SHA, PAYLOAD, DvcRemote(str(tmp_path / "store")))
    workspace, log = tmp_path / "work" / "ws", tmp_path / "work" / "clone.log"
    workspace.parent.mkdir()
    with pytest.raises(TransientError, match="git clone failed"):
        _clone(job, workspace, env, log)  # job_problem bypassed: git itself must not run the command
    assert "strange hostname" in log.read_text()
    result = run_experiment(job, NodeInfo("n", "127.0.0.2"))
    assert result.state == "failed" and "starts with '-'" in (result.error or ""), result
    subprocess.run(["git", "remote", "add", "--", "evil", PAYLOAD], cwd=repo, env=env, check=True, capture_output=True)
    with pytest.raises(ConfigError, match=r"^--git-remote evil \(its url\): '--upload-pack"):
        resolve_git_remote(repo, "evil")
    assert not pwned(tmp_path, REPO)


@pytest.mark.slow
def test_git_remote_script_refuses_option_values(tmp_path: Path) -> None:
    for args in (["init", PAYLOAD], ["init", str(tmp_path / "r.git"), "--name", "--upload-pack=touch PWN_name"]):
        proc = subprocess.run(
            ["bash", str(REPO / "scripts/git_remote.sh"), *args], cwd=tmp_path, capture_output=True, text=True, timeout=60
        )
        assert proc.returncode == 2, proc.stderr
        (line,) = proc.stderr.strip().splitlines()
        assert "starts with '-', which git would read as an option" in line
    assert not pwned(tmp_path, REPO) and not (tmp_path / "r.git").exists()
