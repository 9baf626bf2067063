"""Presets: ``profiles/<name>.yaml`` deep-merged over ``params.yaml``, run in a folder of their own.

    python -m pipeline.tools.preset tiny                      # make (or refresh) .presets/tiny/
    python -m pipeline.tools.preset tiny --repro              # ... and `dvc repro` there
    python -m pipeline.tools.preset tiny --repro -- collect@soft   # ... only these targets (args to dvc repro)
    python -m pipeline.tools.preset tiny --remove             # delete it
    python -m pipeline.tools.preset tiny --in-place           # rewrite ./params.yaml (throwaway copies only)

A preset runs in ``.presets/<name>/`` (git-ignored): a git worktree of the
current working tree (``git stash create`` gives a commit of the uncommitted
tracked changes without touching them, HEAD when there are none; untracked,
not ignored files are copied over), whose ``params.yaml`` is the merged one and
whose DVC cache is the checkout's own (``.dvc/config.local`` ``cache.dir``). So
the checkout's ``params.yaml``, its committed ``dvc.lock`` and its index stay as
they were, and what the preset and the default share (code, stages with the same
deps and params) is stored once and restored from DVC's run cache rather than
rerun (not ``collect`` and ``train``: DVC does not run-cache persistent outputs).
Its MLflow runs go to ``.presets/<name>/mlflow.db`` (the stages' default store is
their own checkout's), to the checkout's with ``--share-mlflow``, and to
``MLFLOW_TRACKING_URI`` when that is set. Making it again moves it to the current
working tree (edits to tracked files inside it are overwritten: edit the
checkout) and keeps its own ``dvc.lock`` and outputs. Why not ``dvc exp run``:
docs/dataflow.md (Presets).

The merge: lists are replaced, not merged, and so are the run lists
(``experiments``, ``robot_runs``, ``train_groups``). The merged file keeps
params.yaml's comments (ruamel round trip, checked against the plain merge; the
plain dump where they differ). A preset's is checked whole
(:func:`pipeline.tools.check_params.check_params`) before anything is written.
``--in-place`` is the old behaviour, for a copy that is thrown away (the tests'
tiny baseline): it rewrites the params file it is given.
"""

from __future__ import annotations

import argparse
import io
import os
import shutil
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml
from ruamel.yaml import YAML
from ruamel.yaml.comments import CommentedMap, CommentedSeq

from pipeline.core.config import ConfigError, Params, check_name, check_sections, parse_yaml, read_params, read_text_file
from pipeline.core.files import atomic_write_text

# Sections a profile replaces whole: its run list is the profile's own.
REPLACED = frozenset({"experiments", "robot_runs", "train_groups"})
PRESETS_DIR = ".presets"  # git-ignored (.gitignore); one worktree per preset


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


def _flow_lists(value: Any) -> Any:
    """``value`` with its lists and mappings of plain values written ``[a, b]`` and ``{k: v}``, as params.yaml writes them."""
    if isinstance(value, Mapping):
        out = CommentedMap((k, _flow_lists(v)) for k, v in value.items())
        if not any(isinstance(v, Mapping | list) for v in value.values()):
            out.fa.set_flow_style()
        return out
    if isinstance(value, list):
        seq = CommentedSeq(_flow_lists(v) for v in value)
        if not any(isinstance(v, Mapping | list) for v in value):
            seq.fa.set_flow_style()
        return seq
    return value


def _merge_into(node: Any, override: Mapping[str, Any], top: bool = True) -> None:
    """:func:`deep_merge` on ruamel's round-trip mapping, in place, so that its comments stay."""
    for key, value in override.items():
        if not (top and key in REPLACED) and isinstance(value, Mapping) and isinstance(node.get(key), Mapping):
            _merge_into(node[key], value, top=False)
        else:
            node[key] = _flow_lists(value)


