"""pipeline.core.config: params.yaml loads into the typed sections, and every
unknown key, wrong type or out-of-range value is a ConfigError that names
the dotted key."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import PARAMS_FILE, override_params

from pipeline.collect.collection import CollectConfig
from pipeline.core.config import ConfigError, Params, check_material, flatten, from_mapping, load_section, read_params, to_dict
from pipeline.core.workspace import Workspace
from pipeline.rawlog.contract import LogConfig
from pipeline.rig.robot import RigConfig
from pipeline.rig.sim import SimConfig

SECTIONS: dict[str, type] = {"sim": SimConfig, "rig": RigConfig, "logs": LogConfig, "collect": CollectConfig}


def _load(repo_params: dict[str, Any], section: str, overrides: dict[str, Any]) -> Any:
    data = override_params(repo_params, overrides)
    return from_mapping(SECTIONS[section], data[section], section)


def _error(repo_params: dict[str, Any], section: str, overrides: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as info:
        _load(repo_params, section, overrides)
    return str(info.value)


@pytest.mark.parametrize("section", sorted(SECTIONS))
def test_repo_params_load_and_round_trip(section: str) -> None:
    cfg = load_section(SECTIONS[section], section, PARAMS_FILE)
    # The resolved config (what stages write next to their outputs) loads back to itself.
    assert from_mapping(SECTIONS[section], to_dict(cfg), section) == cfg
    flat = flatten(cfg, section)
    assert flat and all(k.startswith(f"{section}.") for k in flat)


def test_repo_params_values_are_typed(repo_params: dict[str, Any]) -> None:
    """The loader's types, not the tuning: YAML ints become floats, lists become tuples."""
    sim = _load(repo_params, "sim", {})
    assert all(type(m.bend_pa) is float and m.bend_pa > 0 for m in sim.materials.values())
    assert isinstance(sim.camera.position, tuple) and [type(v) for v in sim.camera.position] == [float] * 3
    rig = _load(repo_params, "rig", {})
    for bounds in (rig.workspace.x, rig.workspace.y_left, rig.workspace.y_right, rig.workspace.yaw):
        assert isinstance(bounds, tuple) and [type(v) for v in bounds] == [float, float] and bounds[0] < bounds[1]
    collect = _load(repo_params, "collect", {})
    probs = (collect.p_left, collect.p_right, collect.p_both, collect.p_inversion, collect.p_stretch)
    assert [type(p) for p in probs] == [float] * 5 and math.isclose(sum(probs), 1.0)


@pytest.mark.parametrize(
    ("section", "overrides", "key"),
    [
        ("collect", {"collect.n_episode": 3}, "collect.n_episode"),
        ("sim", {"sim.camera.widht": 640}, "sim.camera.widht"),
        ("sim", {"sim.materials.soft.bendpa": 1.0}, "sim.materials.soft.bendpa"),
        ("rig", {"rig.workspace.z": [0.0, 1.0]}, "rig.workspace.z"),
        ("logs", {"logs.topics.lidar": "/lidar"}, "logs.topics.lidar"),
    ],
)
def test_unknown_key_is_named(repo_params: dict[str, Any], section: str, overrides: dict[str, Any], key: str) -> None:
    message = _error(repo_params, section, overrides)
    assert message.startswith(f"{key}: unknown key")


