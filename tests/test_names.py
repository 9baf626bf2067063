"""One name rule before DVC sees a name, and ``-S`` files inside the repo (issue 28, items 3b and 3c).

The real broken inputs: a material ``x;touch PWN;#`` (DVC's shell ran ``touch``), a run named
``../../x`` (DVC deleted that folder outside the repo before the stage refused it), and
``sweep -S '/abs/OUTSIDE.yaml:a=5'`` (DVC rewrote a file outside the repo). The pre-``dvc repro``
check (:mod:`pipeline.tools.check_params`) refuses the names, scripts/repro.sh and the sweep run
it first, and dvc.yaml quotes every interpolation as a second guard.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import PARAMS_FILE, override_params
from test_params_limits import one_error_line

from pipeline.cluster.spec import expand_sweep
from pipeline.core.config import ConfigError, Params, check_name
from pipeline.core.names import MAX_NAME_CHARS, is_plain_name
from pipeline.edges.cli import run_stage
from pipeline.tools import check_params
from pipeline.tools.sweep import check_sweep_params
from tests.tiny_repo import base_env

REPO = Path(__file__).resolve().parents[1]
PAYLOAD = "x;touch PWN;#"
RUN = {"study": "aug_sweep", "material": "soft", "ratio": 8, "alpha": 2.5, "seed": 0, "strategy": "intra"}


def _params(tmp_path: Path, change: Any) -> Path:
    data = yaml.safe_load(PARAMS_FILE.read_text())
    change(data)
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _refused(path: Path, capsys: pytest.CaptureFixture[str]) -> str:
    assert run_stage(check_params.main, ["--params", str(path)]) == 2
    return one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("name", ["soft", "elastic", "soft-8x-a2p5-s0", "soft-8", "_x", "A1", "a" * MAX_NAME_CHARS])
def test_plain_names_pass(name: str) -> None:
    assert is_plain_name(name) and check_name(name, "k") == name


@pytest.mark.parametrize(
    "name",
    [
        PAYLOAD,
        "../../x",
        "..",
        ".",
        "a/b",
        "a.b",
        "-rf",
        "",
        "a b",
        "$(id)",
        "`id`",
        "a'b",
        "é",
        "a" * (MAX_NAME_CHARS + 1),
        8,
        None,
    ],
)
def test_other_names_are_refused(name: Any) -> None:
    assert not is_plain_name(name)
    with pytest.raises(ConfigError, match=r"^key: must be a plain name \(1-80 characters of \[A-Za-z0-9_-\]"):
        check_name(name, "key")


def test_a_material_that_is_a_shell_command_is_refused_before_dvc(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _params(tmp_path, lambda d: d["materials"].append(PAYLOAD))
    assert _refused(path, capsys) == (
        f"error: materials[2]: must be a plain name (1-80 characters of [A-Za-z0-9_-], not starting with '-'), got {PAYLOAD!r}"
    )
    with pytest.raises(ConfigError, match=r"^materials\[2\]: must be a plain name"):
        Params.read(path).materials()  # every stage's list of materials too
    assert not (tmp_path / "PWN").exists() and not Path("PWN").exists()


@pytest.mark.parametrize(
    ("change", "key"),
    [
        (lambda d: d["experiments"].update({"../../x": RUN}), "experiments key"),
        (lambda d: d["experiments"]["soft-1x-a2p5-s0"].update(study="../../x"), "experiments.soft-1x-a2p5-s0.study"),
        (lambda d: d["train_groups"].update({"../../x": {"material": "soft", "ratio": 8}}), "train_groups key"),
        (lambda d: d["robot_runs"].update({"../../x": {"material": "soft", "ratio": 8}}), "robot_runs key"),
        (lambda d: d["train_groups"]["soft-1"].update(material=PAYLOAD), "train_groups.soft-1.material"),
        (lambda d: d["robot_runs"]["soft-8x-sel-s1"].update(ratio="8;id"), "robot_runs.soft-8x-sel-s1.ratio"),
    ],
)
def test_a_name_that_leaves_its_folder_is_refused_before_dvc(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], change: Any, key: str
) -> None:
    """A run named ``../../../../rel_t/victim`` made DVC delete that folder before the stage ran."""
    line = _refused(_params(tmp_path, change), capsys)
    assert line.startswith(f"error: {key}: "), line


def test_repro_sh_checks_params_before_dvc_repro() -> None:
    script = (REPO / "scripts" / "repro.sh").read_text().splitlines()
    check = next(i for i, line in enumerate(script) if "pipeline.tools.check_params" in line)
    repro = next(i for i, line in enumerate(script) if line.startswith("dvc repro"))
    assert check < repro


# --------------------------------------------------------------------------- dvc.yaml quoting


def _commands(text: str) -> list[str]:
    return [stage.get("do", stage)["cmd"] for stage in yaml.safe_load(text)["stages"].values()]


def test_every_interpolation_in_a_command_is_quoted() -> None:
    """Each shell word with a ``${…}`` is one single-quoted word, so a name cannot split it."""
    commands = _commands((REPO / "dvc.yaml").read_text())
    assert sum(cmd.count("${") for cmd in commands) > 40
    for cmd in commands:
        for word in cmd.split():
            if "${" in word:
                assert re.fullmatch(r"'[^']*'", word), f"unquoted interpolation {word!r} in {cmd!r}"


@pytest.mark.slow
def test_dvc_s_rendered_command_does_not_run_a_name(tmp_path: Path) -> None:
    """Past the check (a params.yaml edited after it), DVC's own rendering of ``collect@<payload>``,
    run by a shell as DVC runs it, passes the payload as one argument and runs nothing else."""
    from dvc.repo import Repo

    repo = tmp_path / "repo"
    repo.mkdir()
    shutil.copy(REPO / "dvc.yaml", repo / "dvc.yaml")
    data = override_params(yaml.safe_load(PARAMS_FILE.read_text()), {"materials": ["soft", PAYLOAD]})
    (repo / "params.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    Repo.init(str(repo), no_scm=True)
    stages = {s.name: s for s in Repo(str(repo)).index.stages}
    cmd = stages[f"collect@{PAYLOAD}"].cmd
    assert f"--material '{PAYLOAD}'" in cmd
    stub = tmp_path / "bin"
    stub.mkdir()
    (stub / "python").write_text('#!/bin/sh\nprintf "%s\\n" "$@" > "$ARGS_OUT"\n')
    (stub / "python").chmod(0o755)
    env = {**os.environ, "PATH": f"{stub}{os.pathsep}{os.environ['PATH']}", "ARGS_OUT": str(tmp_path / "args")}
    subprocess.run(["sh", "-c", cmd], cwd=repo, env=env, check=True)
    assert not (repo / "PWN").exists()
    assert (tmp_path / "args").read_text().splitlines() == shlex.split(cmd)[1:]
    # The same command unquoted (dvc.yaml before the quotes) runs the payload: the test can fail.
    subprocess.run(["sh", "-c", cmd.replace("'", "")], cwd=repo, env=env, check=False)
    assert (repo / "PWN").exists()


# --------------------------------------------------------------------------- sweep: -S files and names


@pytest.mark.parametrize(
    ("override", "why"),
    [
        ("/abs/OUTSIDE.yaml:a=5", "a params file must be a path inside the repository"),
        ("~/OUTSIDE.yaml:a=5", "a params file must be a path inside the repository"),
        ("../OUTSIDE.yaml:a=5", r"must not leave the repository \('\.\.'\)"),
        ("profiles/../../OUTSIDE.yaml:a=5", r"must not leave the repository \('\.\.'\)"),
    ],
)
def test_minus_s_files_outside_the_repo_are_refused(tmp_path: Path, override: str, why: str) -> None:
    with pytest.raises(ConfigError, match=rf"^-S {re.escape(override)}: .*{why}"):
        expand_sweep([override], root=tmp_path)


def test_minus_s_file_that_links_out_of_the_repo_is_refused(tmp_path: Path) -> None:
    repo, outside = tmp_path / "repo", tmp_path / "OUTSIDE.yaml"
    repo.mkdir()
    outside.write_text("a: 1\n")
    (repo / "evil.yaml").symlink_to(outside)
    (repo / "ok.yaml").write_text("a: 1\n")
    (repo / "alias.yaml").symlink_to("ok.yaml")
    with pytest.raises(ConfigError, match=r"^-S evil\.yaml:a=5: 'evil\.yaml' is a link out of the repository$"):
        expand_sweep(["evil.yaml:a=5"], root=repo)
    assert [s.overrides for s in expand_sweep(["ok.yaml:a=5", "alias.yaml:a=6"], root=repo)] == [
        ("ok.yaml:a=5", "alias.yaml:a=6")
    ]
    assert outside.read_text() == "a: 1\n"


@pytest.mark.parametrize(
    ("override", "key"),
    [
        (f"materials=[soft,elastic,'{PAYLOAD}']", "materials[2]"),
        (
            "++experiments.soft-8x-zzz-s0={study: '../../x', material: soft, ratio: 8, alpha: 1.0, seed: 0}",
            "experiments.soft-8x-zzz-s0.study",
        ),
        ("collect.n_episodes=1000000000000", "collect.n_episodes"),
    ],
)
def test_the_sweep_checks_each_experiment_s_params(override: str, key: str) -> None:
    """The working tree's params.yaml with the experiment's -S applied (DVC's apply_overrides), checked whole."""
    specs = expand_sweep([override], root=REPO)
    with pytest.raises(ConfigError, match=rf"^experiment {re.escape(specs[0].name)}: {re.escape(key)}: "):
        check_sweep_params(specs, REPO)


def test_a_plain_sweep_passes_the_check() -> None:
    specs = expand_sweep(["experiments.soft-8x-a0p3-s0.alpha=0.03,1.0"], root=REPO)
    check_sweep_params(specs, REPO)
    assert len(specs) == 2


def test_the_sweep_checks_the_commit_s_params(tmp_path: Path) -> None:
    """On submit the base is the commit's params.yaml (what every node clones), not the working tree's."""
    env = base_env()
    repo = tmp_path / "repo"
    repo.mkdir()
    data = yaml.safe_load(PARAMS_FILE.read_text())
    data["materials"].append(PAYLOAD)
    (repo / "params.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    for cmd in (["init", "-q"], ["add", "params.yaml"], ["commit", "-q", "-m", "bad"]):
        subprocess.run(["git", "-C", str(repo), *cmd], env=env, check=True)
    commit = subprocess.run(
        ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    shutil.copy(PARAMS_FILE, repo / "params.yaml")  # a clean working tree does not hide the commit's name
    specs = expand_sweep(["collect.seed=1"], root=repo)
    check_sweep_params(specs, repo)
    with pytest.raises(ConfigError, match=r"^experiment seed1: materials\[2\]: must be a plain name"):
        check_sweep_params(specs, repo, commit)
    with pytest.raises(ConfigError, match=r"^0{12}:params\.yaml: cannot read it"):
        check_sweep_params(specs, repo, "0" * 40)
