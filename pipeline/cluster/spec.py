"""Sweep spec: ``-S`` overrides and/or a YAML sweep file -> the experiments to run.

Contract
--------
:func:`expand_sweep` takes the ``-S`` strings of the command line (DVC's
``[<file>:]<key>=<value>``, in Hydra's override grammar: ``key=a,b`` and
``range()``/``choice()`` sweep, ``+key``/``++key`` add a key) and an optional
:class:`SweepFile`, and returns one :class:`ExperimentSpec` per experiment:
its DVC experiment name, the ``-S`` arguments of its ``dvc exp run``, and the
Ray resources it asks for. The grid is the one ``dvc exp run --queue`` queues
for the same ``-S`` strings (DVC's own Hydra sweep expansion is used), so a
sweep means the same on one machine and on a cluster.

Sweep file (YAML, every key optional; :func:`load_sweep_file`)::

    name: alpha                      # prefix of every experiment name
    resources: {num_cpus: 1, num_gpus: 0}   # per experiment (Ray task resources)
    max_retries: 3                   # Ray retries of an experiment whose node was lost
    set:                             # one value per key, in every experiment (-S key=value)
      train.td3plusbc.n_steps: 6000
    grid:                            # a list of values per key; their cartesian product
      experiments.soft-8x-a3p0-s0.alpha: [1.0, 2.0, 3.0, 3.5]
    experiments:                     # explicit experiments, each crossed with the grid
      - name: soft-gpu
        set: {train.execution.device: cuda}
        resources: {num_cpus: 4, num_gpus: 1}

Keys may name another params file as ``<file>:<key>``, as with ``-S``. The
file must lie inside the repository (:func:`check_params_file`): a relative
path without ``..`` that is not a link out of it, because ``dvc exp run``
rewrites the file it names (``-S /abs/OUTSIDE.yaml:a=5`` rewrote a file
outside the repo).

Names: an explicit entry's ``name``, else one derived from the values that
vary across the sweep (all values when nothing varies):
``soft-8x-a3p0-s0-alpha3p5`` is ``experiments.soft-8x-a3p0-s0.alpha=3.5``
(the run and field of an ``experiments.<run>.<field>`` key, the last part of
any other key, the value with ``.`` written ``p`` as in the run names),
prefixed by the sweep's ``name``. Names are plain
(:mod:`pipeline.core.names`), at most :data:`MAX_NAME` characters and
unique within the sweep, else ConfigError. A name is what makes a retry
idempotent (the experiment ref it pushes), so it is fixed here, at submit
time, never on the node.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import Any

from pipeline.core.config import ConfigError, check, check_name, cut, from_mapping, parse_yaml, read_text_file, shown
from pipeline.core.digests import name_digest
from pipeline.core.names import MAX_NAME_CHARS

DEFAULT_PARAMS_FILE = "params.yaml"  # DVC's default params file: -S without a file prefix
MAX_NAME = MAX_NAME_CHARS  # the name rule's length; git ref components may be longer


@dataclass(frozen=True)
class Resources:
    """What one experiment's Ray task asks of a node (``ray.remote(num_cpus=…, num_gpus=…)``)."""

    num_cpus: float = 1.0
    num_gpus: float = 0.0

    def validate(self, prefix: str = "resources") -> None:
        check(self.num_cpus >= 0, f"{prefix}.num_cpus", f"must be >= 0, got {self.num_cpus}")
        check(self.num_gpus >= 0, f"{prefix}.num_gpus", f"must be >= 0, got {self.num_gpus}")


@dataclass(frozen=True)
class SweepEntry:
    """One explicit experiment of a sweep file."""

    name: str | None = None
    set: dict[str, Any] = field(default_factory=dict)
    resources: Resources | None = None

    def validate(self, prefix: str = "experiments") -> None:
        if self.name is not None:
            check_name(self.name, f"{prefix}.name")


@dataclass(frozen=True)
class SweepFile:
    """A sweep file's contents (see the module docstring)."""

    name: str | None = None
    resources: Resources = field(default_factory=Resources)
    max_retries: int = 3
    set: dict[str, Any] = field(default_factory=dict)
    grid: dict[str, tuple[Any, ...]] = field(default_factory=dict)
    experiments: tuple[SweepEntry, ...] = ()

    def validate(self, prefix: str = "sweep") -> None:
        if self.name is not None:
            check_name(self.name, f"{prefix}.name")
        check(self.max_retries >= 0, f"{prefix}.max_retries", f"must be >= 0, got {self.max_retries}")
        for key, values in self.grid.items():
            check(len(values) > 0, f"{prefix}.grid.{key}", "needs at least one value")


