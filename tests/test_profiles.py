"""Every shipped profile merges into a params.yaml that all stage loaders accept."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml
from conftest import SECTIONS

from pipeline.collect.collection import check_against_sim
from pipeline.core.config import ConfigError, Params, load_section
from pipeline.tools.preset import apply_profile
from pipeline.train.groups import group_runs, load_groups
from pipeline.train.runs import load_experiments

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("profile", [None, "tiny", "paper"])
def test_profile_loads(tmp_path: Path, profile: str | None) -> None:
    params = tmp_path / "params.yaml"
    shutil.copy(REPO / "params.yaml", params)
    if profile is not None:
        merged = apply_profile(profile, params, REPO / "profiles")
        override = yaml.safe_load((REPO / "profiles" / f"{profile}.yaml").read_text())
        # Run lists are replaced whole, other sections merged key by key.
        assert merged["experiments"] == override["experiments"]
    cfgs = {name: load_section(cls, name, params) for name, cls in SECTIONS.items()}
    check_against_sim(cfgs["collect"], cfgs["sim"], cfgs["rig"], cfgs["logs"])
    data = yaml.safe_load(params.read_text())
    loaded = Params.read(params)
    runs = load_experiments(data["experiments"], loaded.materials())
    for run, spec in runs.items():
        assert spec.material in data["materials"] and spec.ratio in data["ratios"], run
    # Every run trains in a listed group, whose dataset the augment matrix builds.
    groups = load_groups(loaded)
    members = {}
    for name, group in groups.items():
        assert group.material in data["materials"] and group.ratio in data["ratios"], name
        fixed, select = group_runs(loaded, name)
        members.update({r.run: name for r in (*fixed, *select)})
    assert set(members) == set(runs)
    for run, where in data["robot_runs"].items():
        assert (runs[run].material, runs[run].ratio) == (where["material"], where["ratio"]), run
    # Table I's RL per material comes from a group of that material that selects alpha.
    for material, name in data["report"]["rl_groups"].items():
        assert groups[name].material == material, name
        assert group_runs(loaded, name)[1], f"{name}: no alpha: select run"


def test_unknown_profile_names_the_known_ones(tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    shutil.copy(REPO / "params.yaml", params)
    with pytest.raises(ConfigError, match="unknown profile 'huge'.*paper, tiny"):
        apply_profile("huge", params, REPO / "profiles")
