"""Typed configuration loaded from ``params.yaml``.

Contract: every stage reads exactly one (or a few) top-level sections of
``params.yaml`` into frozen dataclasses. :func:`load_section` rejects
unknown keys, wrong types and out-of-range values with a :class:`ConfigError`
that names the dotted key (``collect.n_train``), before any work starts.

Range checks live in each dataclass' ``validate()`` so the rules sit next to
the fields they constrain.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A params.yaml value is missing, unknown, ill-typed or out of range."""


def check(cond: bool, key: str, message: str) -> None:
    """Raise :class:`ConfigError` naming ``key`` unless ``cond`` holds."""
    if not cond:
        raise ConfigError(f"{key}: {message}")


def check_range(value: float, key: str, lo: float | None = None, hi: float | None = None) -> None:
    if not math.isfinite(value):
        raise ConfigError(f"{key}: must be finite, got {value!r}")
    if lo is not None and value < lo:
        raise ConfigError(f"{key}: must be >= {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise ConfigError(f"{key}: must be <= {hi}, got {value!r}")


def check_interval(pair: tuple[float, float], key: str) -> None:
    check(len(pair) == 2, key, f"must be [min, max], got {pair!r}")
    check(pair[0] < pair[1], key, f"inverted bounds: min {pair[0]} >= max {pair[1]}")


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """Convert a YAML value to the annotated type, or raise naming ``key``."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{key}: invalid value {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{key}: must be one of {list(args)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping, got {type(value).__name__}")
        return _build(hint, value, key)  # type: ignore[arg-type]
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} items, got {len(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=False)))
    if origin in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping, got {type(value).__name__}")
        kt, vt = args
        return {_coerce(k, kt, f"{key}"): _coerce(v, vt, f"{key}.{k}") for k, v in value.items()}
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {hint!r} at {key}")


def _build(cls: type[T], data: Mapping[str, Any], prefix: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{prefix}.{unknown[0]}: unknown key (allowed: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, field in fields.items():
        key = f"{prefix}.{name}"
        if name in data:
            kwargs[name] = _coerce(data[name], hints[name], key)
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{key}: missing required key")
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        validate(prefix)
    return obj


def from_mapping(cls: type[T], data: Mapping[str, Any], prefix: str) -> T:
    """Build ``cls`` from a mapping; errors name keys under ``prefix``."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{prefix}: expected a mapping, got {type(data).__name__}")
    return _build(cls, data, prefix)


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that rejects a mapping key given twice (YAML would keep the last one)."""


def _unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    loader.flatten_mapping(node)
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
        if key in seen:
            raise ConfigError(
                f"{key}: duplicate key (lines {seen[key] + 1} and {key_node.start_mark.line + 1}); YAML would silently keep the last"
            )
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def parse_yaml(text: str, source: str) -> Any:
    """YAML with duplicate keys rejected; ConfigError names ``source``."""
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader subclass)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML ({exc})") from exc


def read_params(path: str | Path = "params.yaml") -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: params file not found")
    data = parse_yaml(path.read_text(), str(path))
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    return data


_REQUIRED = object()


class Params:
    """The one door to ``params.yaml``: read once, then typed sections on demand.

    ``section`` names may be dotted (``rig.workspace``). A section that is
    present but null is an error everywhere (``augment:`` with nothing under
    it is more likely a mistake than a wish for defaults); an absent one is
    an error unless the caller passes ``optional=True``, which builds the
    dataclass' defaults. ``overrides`` replace keys of the section before it
    is validated, so a command-line override is checked like the file.
    """

    def __init__(self, data: Mapping[str, Any], source: str = "params.yaml"):
        self.data = dict(data)
        self.source = source

    @classmethod
    def read(cls, path: str | Path = "params.yaml") -> Params:
        return cls(read_params(path), str(path))

    def raw(self, name: str, default: Any = _REQUIRED) -> Any:
        """The plain YAML value at a dotted key; ConfigError when absent and no default is given."""
        node: Any = self.data
        for i, part in enumerate(name.split(".")):
            key = ".".join(name.split(".")[: i + 1])
            if not isinstance(node, Mapping):
                raise ConfigError(f"{key}: expected a mapping in {self.source}, got {type(node).__name__}")
            if part not in node:
                if default is _REQUIRED:
                    raise ConfigError(f"{key}: missing section in {self.source}")
                return default
            node = node[part]
        return node

    def section(self, cls: type[T], name: str, overrides: Mapping[str, Any] | None = None, optional: bool = False) -> T:
        """Section ``name`` as a validated ``cls``; errors name the dotted key."""
        data = self.raw(name, default=None if optional else _REQUIRED)
        if data is None:
            if optional and self.raw(name, default=_ABSENT) is _ABSENT:
                data = {}
            else:
                raise ConfigError(f"{name}: section is null in {self.source}; give its keys or remove it")
        if not isinstance(data, Mapping):
            raise ConfigError(f"{name}: expected a mapping, got {type(data).__name__} ({data!r})")
        merged = {**data, **{k: v for k, v in (overrides or {}).items() if v is not None}}
        return from_mapping(cls, merged, name)

    def materials(self) -> tuple[str, ...]:
        """``materials``: the DLOs the pipeline collects, trains on and evaluates (dvc.yaml's matrix).

        The one home of the material names: a stage, run or group naming a
        material checks it against this list (:func:`check_material`).
        """
        raw = self.raw("materials")
        check(
            isinstance(raw, list) and len(raw) > 0 and all(isinstance(m, str) and m for m in raw),
            "materials",
            f"must be a non-empty list of material names, got {raw!r}",
        )
        check(len(set(raw)) == len(raw), "materials", f"names a material twice: {raw}")
        return tuple(raw)


_ABSENT = object()


def load_section(cls: type[T], section: str, path: str | Path = "params.yaml") -> T:
    """Load and validate one top-level section of ``params.yaml`` (``Params.read(path).section``)."""
    return Params.read(path).section(cls, section)


def to_dict(cfg: Any) -> Any:
    """Resolved config as plain YAML/JSON-serialisable data."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, tuple | list):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    return cfg


def flatten(cfg: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a.b": 1}`` view of a config, for MLflow params."""
    data = to_dict(cfg)
    out: dict[str, Any] = {}

    def walk(node: Any, key: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{key}.{k}" if key else str(k))
        else:
            out[key] = node

    walk(data, prefix)
    return out


def check_material(material: str, known: Sequence[str], key: str = "material") -> str:
    """``material`` if it is one of ``known`` (:meth:`Params.materials`, or a sim's preset table); else ConfigError naming ``key``."""
    check(material in known, key, f"unknown material {material!r} (known: {', '.join(known)})")
    return material
