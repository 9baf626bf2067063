"""Typed configuration loaded from ``params.yaml``.

Contract: every stage reads exactly one (or a few) top-level sections of
``params.yaml`` into frozen dataclasses. :func:`load_section` rejects
unknown keys, wrong types and out-of-range values with a :class:`ConfigError`
that names the dotted key (``collect.n_train``), before any work starts.

Range checks live in each dataclass' ``validate()`` so the rules sit next to
the fields they constrain; a count has an upper bound as well as a lower one
(``collect.n_episodes: 1000000000000`` is refused here, not by numpy asking
for 7 TiB).

A params file is bounded before it is believed (:func:`read_params`): at most
:data:`MAX_PARAMS_BYTES`, UTF-8, nested at most :data:`MAX_DEPTH` deep, with
YAML aliases that add at most :data:`MAX_ALIAS_NODES` values (counted while
the document is composed, before anything is expanded: a 13 kB "billion
laughs" file is refused in milliseconds), and only the top-level sections of
:data:`TOP_LEVEL_KEYS` (a misspelled ``colect:`` gets a "did you mean"). Every
error is one line; a value it quotes is cut to :data:`SHOWN_CHARS` characters.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import reprlib
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import yaml

from pipeline.core.names import NAME_RULE, is_plain_name

T = TypeVar("T")

MAX_PARAMS_BYTES = 1 << 20  # params.yaml is 12 kB; a 50 MB file cost 88 s and 1.7 GB at every stage start
MAX_DEPTH = 64  # params.yaml nests 5 deep; 5,000 levels overflowed Python's recursion limit
MAX_ALIAS_NODES = 10_000  # values YAML aliases may add; params.yaml uses none
SHOWN_CHARS = 80  # a value quoted in an error message is cut to this length
MAX_MESSAGE_CHARS = 1000  # and a whole message (the longest, an unknown tracker key with the allowed ones, is 389)
MAX_SEED = 2**32 - 1  # numpy's legacy seed range; every seed of the pipeline fits it
MAX_RATIO = 100.0  # augmentation ratio: the dataset holds ratio x N episodes (paper: at most 8)

# Every top-level key a params file may have. The typed sections, one dataclass
# each (pipeline.tools.check_params.SECTIONS, which tests/conftest.py re-exports); the
# lists and run tables dvc.yaml's foreach/matrix read; ``cluster``, the node
# record a sweep writes with ``-S ++cluster.node_id=…`` (pipeline.cluster.task).
TYPED_SECTIONS = frozenset(
    {
        "sim",
        "rig",
        "logs",
        "collect",
        "ingest",
        "track",
        "tracker",
        "augment",
        "train",
        "evaluate",
        "baseline",
        "planner",
        "report",
    }
)
TABLES = frozenset({"materials", "ratios", "experiments", "train_groups", "robot_runs"})
RECORD_SECTIONS = frozenset({"cluster"})
TOP_LEVEL_KEYS = TYPED_SECTIONS | TABLES | RECORD_SECTIONS


class ConfigError(ValueError):
    """A params.yaml value is missing, unknown, ill-typed or out of range.

    The message is cut to :data:`MAX_MESSAGE_CHARS`: the values it quotes go through
    :func:`shown` already, this is the guard for one that was formatted raw."""

    def __init__(self, message: str) -> None:
        super().__init__(cut(str(message), MAX_MESSAGE_CHARS))


_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = _REPR.maxlong = SHOWN_CHARS
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 8
_REPR.maxlevel = 3


def cut(text: str, limit: int = SHOWN_CHARS) -> str:
    """``text`` cut to ``limit`` characters, with ``…`` where it was cut."""
    return text if len(text) <= limit else text[:limit] + "…"


def shown(value: Any) -> str:
    """``repr(value)`` for an error message: nested containers elided, at most SHOWN_CHARS characters.

    reprlib never builds the full repr, so a huge value costs no more than a small one."""
    return cut(_REPR.repr(value))


def check(cond: bool, key: str, message: str) -> None:
    """Raise :class:`ConfigError` naming ``key`` unless ``cond`` holds."""
    if not cond:
        raise ConfigError(f"{key}: {message}")


def check_range(value: float, key: str, lo: float | None = None, hi: float | None = None) -> None:
    if not math.isfinite(value):
        raise ConfigError(f"{key}: must be finite, got {shown(value)}")
    if lo is not None and value < lo:
        raise ConfigError(f"{key}: must be >= {lo}, got {shown(value)}")
    if hi is not None and value > hi:
        raise ConfigError(f"{key}: must be <= {hi}, got {shown(value)}")


def check_interval(pair: tuple[float, float], key: str) -> None:
    check(len(pair) == 2, key, f"must be [min, max], got {shown(pair)}")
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
        raise ConfigError(errors[0] if errors else f"{key}: invalid value {shown(value)}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{key}: must be one of {list(args)}, got {shown(value)}")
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
        return {_coerce(k, kt, f"{key}"): _coerce(v, vt, f"{key}.{cut(str(k))}") for k, v in value.items()}
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {shown(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {shown(value)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {shown(value)}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {shown(value)}")
        return value
    raise TypeError(f"unsupported config type {hint!r} at {key}")


def _build(cls: type[T], data: Mapping[str, Any], prefix: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{prefix}.{cut(str(unknown[0]))}: unknown key (allowed: {', '.join(sorted(fields))})")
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
    """SafeLoader that rejects a mapping key given twice (YAML would keep the last one), and
    bounds the document while it is composed: nesting depth, and the values aliases add.

    An alias is a reference to its anchor's node, so a "billion laughs" file composes into
    a few hundred nodes; it is expanded only later, by whatever walks the value (a type
    check, an error message's repr, DVC). So the expanded size of every node is counted
    here, bottom up, and an alias adds its anchor's count: the file is refused at the
    alias that passes :data:`MAX_ALIAS_NODES`, after a few thousand steps whatever its
    nominal size.
    """

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0
        self._alias_nodes = 0
        self._sizes: dict[int, int] = {}  # id(node) -> values it expands to; nodes live as long as the loader

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            node: yaml.Node = super().compose_node(parent, index)  # type: ignore[no-untyped-call]
            line, anchor = event.start_mark.line + 1, cut(str(event.anchor), 40)
            size = self._sizes.get(id(node))
            if size is None:
                raise ConfigError(f"line {line}: alias *{anchor} is inside its own anchor (a value that contains itself)")
            self._alias_nodes += size
            if self._alias_nodes > MAX_ALIAS_NODES:
                raise ConfigError(
                    f"line {line}: YAML aliases expand to more than {MAX_ALIAS_NODES} values (at *{anchor}); "
                    "refused before expanding them"
                )
            return node
        self._depth += 1
        if self._depth > MAX_DEPTH:
            raise ConfigError(f"line {self.peek_event().start_mark.line + 1}: nested deeper than {MAX_DEPTH} levels")
        try:
            node = super().compose_node(parent, index)  # type: ignore[no-untyped-call]
        finally:
            self._depth -= 1
        if isinstance(node, yaml.SequenceNode):
            size = 1 + sum(self._sizes[id(child)] for child in node.value)
        elif isinstance(node, yaml.MappingNode):
            size = 1 + sum(self._sizes[id(k)] + self._sizes[id(v)] for k, v in node.value)
        else:
            size = 1
        self._sizes[id(node)] = size
        return node


def _unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    loader.flatten_mapping(node)
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
        if key in seen:
            raise ConfigError(
                f"{cut(str(key))}: duplicate key (lines {seen[key] + 1} and {key_node.start_mark.line + 1}); "
                "YAML would silently keep the last"
            )
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def _yaml_reason(exc: yaml.YAMLError) -> str:
    """PyYAML's several-line message (with a snippet of the line) as one short line."""
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        text = f"{where}{exc.problem or exc.context}"
        if exc.problem and exc.context:
            context_line = f" from line {exc.context_mark.line + 1}" if exc.context_mark is not None else ""
            text += f" ({exc.context}{context_line})"
    else:
        text = str(exc)
    return cut(" ".join(text.split()), 200)


def parse_yaml(text: str, source: str) -> Any:
    """YAML with duplicate keys rejected and the document bounded (:class:`_UniqueKeyLoader`);
    ConfigError names ``source``, in one line."""
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader subclass)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML: {_yaml_reason(exc)}") from None


