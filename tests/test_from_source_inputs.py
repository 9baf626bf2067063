"""The from_source protocol's inputs, broken for real: a raw folder without collect.json, a bad
collect.json, a missing recorded start. Each is one error naming the file; nothing is written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.core.config import ConfigError
from pipeline.evaluation.config import EvaluateConfig, EvaluationError
from pipeline.evaluation.protocol import load_goal_pool, make_from_source_sequences, source_start
from tests.evalfixtures import write_goal_folder


def _raw(tmp_path: Path, manifest: object) -> Path:
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "collect.json").write_text(manifest if isinstance(manifest, str) else json.dumps(manifest))
    return raw


def test_a_session_start_is_the_rig_start_and_a_later_episode_its_recorded_state(tmp_path: Path) -> None:
    raw = _raw(tmp_path, {"sessions": [{"session": 0, "first_episode": 0, "last_episode": 9}]})
    (raw / "episode_000004.state.npz").write_bytes(b"")
    assert source_start(raw, 0) is None
    assert source_start(raw, 5) == raw / "episode_000004.state.npz"
    before = sorted(p.name for p in raw.iterdir())
    with pytest.raises(EvaluationError, match=r"episode_000006\.state\.npz: the recorded start of episode 7"):
        source_start(raw, 7)
    assert sorted(p.name for p in raw.iterdir()) == before


@pytest.mark.parametrize("manifest", ["{not json", {"episodes": []}, {"sessions": [{"first": 0}]}])
def test_a_bad_collect_json_is_named(tmp_path: Path, manifest: object) -> None:
    raw = _raw(tmp_path, manifest)
    with pytest.raises(EvaluationError, match=r"collect\.json: no usable sessions list for the from_source protocol"):
        source_start(raw, 3)


def test_no_raw_folder_or_no_collect_json_is_one_error(tmp_path: Path) -> None:
    pool = load_goal_pool(write_goal_folder(tmp_path / "t"), 0.01)
    with pytest.raises(ConfigError, match="needs the raw folder"):
        make_from_source_sequences(pool, EvaluateConfig(), 2, None)
    (tmp_path / "empty").mkdir()
    with pytest.raises(EvaluationError, match=r"empty/collect\.json: no usable sessions list"):
        make_from_source_sequences(pool, EvaluateConfig(), 2, tmp_path / "empty")