@pytest.mark.parametrize(
    ("section", "overrides", "key", "why"),
    [
        ("collect", {"collect.n_episodes": 3.5}, "collect.n_episodes", "integer"),
        ("collect", {"collect.seed": True}, "collect.seed", "integer"),
        ("collect", {"collect.seed": "zero"}, "collect.seed", "integer"),
        ("collect", {"collect.progress": "yes"}, "collect.progress", "true/false"),
        ("sim", {"sim.length_m": "long"}, "sim.length_m", "number"),
        ("sim", {"sim.materials.soft.damping": [0.1]}, "sim.materials.soft.damping", "number"),
        ("sim", {"sim.camera": [424, 240]}, "sim.camera", "mapping"),
        ("sim", {"sim.camera.position": [0.45, 0.0]}, "sim.camera.position", "3 items"),
        ("rig", {"rig.workspace.x": [0.3, "far"]}, "rig.workspace.x[1]", "number"),
        ("rig", {"rig.workspace.x": 0.3}, "rig.workspace.x", "list"),
        ("logs", {"logs.topics.color": 5}, "logs.topics.color", "string"),
    ],
)
def test_wrong_type_is_named(repo_params: dict[str, Any], section: str, overrides: dict[str, Any], key: str, why: str) -> None:
    message = _error(repo_params, section, overrides)
    assert message.startswith(f"{key}: ")
    assert why in message


@pytest.mark.parametrize(
    ("section", "overrides", "key"),
    [
        ("collect", {"collect.n_episodes": -1}, "collect.n_episodes"),
        ("collect", {"collect.p_left": 1.5}, "collect.p_left"),
        ("collect", {"collect.sessions": 0}, "collect.sessions"),
        ("collect", {"collect.workers": 0}, "collect.workers"),
        ("collect", {"collect.p_left": 0.5}, "collect.p_left/p_right/p_both/p_inversion/p_stretch"),  # no longer sum to 1
        ("collect", {"collect.min_gripper_distance_m": -0.1}, "collect.min_gripper_distance_m"),
        ("rig", {"rig.max_gripper_distance_m": 0.0}, "rig.max_gripper_distance_m"),
        ("sim", {"sim.timestep_s": 0.5}, "sim.timestep_s"),
        ("sim", {"sim.length_m": float("nan")}, "sim.length_m"),
        ("sim", {"sim.weld_solref_s": 0.005}, "sim.weld_solref_s"),  # below 2 physics steps
        ("sim", {"sim.materials.elastic.rgba": [1.0, 1.0, 2.0, 1.0]}, "sim.materials.elastic.rgba[2]"),
        ("sim", {"sim.camera.width": 8}, "sim.camera.width"),
        ("rig", {"rig.workspace.x": [0.6, 0.3]}, "rig.workspace.x"),
        ("rig", {"rig.workspace.yaw": [0.5, 0.5]}, "rig.workspace.yaw"),
        ("rig", {"rig.control.max_speed_mps": 0.0}, "rig.control.max_speed_mps"),
        ("logs", {"logs.camera_rate_hz": 40.0}, "logs.camera_rate_hz"),  # above logs.rate_hz
        ("logs", {"logs.topics.color": "camera/color"}, "logs.topics.color"),
    ],
)
def test_out_of_range_is_named(repo_params: dict[str, Any], section: str, overrides: dict[str, Any], key: str) -> None:
    assert _error(repo_params, section, overrides).startswith(f"{key}: ")


def test_duplicate_topics_rejected(repo_params: dict[str, Any]) -> None:
    message = _error(repo_params, "logs", {"logs.topics.right_pose": "/yumi/left/pose"})
    assert message.startswith("logs.topics: ") and "distinct" in message


def test_inverted_bounds_message_shows_both_values(repo_params: dict[str, Any]) -> None:
    message = _error(repo_params, "rig", {"rig.workspace.x": [0.6, 0.3]})
    assert "inverted" in message and "0.6" in message and "0.3" in message


def test_int_is_accepted_where_a_float_is_expected(repo_params: dict[str, Any]) -> None:
    sim = _load(repo_params, "sim", {"sim.length_m": 1})
    assert sim.length_m == 1.0 and isinstance(sim.length_m, float)


def test_missing_keys_take_the_dataclass_defaults(repo_params: dict[str, Any]) -> None:
    data = override_params(repo_params, {})
    del data["collect"]["settle_s"]
    cfg = from_mapping(CollectConfig, data["collect"], "collect")
    assert cfg.settle_s == CollectConfig().settle_s


def test_section_must_be_a_mapping() -> None:
    with pytest.raises(ConfigError, match=r"^collect: expected a mapping"):
        from_mapping(CollectConfig, [1, 2], "collect")