def decode_text(data: bytes, source: str, what: str = "params file", limit: int = MAX_PARAMS_BYTES) -> str:
    """``data`` as UTF-8 text, or ConfigError naming ``source``: over ``limit`` bytes, or not UTF-8 (UTF-16 named as such)."""
    if len(data) > limit:
        raise ConfigError(f"{source}: {len(data) / (1 << 20):.1f} MiB, over the {limit / (1 << 20):g} MiB limit of a {what}")
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise ConfigError(f"{source}: a {what} must be UTF-8 text, this one is UTF-16 (a byte order mark); save it as UTF-8")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{source}: a {what} must be UTF-8 text, byte {exc.start} is 0x{data[exc.start]:02x}; save it as UTF-8"
        ) from None


def read_text_file(path: str | Path, what: str = "params file", limit: int = MAX_PARAMS_BYTES) -> str:
    """A small UTF-8 text file (params, a sweep file, a profile), or ConfigError naming it
    (:func:`decode_text`); never read past ``limit``, so ``/dev/zero`` behind a link costs nothing."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: {what} not found")
    with path.open("rb") as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        size = max(path.stat().st_size, len(data))
        raise ConfigError(f"{path}: {size / (1 << 20):.1f} MiB, over the {limit / (1 << 20):g} MiB limit of a {what}")
    return decode_text(data, str(path), what, limit)


def parse_params(text: str, source: str) -> dict[str, Any]:
    """A params file's text as its top-level mapping (:func:`parse_yaml`), its sections checked (:func:`check_sections`)."""
    data = parse_yaml(text, source)
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: top level must be a mapping")
    check_sections(data, source)
    return data


