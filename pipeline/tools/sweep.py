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
``--dry-run`` prints the experiments without submitting. Needs the
``cluster`` extra (``pip install -e '.[cluster]'``) and ``MLFLOW_TRACKING_URI``
naming a server every node reaches (``bash scripts/mlflow_server.sh``).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.cluster.driver import SweepOptions, collect, plan_sweep, run_sweep, summary_lines
from pipeline.cluster.spec import expand_sweep, load_sweep_file, with_resources
from pipeline.core.config import ConfigError
from pipeline.edges.cli import add_debug_flag, run_stage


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


def main(argv: Sequence[str] | None = None) -> None:
    args = make_parser().parse_args(argv)
    options = options_from(args)
    if args.dry_run:
        sweep = load_sweep_file(options.sweep_file) if options.sweep_file else None
        for spec in with_resources(expand_sweep(options.overrides, sweep, options.name), options.num_cpus, options.num_gpus):
            res = spec.resources
            print(f"{spec.name}  cpus {res.num_cpus:g}  gpus {res.num_gpus:g}  " + " ".join(f"-S {o}" for o in spec.overrides))
        return
    if not options.address:
        raise ConfigError("--address: give the Ray cluster's address (<head>:<port>) or set RAY_ADDRESS")
    plan = plan_sweep(args.repo, options)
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