@dataclass(frozen=True)
class ExperimentSpec:
    """One experiment of a sweep: what its ``dvc exp run`` gets and what its Ray task asks for."""

    name: str
    overrides: tuple[str, ...]  # -S arguments, [<file>:]<override>, in order
    resources: Resources = field(default_factory=Resources)

    def overrides_of(self, path: str = DEFAULT_PARAMS_FILE) -> list[str]:
        """Its overrides of the params file ``path``, without the ``<file>:`` prefix (DVC's ``apply_overrides``)."""
        return [override for file, override in map(_split_file, self.overrides) if file == path]


def load_sweep_file(path: Path) -> SweepFile:
    """A sweep file, validated; ConfigError names the file and key."""
    data = parse_yaml(read_text_file(path, "sweep file"), str(path))
    return from_mapping(SweepFile, data if data is not None else {}, str(path))


def hydra_value(value: Any) -> str:
    """``value`` written in Hydra's override grammar (strings always quoted)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"
    if isinstance(value, list | tuple):
        return "[" + ",".join(hydra_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ",".join(f"{k}:{hydra_value(v)}" for k, v in value.items()) + "}"
    raise ConfigError(f"sweep: cannot write {value!r} ({type(value).__name__}) as a -S value")


def _split_file(override: str) -> tuple[str, str]:
    """``[<file>:]<override>`` -> (file, override), as DVC's ``to_path_overrides`` splits it."""
    head = override.partition("=")[0]
    if ":" not in head:
        return DEFAULT_PARAMS_FILE, override
    path, _, rest = override.partition(":")
    return path, rest


def check_params_file(path: str, root: Path, override: str) -> str:
    """``path`` (an ``-S <file>:`` prefix) if it names a file inside the repository at ``root``: relative,
    without ``..``, and not a link that resolves outside ``root``; else ConfigError naming the override.

    ``dvc exp run -S <file>:<key>=<value>`` rewrites that file, on every node in its clone of
    the commit; a file outside would be written outside every workspace."""
    key = f"-S {cut(override)}"
    pure = PurePosixPath(path)
    check(path.strip() != "", key, "names an empty params file")
    check(
        not pure.is_absolute() and not path.startswith("~"),
        key,
        f"{shown(path)}: a params file must be a path inside the repository, relative to its root",
    )
    check(".." not in pure.parts, key, f"{shown(path)}: a params file must not leave the repository ('..')")
    full = root / pure
    if full.is_symlink() or full.exists():
        target = full.resolve()
        check(target.is_relative_to(root.resolve()), key, f"{shown(path)} is a link out of the repository")
    return path


def _join_file(path: str, override: str) -> str:
    return override if path == DEFAULT_PARAMS_FILE else f"{path}:{override}"


def _one_line(exc: BaseException) -> str:
    """Hydra's several-line parse error (the override, a caret, a link) as one short line."""
    return cut(" ".join(str(exc).split()), 200)


def _combinations(overrides: Sequence[str], root: Path) -> list[tuple[str, ...]]:
    """DVC's grid over ``overrides``: each combination as -S strings, in the given order."""
    from dvc.utils.hydra import get_hydra_sweeps
    from hydra.errors import HydraException

    by_file: dict[str, list[str]] = {}
    for item in overrides:
        path, override = _split_file(item)
        by_file.setdefault(check_params_file(path, root, item), []).append(override)
    if not by_file:
        return [()]
    try:
        sweeps = get_hydra_sweeps(by_file)
    except HydraException as exc:
        raise ConfigError(f"-S: invalid override ({_one_line(exc)})") from None
    return [tuple(_join_file(path, o) for path, items in combo.items() for o in items) for combo in sweeps]


def _key_value(override: str) -> tuple[str, Any]:
    from dvc.utils.hydra import to_hydra_overrides
    from hydra.errors import HydraException

    path, text = _split_file(override)
    try:
        (parsed,) = to_hydra_overrides([text])
    except (HydraException, ValueError) as exc:
        raise ConfigError(f"-S {cut(override)}: invalid override ({_one_line(exc)})") from None
    key = str(parsed.key_or_group)
    return (key if path == DEFAULT_PARAMS_FILE else f"{path}:{key}"), parsed.value()


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "_", text.replace(".", "p")).strip("_")