def read_params(path: str | Path = "params.yaml") -> dict[str, Any]:
    """The top-level mapping of a params file, bounded (:func:`read_text_file`, :func:`parse_params`)."""
    return parse_params(read_text_file(path), str(path))


def check_sections(data: Mapping[Any, Any], source: str) -> None:
    """ConfigError for the first top-level key that is not a section the pipeline knows, with a "did you mean"."""
    for key in data:
        if key in TOP_LEVEL_KEYS:
            continue
        close = difflib.get_close_matches(str(key), sorted(TOP_LEVEL_KEYS), n=1)
        hint = f"did you mean {close[0]!r}?" if close else f"known: {', '.join(sorted(TOP_LEVEL_KEYS))}"
        raise ConfigError(f"{cut(str(key))}: unknown section in {source} ({hint})")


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
            raise ConfigError(f"{name}: expected a mapping, got {type(data).__name__} ({shown(data)})")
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
            f"must be a non-empty list of material names, got {shown(raw)}",
        )
        for i, material in enumerate(raw):
            check_name(material, f"materials[{i}]")
        check(len(set(raw)) == len(raw), "materials", f"names a material twice: {shown(raw)}")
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


def check_name(name: str, key: str) -> str:
    """``name`` if it is a plain name (:mod:`pipeline.core.names`: letters, digits, ``_`` and ``-``,
    no dots, slashes or leading ``-``), else ConfigError naming ``key``."""
    check(is_plain_name(name), key, f"must be a plain name ({NAME_RULE}), got {shown(name)}")
    return name


def check_material(material: str, known: Sequence[str], key: str = "material") -> str:
    """``material`` if it is one of ``known`` (:meth:`Params.materials`, or a sim's preset table); else ConfigError naming ``key``."""
    check(material in known, key, f"unknown material {shown(material)} (known: {', '.join(known)})")
    return material