def read_profile(name: str, profiles: Path = Path("profiles")) -> dict[str, Any]:
    """``profiles/<name>.yaml``: bounded and its sections checked like params.yaml."""
    path = profiles / f"{check_name(name, 'profile')}.yaml"
    if not path.exists():
        known = ", ".join(sorted(p.stem for p in profiles.glob("*.yaml"))) or "none"
        raise ConfigError(f"profile: unknown profile {name!r} (known: {known})")
    override = parse_yaml(read_text_file(path, "profile"), str(path)) or {}
    if not isinstance(override, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    check_sections(override, str(path))
    return override


def merged_text(name: str, params: Path, profiles: Path = Path("profiles")) -> tuple[str, dict[str, Any]]:
    """The merged params file's text (params.yaml's comments kept, a generated-by header) and its values."""
    override = read_profile(name, profiles)
    merged = deep_merge(read_params(params), override)
    header = f"# generated by `python -m pipeline.tools.preset {name}`: {params.name} + profiles/{name}.yaml (do not edit)\n"
    rt = YAML()
    rt.width = 200
    doc = rt.load(read_text_file(params))
    _merge_into(doc, override)
    buf = io.StringIO()
    rt.dump(doc, buf)
    text = header + buf.getvalue()
    # The stages read params with PyYAML (YAML 1.1); a value ruamel (YAML 1.2) writes that PyYAML
    # reads otherwise would change the preset, so the plain dump (no comments) is the fallback.
    if yaml.safe_load(text) != merged:
        text = header + yaml.safe_dump(merged, sort_keys=False)
    return text, merged


def apply_profile(name: str, params: Path = Path("params.yaml"), profiles: Path = Path("profiles")) -> dict[str, Any]:
    """Rewrite ``params`` with profile ``name`` merged over it (``--in-place``: throwaway copies)."""
    text, merged = merged_text(name, params, profiles)
    atomic_write_text(params, text)
    return merged


def _git(args: Sequence[str], cwd: Path) -> str:
    proc = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise ConfigError(
            f"git {' '.join(args)} (in {cwd}): {proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else proc.returncode}"
        )
    return proc.stdout


def _dvc(args: Sequence[str], cwd: Path) -> str:
    proc = subprocess.run([sys.executable, "-m", "dvc", *args], cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise ConfigError(f"dvc {' '.join(args)} (in {cwd}): {proc.stderr.strip() or proc.returncode}")
    return proc.stdout


def snapshot(root: Path) -> str:
    """A commit of the working tree's tracked files as they are now, touching nothing
    (``git stash create``), or HEAD when nothing is changed."""
    return _git(["stash", "create", "preset snapshot"], root).strip() or _git(["rev-parse", "HEAD"], root).strip()


def preset_dir(name: str, root: Path) -> Path:
    return root / PRESETS_DIR / check_name(name, "profile")


def make_preset(name: str, root: Path) -> Path:
    """Make or refresh ``.presets/<name>`` (see the module docstring); the checkout is left as it was."""
    from pipeline.tools.check_params import check_params

    root = root.resolve()
    dest = preset_dir(name, root)
    text, merged = merged_text(name, root / "params.yaml", root / "profiles")
    check_params(Params(merged, str(dest / "params.yaml")))
    cache = _dvc(["cache", "dir"], root).strip()
    commit = snapshot(root)
    if not (dest / ".git").exists():
        dest.parent.mkdir(parents=True, exist_ok=True)
        _git(["worktree", "add", "--detach", "--", str(dest), commit], root)
    else:
        # Refresh: the code moves to the working tree's, the preset keeps its own dvc.lock (its outputs' record).
        lock = dest / "dvc.lock"
        kept = lock.read_bytes() if lock.exists() else None
        _git(["checkout", "--force", "--detach", commit, "--"], dest)
        if kept is not None:
            lock.write_bytes(kept)
    untracked = _git(["ls-files", "--others", "--exclude-standard", "-z"], root).split("\0")
    for rel in filter(None, untracked):
        if (root / rel).is_file() and not rel.startswith(f"{PRESETS_DIR}/"):
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(root / rel, dest / rel)
    local = root / ".dvc" / "config.local"  # remotes and credentials of this checkout, if any
    if local.is_file():
        shutil.copy2(local, dest / ".dvc" / "config.local")
    _dvc(["cache", "dir", "--local", cache], dest)
    atomic_write_text(dest / "params.yaml", text)
    return dest


def remove_preset(name: str, root: Path) -> Path:
    root = root.resolve()
    dest = preset_dir(name, root)
    if not dest.exists():
        raise ConfigError(f"{dest}: no such preset folder")
    _git(["worktree", "remove", "--force", "--force", "--", str(dest)], root)
    _git(["worktree", "prune"], root)
    if not any(dest.parent.iterdir()):
        dest.parent.rmdir()
    return dest


def run_repro(dest: Path, root: Path, targets: Sequence[str], share_mlflow: bool) -> int:
    """``dvc repro [targets]`` in the preset folder, with this venv first on PATH (the stages' ``python``)."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    env.setdefault("MUJOCO_GL", "osmesa")
    if share_mlflow:
        env.setdefault("MLFLOW_TRACKING_URI", f"sqlite:///{root.resolve() / 'mlflow.db'}")
    return subprocess.run([sys.executable, "-m", "dvc", "repro", *targets], cwd=dest, env=env).returncode


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", help="a profile: profiles/<name>.yaml")
    parser.add_argument("--repro", action="store_true", help="run `dvc repro` in the preset folder (arguments after -- go to it)")
    parser.add_argument("--remove", action="store_true", help="delete the preset folder (git worktree remove + prune)")
    parser.add_argument("--share-mlflow", action="store_true", help="log the preset's runs to this checkout's mlflow.db")
    parser.add_argument("--in-place", action="store_true", help="rewrite --params here instead (a throwaway copy)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"), help="with --in-place")
    parser.add_argument("--profiles", type=Path, default=Path("profiles"), help="with --in-place")
    parser.add_argument("--root", type=Path, default=Path("."), help="the checkout (default: here)")
    argv = sys.argv[1:] if argv is None else argv
    split = argv.index("--") if "--" in argv else len(argv)
    args = parser.parse_args(argv[:split])
    targets = argv[split + 1 :]  # after --: arguments to `dvc repro` (with --repro)
    try:
        if args.in_place:
            apply_profile(args.name, args.params, args.profiles)
            return 0
        if args.remove:
            print(f"removed {remove_preset(args.name, args.root)}")
            return 0
        dest = make_preset(args.name, args.root)
        where = os.path.relpath(dest)
        if not args.repro:
            print(
                f"preset {args.name}: {where} (run: cd {where} && dvc repro; remove: python -m pipeline.tools.preset {args.name} --remove)"
            )
            return 0
        print(f"preset {args.name}: dvc repro in {where}", flush=True)
        return run_repro(dest, args.root, targets, args.share_mlflow)
    except (ConfigError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
