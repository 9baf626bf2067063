"""Run a sweep of DVC experiments on a Ray cluster; results come back to ``dvc exp show`` and MLflow.

``python -m pipeline.tools.sweep submit --address 127.0.0.2:6380 -S 'experiments.soft-8x-a0p3-s0.alpha=0.03,1.0'``
``python -m pipeline.tools.sweep submit --address <head>:6379 --sweep sweep.yaml --git-remote origin --dvc-remote store``

Not a DVC stage (it runs them): each experiment is one Ray task that clones
the git remote at the submitted commit into a fresh workspace on its node,
``dvc pull``s, runs ``dvc exp run --name <exp> -S …``, and pushes data then
the experiment ref (pipeline/cluster/). ``-S`` follows ``dvc exp run``:
``key=a,b`` sweeps, several ``-S`` form a grid; a sweep file adds
per-experiment resources (docs/cluster.md). At the end every finished
experiment is ``dvc exp pull``ed here and one line per experiment is
printed; a failed one is followed by its log tail and makes the exit status 1.
Before anything is submitted, each experiment's ``params.yaml`` (the commit's,
the working tree's for ``--dry-run``, with its ``-S`` overrides applied as
``dvc exp run`` applies them) goes through the pre-DVC check
(:func:`pipeline.tools.check_params.check_params`): a name that would reach
DVC's shell or delete a path outside the repo stops the sweep here, with one
line, and ``-S`` files must lie inside the repository
(:func:`pipeline.cluster.spec.check_params_file`).
``--dry-run`` prints the experiments without submitting. Needs the
``cluster`` extra (``pip install -e '.[cluster]'``) and ``MLFLOW_TRACKING_URI``
naming a server every node reaches (``bash scripts/mlflow_server.sh``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from pipeline.cluster.driver import SweepOptions, collect, plan_sweep, run_sweep, summary_lines
from pipeline.cluster.spec import DEFAULT_PARAMS_FILE, ExperimentSpec, expand_sweep, load_sweep_file, with_resources
from pipeline.core.config import ConfigError, Params, cut, decode_text, parse_params, read_text_file
from pipeline.edges.cli import add_debug_flag, run_stage
from pipeline.tools.check_params import check_params


def _env_pair(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, value


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("submit", help="run a sweep on a Ray cluster and collect its experiments here")
    p.add_argument(
        "--address", default=os.environ.get("RAY_ADDRESS"), help="Ray cluster address, <head>:<port> (default: $RAY_ADDRESS)"
    )
    p.add_argument("-S", "--set-param", dest="overrides", action="append", default=[], metavar="[<file>:]<key>=<value>",
                   help="as dvc exp run -S; key=a,b sweeps; repeat for a grid")  # fmt: skip
    p.add_argument("--sweep", type=Path, help="sweep file (YAML): set, grid, experiments, resources, max_retries")
    p.add_argument("--name", help="prefix of the experiment names (default: the sweep file's name)")
    p.add_argument("--git-remote", default="origin", help="git remote name or URL every node clones (default: %(default)s)")
    p.add_argument("--dvc-remote", help="DVC remote name or URL every node reaches (default: the repo's default remote)")
    p.add_argument("--rev", default="HEAD", help="commit to run the sweep on; must be in the git remote (default: %(default)s)")
    p.add_argument("--env", type=_env_pair, action="append", default=[], metavar="KEY=VALUE",
                   help="environment of every node's stages (MLFLOW_TRACKING_URI and MUJOCO_GL are passed on already)")  # fmt: skip
    p.add_argument("--workdir", help="folder for the experiments' workspaces on each node (default: <tmp>/dlo-sweeps)")
    p.add_argument("--cache-dir", help="a DVC cache folder that the workspaces of a node share (default: one per workspace)")
    p.add_argument("--max-retries", type=int, help="Ray retries per experiment after a lost node or a failed push (default: 3)")
    p.add_argument("--num-cpus", type=float, help="CPUs per experiment (default: the sweep file's, else 1)")
    p.add_argument("--num-gpus", type=float, help="GPUs per experiment (default: the sweep file's, else 0)")
    p.add_argument("--force", action="store_true", help="replace experiments of the same names on the same commit")
    p.add_argument("--keep-workspace", action="store_true", help="leave each experiment's workspace on its node")
    p.add_argument("--no-collect", action="store_true", help="do not dvc exp pull the experiments here")
    p.add_argument("--dry-run", action="store_true", help="print the experiments and exit")
    p.add_argument("--repo", type=Path, default=Path("."), help="the submitting repository (default: .)")
    add_debug_flag(p)
    return parser


def options_from(args: argparse.Namespace) -> SweepOptions:
    return SweepOptions(
        address=args.address or "",
        overrides=tuple(args.overrides),
        sweep_file=args.sweep,
        name=args.name,
        git_remote=args.git_remote,
        dvc_remote=args.dvc_remote,
        rev=args.rev,
        env=dict(args.env),
        workdir=args.workdir,
        cache_dir=args.cache_dir,
        max_retries=args.max_retries,
        num_cpus=args.num_cpus,
        num_gpus=args.num_gpus,
        force=args.force,
        keep_workspace=args.keep_workspace,
        collect=not args.no_collect,
    )


def _committed_params(repo: Path, commit: str) -> bytes:
    try:
        proc = subprocess.run(
            ["git", "-C", str(repo), "show", f"{commit}:{DEFAULT_PARAMS_FILE}"], capture_output=True, timeout=60, check=False
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ConfigError(f"{commit[:12]}:{DEFAULT_PARAMS_FILE}: cannot read it ({exc})") from None
    if proc.returncode != 0:
        reason = cut(" ".join(proc.stderr.decode(errors="replace").split()), 200)
        raise ConfigError(f"{commit[:12]}:{DEFAULT_PARAMS_FILE}: cannot read it ({reason})")
    return proc.stdout


def check_sweep_params(specs: Sequence[ExperimentSpec], repo: Path, commit: str | None = None) -> None:
    """Every experiment's params.yaml through :func:`pipeline.tools.check_params.check_params`, before DVC sees it.

    The base is ``commit``'s params.yaml in ``repo`` (the working tree's when ``commit`` is None),
    bounded and parsed by our loader before DVC's YAML parser reads it; each experiment's ``-S``
    overrides of params.yaml are applied to a copy with DVC's own ``apply_overrides`` (what
    ``dvc exp run -S`` does on the node). A ConfigError names the experiment and the key."""
    from dvc.utils.hydra import apply_overrides

    if commit is None:
        source = str(repo / DEFAULT_PARAMS_FILE)
        text = read_text_file(repo / DEFAULT_PARAMS_FILE)
    else:
        source = f"{commit[:12]}:{DEFAULT_PARAMS_FILE}"
        text = decode_text(_committed_params(repo, commit), source)
    base = parse_params(text, source)
    with tempfile.TemporaryDirectory(prefix="sweep-params-") as tmp:
        path = Path(tmp) / DEFAULT_PARAMS_FILE
        for spec in specs:
            overrides = spec.overrides_of(DEFAULT_PARAMS_FILE)
            data = base
            if overrides:
                path.write_text(text)
                try:
                    apply_overrides(path, overrides)
                except Exception as exc:  # noqa: BLE001 - DVC's and Hydra's errors have no common base
                    cause = f" ({exc.__cause__})" if exc.__cause__ else ""
                    raise ConfigError(f"experiment {spec.name}: -S {cut(' '.join(overrides))}: {exc}{cause}") from None
                data = parse_params(read_text_file(path), f"params.yaml of experiment {spec.name}")
            try:
                check_params(Params(data, f"params.yaml of experiment {spec.name}"))
            except ConfigError as exc:
                raise ConfigError(f"experiment {spec.name}: {exc}") from None


def main(argv: Sequence[str] | None = None) -> None:
    args = make_parser().parse_args(argv)
    options = options_from(args)
    if args.dry_run:
        sweep = load_sweep_file(options.sweep_file) if options.sweep_file else None
        specs = expand_sweep(options.overrides, sweep, options.name, root=args.repo)
        check_sweep_params(specs, args.repo)
        for spec in with_resources(specs, options.num_cpus, options.num_gpus):
            res = spec.resources
            print(f"{spec.name}  cpus {res.num_cpus:g}  gpus {res.num_gpus:g}  " + " ".join(f"-S {o}" for o in spec.overrides))
        return
    if not options.address:
        raise ConfigError("--address: give the Ray cluster's address (<head>:<port>) or set RAY_ADDRESS")
    plan = plan_sweep(args.repo, options)
    check_sweep_params([job.experiment for job in plan.jobs], plan.repo, plan.commit)
    print(f"sweep {plan.sweep_id}: {len(plan.jobs)} experiment(s) on {plan.commit[:12]} -> {plan.address}", flush=True)
    results = run_sweep(plan)
    warning = collect(plan, results) if plan.collect else None
    for line in summary_lines(results):
        print(line)
    if warning:
        print(warning, file=sys.stderr)
    done = [r.name for r in results if r.state == "done"]
    if done and plan.collect and warning is None:
        print(f"compare: dvc exp show; dvc plots diff {' '.join(done)}")
    if warning or len(done) < len(results):
        raise SystemExit(1)


if __name__ == "__main__":
    sys.exit(run_stage(main))