def label(override: str) -> str:
    """The name part of one override: ``experiments.soft-8x-a3p0-s0.alpha=3.5`` -> ``soft-8x-a3p0-s0-alpha3p5``."""
    key, value = _key_value(override)
    parts = key.rpartition(":")[2].split(".")
    subject = f"{parts[1]}-{parts[2]}" if len(parts) == 3 and parts[0] == "experiments" else parts[-1]
    shown = hydra_value(value).strip("'") if not isinstance(value, str) else value
    return f"{subject}{_slug(shown)}"


def _fit(name: str) -> str:
    """``name`` cut to MAX_NAME characters, a digest of the whole keeping it unique."""
    if len(name) <= MAX_NAME:
        return name
    return f"{name[: MAX_NAME - 9].rstrip('-_')}-{name_digest(name)}"


def _derive_names(combos: Sequence[tuple[str, ...]], prefix: str | None) -> list[str]:
    keys = [[_key_value(o)[0] for o in combo] for combo in combos]
    values: dict[str, set[str]] = {}
    for combo, combo_keys in zip(combos, keys, strict=True):
        for override, key in zip(combo, combo_keys, strict=True):
            values.setdefault(key, set()).add(override)
    varying = {k for k, v in values.items() if len(v) > 1} or set(values)
    names = []
    for combo, combo_keys in zip(combos, keys, strict=True):
        parts = [label(o) for o, k in zip(combo, combo_keys, strict=True) if k in varying]
        body = "-".join(parts) or "baseline"
        names.append(_fit(f"{prefix}-{body}" if prefix else body))
    return names


def expand_sweep(
    overrides: Sequence[str] = (), sweep: SweepFile | None = None, prefix: str | None = None, root: Path | None = None
) -> list[ExperimentSpec]:
    """The experiments of a sweep: the file's ``set`` and ``grid``, then ``overrides`` (-S), per entry.

    ``prefix`` (``--name``) replaces the file's ``name``. Later overrides of
    the same key win in ``dvc exp run``, so ``-S`` beats the file's ``set``.
    ``root`` is the repository the ``-S`` files must lie in (default: the current folder).
    """
    root = Path(".") if root is None else root
    sweep = sweep or SweepFile()
    prefix = prefix if prefix is not None else sweep.name
    if prefix is not None:
        check_name(prefix, "--name")
    common = [f"{k}={hydra_value(v)}" for k, v in sweep.set.items()]
    common += [f"{k}={','.join(hydra_value(v) for v in values)}" for k, values in sweep.grid.items()]
    common += list(overrides)
    entries = sweep.experiments or (SweepEntry(),)
    grids = [_combinations([*common, *(f"{k}={hydra_value(v)}" for k, v in e.set.items())], root) for e in entries]
    # Unnamed entries are named over all of their combinations together, so a
    # key that tells two entries apart shows in both names.
    unnamed = [c for e, g in zip(entries, grids, strict=True) if e.name is None for c in g]
    derived = iter(_derive_names(unnamed, prefix))
    specs: list[ExperimentSpec] = []
    for entry, combos in zip(entries, grids, strict=True):
        if entry.name is None:
            names = [next(derived) for _ in combos]
        elif len(combos) == 1:
            names = [entry.name]
        else:
            names = [_fit(f"{entry.name}-{n}") for n in _derive_names(combos, None)]
        resources = entry.resources or sweep.resources
        specs += [ExperimentSpec(name, combo, resources) for name, combo in zip(names, combos, strict=True)]
    seen: dict[str, ExperimentSpec] = {}
    for spec in specs:
        check_name(spec.name, "experiment name")
        if spec.name in seen:
            raise ConfigError(
                f"experiment name {spec.name!r} is given to two experiments "
                f"({list(seen[spec.name].overrides)} and {list(spec.overrides)}); name them in the sweep file"
            )
        seen[spec.name] = spec
    return specs


def with_resources(specs: Sequence[ExperimentSpec], num_cpus: float | None, num_gpus: float | None) -> list[ExperimentSpec]:
    """``specs`` with the command line's ``--num-cpus``/``--num-gpus`` in place of the file's."""
    out = []
    for spec in specs:
        res = spec.resources
        res = Resources(res.num_cpus if num_cpus is None else num_cpus, res.num_gpus if num_gpus is None else num_gpus)
        res.validate("--num-cpus/--num-gpus")
        out.append(replace(spec, resources=res))
    return out
