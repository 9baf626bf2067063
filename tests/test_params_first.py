"""train@<group> checks its params before it reads any data (issue 28, the smaller gaps).

A missing dataset together with a bad ``train.*`` value used to report the
missing dataset: the ``train`` section was first read once the dataset was
loaded. Now the bad value is the one line, whatever data is missing; and for
a group with ``alpha: select`` runs (soft-8), a bad ``evaluate.*`` value is
reported before a missing ``--tracked`` folder.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from pipeline.edges.cli import run_stage
from stages import train as train_stage


def _error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    (line,) = [line for line in err.splitlines() if line.startswith("error: ")]
    return line


def _argv(params: Path, tmp_path: Path) -> list[str]:
    missing = tmp_path / "datasets" / "soft-8"
    return ["--params", str(params), "--group", "soft-8", "--dataset", str(missing), "--out", str(tmp_path / "models")]


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"train.td3plusbc.batch_size": 0}, "train.td3plusbc.batch_size: must be >= 1, got 0"),
        (
            {"train.execution.backend": "d3rlpy", "train.execution.precision": "bf16"},
            "train.execution.precision: 'bf16' needs train.execution.backend 'stacked'",
        ),
        ({"rig.workspace": [1, 2]}, "rig.workspace"),
        ({"evaluate.hold_s": 0}, "evaluate.hold_s"),  # the select runs' evaluation params, before --tracked
    ],
)
def test_a_bad_param_is_reported_before_a_missing_dataset(
    tmp_path: Path, write_params: Callable[..., Path], capsys: pytest.CaptureFixture[str], overrides: dict, key: str
) -> None:
    assert run_stage(train_stage.main, _argv(write_params(tmp_path, overrides), tmp_path)) == 2
    line = _error(capsys)
    assert key in line and "dataset" not in line and "--tracked" not in line
    assert not (tmp_path / "models").exists()


def test_with_good_params_the_missing_data_is_the_error(
    tmp_path: Path, write_params: Callable[..., Path], capsys: pytest.CaptureFixture[str]
) -> None:
    argv = _argv(write_params(tmp_path), tmp_path)
    assert run_stage(train_stage.main, argv) == 2
    assert "--tracked" in _error(capsys)  # soft-8 selects its alpha on the tracked folder's goals
    tracked = tmp_path / "tracked"
    (tracked / "meta").mkdir(parents=True)
    (tracked / "meta" / "info.json").write_text("{}")
    assert run_stage(train_stage.main, [*argv, "--tracked", str(tracked)]) == 2
    assert _error(capsys) == f"error: {tmp_path / 'datasets' / 'soft-8' / 'dataset.npz'}: missing dataset file"
