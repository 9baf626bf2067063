"""Parameter profiles: ``profiles/<name>.yaml`` deep-merged over ``params.yaml``.

``python -m pipeline.tools.preset tiny`` rewrites ``params.yaml`` with the tiny
test profile (used by the end-to-end test on a copy of the repo);
``python -m pipeline.tools.preset paper`` applies the paper-scale preset. Lists
are replaced, not merged, and so are the run lists (``experiments``,
``robot_runs``). Unknown keys are caught by the stage loaders.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from pipeline.core.config import ConfigError, check_name, check_sections, parse_yaml, read_params, read_text_file

# Sections a profile replaces whole: its run list is the profile's own.
REPLACED = frozenset({"experiments", "robot_runs", "train_groups"})


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any], top: bool = True) -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        if top and key in REPLACED:
            out[key] = value
        elif isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value, top=False)
        else:
            out[key] = value
    return out


def apply_profile(name: str, params: Path = Path("params.yaml"), profiles: Path = Path("profiles")) -> dict[str, Any]:
    path = profiles / f"{check_name(name, 'profile')}.yaml"
    if not path.exists():
        known = ", ".join(sorted(p.stem for p in profiles.glob("*.yaml")))
        raise ConfigError(f"profile: unknown profile {name!r} (known: {known})")
    # A profile is bounded and its sections checked like params.yaml (pipeline.core.config.read_params).
    override = parse_yaml(read_text_file(path, "profile"), str(path)) or {}
    if not isinstance(override, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    check_sections(override, str(path))
    merged = deep_merge(read_params(params), override)
    params.write_text(f"# generated: params.yaml + profiles/{name}.yaml\n" + yaml.safe_dump(merged, sort_keys=False))
    return merged


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("name")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--profiles", type=Path, default=Path("profiles"))
    args = parser.parse_args(argv)
    try:
        apply_profile(args.name, args.params, args.profiles)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
