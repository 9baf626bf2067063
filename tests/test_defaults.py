"""Each value has one home: a config dataclass's default *is* the value, params.yaml
states every value, and this test keeps the two equal, field for field, nested
sections and per-material tables included (docs/dataflow.md, "Where a default
lives"). A params key with no field is the loader's error already
(tests/test_config.py); here a field that params.yaml leaves out is one too.

The section -> dataclass list is checked both ways: it covers every top-level
key of params.yaml, and it agrees with every ``section(Cls, "name")`` /
``load_section(Cls, "name")`` call in pipeline/ and stages/.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest
from conftest import PARAMS_FILE, SECTIONS

from pipeline.core.config import Params, read_params, to_dict
from pipeline.ingest.config import IngestConfig

REPO = Path(__file__).resolve().parents[1]

# Top-level keys that are not one typed section with defaults: the material and ratio lists
# (dvc.yaml's matrix) and the run tables, whose entries differ from each other by design.
NOT_SECTIONS = frozenset({"materials", "ratios", "experiments", "train_groups", "robot_runs"})

_NO_DEFAULT = object()


def _field_default(field: dataclasses.Field[Any]) -> Any:
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return _NO_DEFAULT  # a required field: params.yaml is its only home


def _mismatches(value: Any, default: Any, raw: Any, key: str) -> list[str]:
    """Where the loaded ``value`` (from ``raw``, the YAML) leaves a value unstated or differs from ``default``.

    ``default`` is a dataclass instance, a ``{field: default}`` mapping (a top-level section,
    whose own defaults are per field), or ``_NO_DEFAULT``."""
    if dataclasses.is_dataclass(value):
        out = []
        for field in dataclasses.fields(value):
            sub = f"{key}.{field.name}"
            if not isinstance(raw, Mapping) or field.name not in raw:
                out.append(f"{sub}: not stated in params.yaml (it states every value)")
                continue
            if default is _NO_DEFAULT:
                sub_default = _NO_DEFAULT
            elif isinstance(default, Mapping):
                sub_default = default[field.name]
            else:
                sub_default = getattr(default, field.name)
            out += _mismatches(getattr(value, field.name), sub_default, raw[field.name], sub)
        return out
    if isinstance(value, dict) and value and all(dataclasses.is_dataclass(v) for v in value.values()):
        # A table of sections (sim.materials, tracker.hsv): the same keys, each entry field for field.
        out = []
        if default is not _NO_DEFAULT and set(value) != set(default):
            out.append(f"{key}: params.yaml has {sorted(value)}, the default {sorted(default)}")
        for name, entry in value.items():
            entry_default = default.get(name, _NO_DEFAULT) if default is not _NO_DEFAULT else _NO_DEFAULT
            out += _mismatches(entry, entry_default, raw[name], f"{key}.{name}")
        return out
    if default is not _NO_DEFAULT and to_dict(value) != to_dict(default):
        return [f"{key}: params.yaml {to_dict(value)!r}, dataclass default {to_dict(default)!r}"]
    return []


def test_every_params_section_is_listed() -> None:
    keys = set(read_params(PARAMS_FILE))
    assert keys == set(SECTIONS) | NOT_SECTIONS, "a params.yaml section without its dataclass here (or a stale entry)"


@pytest.mark.parametrize("section", sorted(SECTIONS))
def test_params_states_every_value_and_equals_the_dataclass_default(section: str) -> None:
    cls = SECTIONS[section]
    params = Params.read(PARAMS_FILE)
    loaded = params.section(cls, section)
    defaults = {f.name: _field_default(f) for f in dataclasses.fields(cls)}
    assert _mismatches(loaded, defaults, params.raw(section), section) == []


def test_the_check_finds_a_changed_default_and_an_unstated_value() -> None:
    params = Params.read(PARAMS_FILE)
    raw = {**params.raw("ingest"), "n_test_episodes": 41}
    del raw["fps"]
    loaded = Params({"ingest": raw}).section(IngestConfig, "ingest")
    defaults = {f.name: _field_default(f) for f in dataclasses.fields(IngestConfig)}
    assert _mismatches(loaded, defaults, raw, "ingest") == [
        "ingest.fps: not stated in params.yaml (it states every value)",
        "ingest.n_test_episodes: params.yaml 41, dataclass default 40",
    ]


def _section_calls(path: Path) -> list[tuple[str, str, str]]:
    """``(section name, class name, module it is imported from)`` of each literal section load in ``path``."""
    tree = ast.parse(path.read_text())
    module = ".".join(path.relative_to(REPO).with_suffix("").parts)
    imported = {a.asname or a.name: n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
    calls = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call) or len(node.args) < 2:
            continue
        func = node.func
        name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None
        cls, section = node.args[0], node.args[1]
        if name in ("section", "load_section") and isinstance(cls, ast.Name) and isinstance(section, ast.Constant):
            calls.append((str(section.value), cls.id, imported.get(cls.id) or module))
    return calls


def test_the_list_agrees_with_every_section_the_code_loads() -> None:
    calls = [c for folder in ("pipeline", "stages") for p in sorted((REPO / folder).rglob("*.py")) for c in _section_calls(p)]
    assert len({c[0].split(".")[0] for c in calls}) >= 10  # the scan finds the stages' loads
    for section, cls_name, module in calls:
        cls: Any = getattr(importlib.import_module(module), cls_name)
        top, *path = section.split(".")
        assert top in SECTIONS, f"{module} loads {section!r}: add it to SECTIONS"
        expected: Any = SECTIONS[top]
        for part in path:  # a nested section (rig.workspace): its field's type
            expected = typing.get_type_hints(expected)[part]
        assert cls is expected, f"{module} loads {section!r} as {cls_name}, SECTIONS says {expected.__name__}"