def test_file_errors_name_the_file_or_section(tmp_path: Path, repo_params: dict[str, Any]) -> None:
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match="params file not found"):
        read_params(missing)
    bad = tmp_path / "bad.yaml"
    bad.write_text("collect: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        read_params(bad)
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("42\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        read_params(scalar)
    partial = tmp_path / "partial.yaml"
    partial.write_text(yaml.safe_dump({"sim": repo_params["sim"]}))
    with pytest.raises(ConfigError, match=r"^collect: missing section"):
        load_section(CollectConfig, "collect", partial)


def test_unknown_material_is_named(repo_params: dict[str, Any]) -> None:
    materials = Params(repo_params).materials()  # params.yaml's materials: the one list of them
    assert materials == tuple(repo_params["materials"])
    with pytest.raises(ConfigError, match=r"^--material: unknown material 'rubber' \(known: soft, elastic\)"):
        check_material("rubber", materials, "--material")
    assert check_material("elastic", materials) == "elastic"
    for bad, why in (
        ([], "must be a non-empty list"),
        ("soft", "must be a non-empty list"),
        (["soft", "soft"], "names a material twice"),
    ):
        with pytest.raises(ConfigError, match=rf"^materials: {why}"):
            Params({**repo_params, "materials": bad}).materials()
    with pytest.raises(ConfigError, match=r"^materials: missing section"):
        Params({k: v for k, v in repo_params.items() if k != "materials"}).materials()
    sim = _load(repo_params, "sim", {})
    with pytest.raises(
        ConfigError, match=r"^sim\.materials\.rubber: no preset for material 'rubber' in params \(known: soft, elastic\)"
    ):
        sim.material("rubber")


def test_params_reads_once_and_loads_dotted_sections_with_overrides(tmp_path: Path, repo_params: dict[str, Any]) -> None:
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(repo_params))
    params = Params.read(path)
    path.unlink()  # every section below comes from the one read
    assert params.section(Workspace, "rig.workspace") == _load(repo_params, "rig", {}).workspace
    cfg = params.section(CollectConfig, "collect", {"seed": 7, "n_episodes": None})
    assert cfg.seed == 7 and cfg.n_episodes == repo_params["collect"]["n_episodes"]  # None overrides nothing
    with pytest.raises(ConfigError, match=r"^collect\.seed: expected an integer"):
        params.section(CollectConfig, "collect", {"seed": "x"})  # an override is validated like the file
    with pytest.raises(ConfigError, match=r"^rig\.hands: missing section"):
        params.section(Workspace, "rig.hands")
    assert params.section(Workspace, "rig.hands", optional=True) == Workspace()


@pytest.mark.parametrize("section", ["collect", "rig.workspace"])
def test_null_section_is_an_error_even_when_optional(section: str) -> None:
    data: dict[str, Any] = {"collect": None, "rig": {"workspace": None}}
    cls = CollectConfig if section == "collect" else Workspace
    for optional in (False, True):
        with pytest.raises(ConfigError, match=rf"^{re.escape(section)}: section is null"):
            Params(data).section(cls, section, optional=optional)


def test_non_mapping_section_names_the_section() -> None:
    with pytest.raises(ConfigError, match=r"^collect: expected a mapping, got list"):
        Params({"collect": [1, 2]}).section(CollectConfig, "collect")


def test_duplicate_yaml_keys_are_refused_with_both_lines(tmp_path: Path) -> None:
    path = tmp_path / "params.yaml"
    path.write_text("collect:\n  seed: 1\n  n_episodes: 4\n  seed: 2\n")
    with pytest.raises(ConfigError, match=r"params\.yaml: seed: duplicate key \(lines 2 and 4\)"):
        read_params(path)
    path.write_text("collect: {seed: 1}\ncollect: {seed: 2}\n")
    with pytest.raises(ConfigError, match=r"collect: duplicate key \(lines 1 and 2\)"):
        Params.read(path)
