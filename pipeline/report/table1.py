"""Table I (paper §IV-C/D) with seeds, confidence intervals and reference policies.

:func:`table1` returns, per material (``report.rl_groups``)::

    {
      "runs": {"rl": [run, ...], "baseline": "baseline-soft", "do_nothing": ..., "end_pose_replay": ...},
      "rl_selection": {"group", "alpha", "ratio", "strategy", "runs", "source", "candidates", "notes"},
      "rl" | "baseline" | "do_nothing" | "end_pose_replay": {
          <protocol>: {"mean", "std", "min", "max", "ci95": [lo, hi], "n_seeds", "n_goals",
                       "share_of_do_nothing_removed"}},
      "rl_minus_baseline": {<protocol>: {"mean", "ci95", "n_goals", "n_seeds", "share_of_goals_better"}},
      "rliable": {<protocol>: {"iqm": {<method>: {"value", "ci95", "n_runs", "n_goals"}},
                               "probability_of_improvement": {"rl_vs_baseline": {"value", "ci95", "n_goals", "n_runs"}},
                               "profile": {"tau": [...], <method>: [...]}, "profile_ci95": {<method>: {"lo", "hi"}}}},
      "reachability": {"tol_m", "protocol", "n_goals", "n_reachable", "unreachable", "goals",
                       "per_protocol": {<protocol>: {"n_goals", "n_unreachable"}}},
      "stand_ins": [{"episode", "stands_for"}],
      "missing": {<method>: why}
    }

for the protocols ``paper``, ``inversion``, ``random`` and ``single``, all in
metres. A cell pools seeds x goals (:mod:`pipeline.report.stats`): ``mean``
over every (seed, goal) value (a goal scored several times within a seed,
as in the random sequences, is averaged first), population ``std`` of those
values, ``ci95`` the two-way percentile bootstrap (seeds and goals
resampled, ``report.n_bootstrap`` replicates, ``report.bootstrap_seed``).
``share_of_do_nothing_removed`` is 1 - mean / (do-nothing mean) over the
goals both scored: 0 is no better than holding the start, 1 reaches every
goal. ``rl_minus_baseline`` pairs the two by goal id (hierarchical
bootstrap); a ``ci95`` below zero means RL's error is lower. The RL method
pools exactly the runs of its train group's ``selection.json``
(:mod:`pipeline.report.selection`: chosen by ``train@<group>`` on training
goals; ``rl_selection`` is that file's record, ``alpha`` null and the RL
cells missing, with the file and the reason under ``missing.rl``, when it is
absent or invalid); the baseline and the reference policies are
deterministic (one seed). ``rliable`` is a second view of the same
matrices by the rliable library (:mod:`pipeline.report.rliable_view`): per
protocol the IQM of each method's RMSE with a stratified bootstrap interval,
the probability that RL's RMSE is lower than the baseline's, and the
performance profile; the mean and its two-way interval stay the primary
statistic.
:func:`table1_rows` and :func:`render_table1_md` show the same
(:func:`rliable_rows`: the IQM and P(improvement), a table of their own).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

from pipeline.evaluation.config import CHAINED, PROTOCOLS
from pipeline.report.inputs import REFERENCES, Evaluation, Missing, ReportData, baseline_name, missing_text, reference_name
from pipeline.report.rliable_view import rliable_view
from pipeline.report.selection import RlChoice, group_runs
from pipeline.report.stats import GoalMatrix, cell_stats, goal_matrix, paired_difference

METHODS = ("rl", "baseline", "do_nothing", "end_pose_replay", "replay", "sim_planner")
METHOD_LABELS = {
    "rl": "RL",
    "baseline": "Baseline",
    "do_nothing": "Do nothing",
    "end_pose_replay": "End-pose replay",
    "replay": "Replay (from_source)",
    "sim_planner": "Sim planner (from_source)",
}


def method_runs(data: ReportData, material: str, choice: RlChoice | Missing) -> dict[str, list[str]]:
    """The evaluation names behind each method of a material (no RL runs without a usable selection)."""
    refs = {r: [reference_name(r, material)] for r in REFERENCES}
    rl = list(choice.runs) if isinstance(choice, RlChoice) else []
    return {"rl": rl, "baseline": [baseline_name(material)], **refs}


def rl_selection(data: ReportData, material: str, choice: RlChoice | Missing) -> tuple[dict[str, Any], list[str]]:
    """Table I's ``rl_selection`` entry of ``material``, and why it gives no RL runs (empty when it does)."""
    group = data.cfg.rl_groups[material]
    if isinstance(choice, RlChoice):
        why = [] if choice.runs else [f"train group {group} chose no RL runs ({choice.source}: it has no select runs)"]
        return {"group": group, **choice.as_json()}, why
    runs = group_runs(data.params, group)
    selection: dict[str, Any] = {
        "group": group,
        "alpha": None,
        "ratio": runs[0].ratio if runs else None,
        "strategy": runs[0].strategy if runs else None,
        "runs": [],
        "source": f"{missing_text(choice)} ({choice.path})",
        "candidates": [],
        "notes": [],
    }
    return selection, [f"selection of train group {group}: {choice}"]


def selection_text(sel: Mapping[str, Any]) -> str:
    """How Table I's RL runs were chosen, in words."""
    group, source = sel["group"], str(sel["source"])
    if sel["alpha"] is not None:
        goals = "validation goals" if source.startswith("val-") else "training goals"
        return f"train group {group}, α = {sel['alpha']:g} chosen by train@{group} on {goals} ({source})"
    if source.startswith("missing"):
        return f"train group {group}: its selection is {source}"
    return f"train group {group} selected no α ({source})"


def method_matrices(
    data: ReportData, names: Sequence[str], by_goal: bool = False
) -> tuple[dict[str, GoalMatrix | None], list[Evaluation], list[str]]:
    """Per protocol, the rollouts x goals (chained protocols: x sequences; ``by_goal``: goals always, for
    per-goal figures) matrix of the usable evaluations among ``names``; and why some are not."""
    usable: list[Evaluation] = []
    missing: list[str] = []
    for name in names:
        ev = data.evaluation(name)
        if isinstance(ev, Missing):
            missing.append(str(ev))
        else:
            usable.append(ev)
    # One row per (evaluation, rollout seed): the bootstrap resamples training runs and rollout seeds alike.
    # Columns: goals; for a chained protocol whole sequences (a goal starts where the one before ended).
    matrices = {}
    for p in PROTOCOLS:
        rows: dict[str, list[tuple[int, float]]] = {}
        for ev in usable:
            for g in ev.protocols.get(p, ()):
                unit = sequence_unit(g.sequence) if p in CHAINED and not by_goal else g.episode
                rows.setdefault(f"{ev.name}#r{g.rollout_seed}", []).append((unit, g.rmse_m))
        matrices[p] = goal_matrix(rows)
    return matrices, usable, missing


def rollout_counts(x: GoalMatrix | None) -> dict[str, int]:
    """A cell's rows (``<evaluation>#r<rollout seed>``, :func:`method_matrices`) as ``n_runs`` (training
    runs or one deterministic policy) and ``n_rollout_seeds`` (rollout seeds each was scored under)."""
    if x is None:
        return {"n_runs": 0, "n_rollout_seeds": 0}
    pairs = [str(row).rsplit("#r", 1) for row in x.seeds]
    return {"n_runs": len({run for run, _ in pairs}), "n_rollout_seeds": len({seed for _, seed in pairs})}


def sequence_unit(sequence: str) -> int:
    """The column of a chained protocol's goal: its sequence's index (``paper`` and ``inversion`` 0,
    ``random_004`` 5), whatever the rollout seed (``_r<r>``)."""
    base = re.sub(r"_r\d+$", "", sequence)
    m = re.search(r"_(\d+)$", base)
    return int(m.group(1)) + 1 if m else 0


def _share_removed(x: GoalMatrix | None, nothing: GoalMatrix | None) -> float | None:
    if x is None or nothing is None:
        return None
    goals = [g for g in x.goals if g in nothing.goals]
    base = float(nothing.restrict(goals).values.mean()) if goals else 0.0
    return 1.0 - float(x.restrict(goals).values.mean()) / base if base > 0 else None


def _reachability(replays: list[Evaluation], matrices: Mapping[str, Mapping[str, GoalMatrix | None]]) -> dict[str, Any] | None:
    reach = replays[0].reachability if replays else None
    if not reach:
        return None
    unreachable = set(reach.get("unreachable") or [])
    per_protocol = {}
    for p in PROTOCOLS:
        if matrices["end_pose_replay"].get(p) is not None:
            episodes = sorted({g.episode for g in replays[0].protocols.get(p, ())})  # goals, not a chained protocol's sequences
            per_protocol[p] = {"n_goals": len(episodes), "n_unreachable": sum(g in unreachable for g in episodes)}
    keys = ("tol_m", "protocol", "n_goals", "n_reachable", "unreachable", "goals")
    return {**{k: reach.get(k) for k in keys}, "per_protocol": per_protocol}


def material_table(data: ReportData, material: str) -> dict[str, Any]:
    """Table I of one material (see the module docstring)."""
    cfg = data.cfg
    choice = data.rl_choice(material)
    names = method_runs(data, material, choice)
    selection, no_rl = rl_selection(data, material, choice)
    matrices: dict[str, dict[str, GoalMatrix | None]] = {}
    entry: dict[str, Any] = {
        "runs": {m: (n if m == "rl" else n[0]) for m, n in names.items()},
        "rl_selection": selection,
        "missing": {},
    }
    usable: dict[str, list[Evaluation]] = {}
    per_goal: dict[str, dict[str, GoalMatrix | None]] = {}
    for method in METHODS:
        matrices[method], usable[method], why = method_matrices(data, names[method])
        per_goal[method] = method_matrices(data, names[method], by_goal=True)[0]
        why = (no_rl if method == "rl" else []) + why
        if why:
            entry["missing"][method] = "; ".join(why)
    for method in METHODS:
        entry[method] = {}
        for p in PROTOCOLS:
            x = matrices[method][p]
            cell = cell_stats(x, cfg.n_bootstrap, cfg.bootstrap_seed)
            cell["share_of_do_nothing_removed"] = _share_removed(x, matrices["do_nothing"][p])
            cell["unit"] = "sequence" if p in CHAINED else "goal"  # the bootstrap's columns
            cell.update(rollout_counts(x))
            entry[method][p] = cell
    entry["rl_minus_baseline"] = {}
    for p in PROTOCOLS:
        rl, base = matrices["rl"][p], matrices["baseline"][p]
        if rl is None or base is None:
            entry["rl_minus_baseline"][p] = {"mean": None, "ci95": None, "n_goals": 0, "n_seeds": None}
        else:
            entry["rl_minus_baseline"][p] = paired_difference(rl, base, cfg.n_bootstrap, cfg.bootstrap_seed)
    entry["rliable"] = {
        # rliable's tasks are goals (a performance profile is a share of goals), in every protocol
        p: rliable_view({m: per_goal[m][p] for m in METHODS}, cfg.n_bootstrap, cfg.bootstrap_seed)
        for p in PROTOCOLS
    }
    entry["reachability"] = _reachability(usable["end_pose_replay"], matrices)
    stand_ins = {(s.get("episode"), s.get("stands_for")) for evs in usable.values() for ev in evs for s in ev.stand_ins}
    entry["stand_ins"] = [{"episode": k, "stands_for": c} for k, c in sorted(stand_ins, key=str)]
    order = ("runs", "rl_selection", *METHODS, "rl_minus_baseline", "rliable", "reachability", "stand_ins", "missing")
    return {k: entry[k] for k in order}


def table1(data: ReportData) -> dict[str, Any]:
    """Table I as JSON, per material of ``report.rl_groups``."""
    return {material: material_table(data, material) for material in data.cfg.rl_groups}


def ci_text(cell: Mapping[str, Any] | None, digits: int = 3) -> str:
    """``0.050 [0.041, 0.060]``, or "missing"."""
    if not cell or cell.get("mean") is None:
        return "missing"
    ci = cell.get("ci95")
    return f"{cell['mean']:.{digits}f}" + (f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]" if ci else "")


def cell_text(cell: Mapping[str, Any] | None) -> str:
    """A method's cell: mean [CI], the share of the do-nothing error it removes, seeds x goals."""
    text = ci_text(cell)
    if text == "missing" or cell is None:
        return text
    share = cell.get("share_of_do_nothing_removed")
    removed = "" if share is None else f", removes {100 * share:.0f}%"
    unit = str(cell.get("unit", "goal"))
    return f"{text} ({plural(cell['n_seeds'], 'rollout')} × {plural(cell['n_goals'], unit)}{removed})"


def plural(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


TABLE1_HEADER = ("method", *PROTOCOLS)


def table1_rows(e: Mapping[str, Any]) -> list[list[str]]:
    """One material's rows: each method, then RL - baseline."""
    rows = []
    for method in METHODS:
        label = METHOD_LABELS[method]
        if method == "rl":
            sel = e["rl_selection"]
            ratio = "" if sel["ratio"] is None else f"{sel['ratio']:g}x, "
            alpha = "no α" if sel["alpha"] is None else f"α={sel['alpha']:g}"
            label += f" ({ratio}{alpha}, {plural(len(sel['runs']), 'seed')})"
        rows.append([label, *(NOT_RUN if not_run(e, method, p) else cell_text(e[method].get(p)) for p in PROTOCOLS)])
    pair = ("rl", "baseline")
    rows.append(
        [
            "RL − baseline (paired)",
            *(NOT_RUN if any(not_run(e, m, p) for m in pair) else ci_text(e["rl_minus_baseline"].get(p)) for p in PROTOCOLS),
        ]
    )
    return rows


NOT_RUN = "—"  # a method whose evaluations are there but do not run this protocol (replay, the planner: from_source only)


def not_run(e: Mapping[str, Any], method: str, protocol: str) -> bool:
    """The method's evaluations were read (not missing) but have no goal of ``protocol``."""
    cell = (e.get(method) or {}).get(protocol)
    return method not in (e.get("missing") or {}) and (not cell or not cell.get("n_goals"))


RLIABLE_NOTE = (
    "rliable (second view): IQM of RMSE (m) [95% stratified bootstrap CI: runs resampled within each goal] "
    "(runs × goals; one run has nothing to resample); P(RL better): the probability that an RL run's RMSE "
    "is below the baseline's on a goal, averaged over their common goals [95% CI] (0.5: no difference)."
)


def rliable_text(d: Mapping[str, Any] | None, digits: int, interval: bool = True) -> str:
    """``0.021 [0.017, 0.026]`` of an IQM or P(improvement) entry (``interval``: with its CI), or "missing"."""
    if not d or d.get("value") is None:
        return "missing"
    ci = d.get("ci95")
    bounds = f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]" if interval and ci and None not in ci else ""
    return f"{d['value']:.{digits}f}{bounds}"


def rliable_rows(e: Mapping[str, Any]) -> list[list[str]]:
    """One material's rliable rows: each method's IQM, then P(RL better than the baseline); header TABLE1_HEADER."""
    view = e.get("rliable") or {}
    rows = []
    for method in METHODS:
        cells = []
        for p in PROTOCOLS:
            d = ((view.get(p) or {}).get("iqm") or {}).get(method)
            if not d and not_run(e, method, p):
                cells.append(NOT_RUN)
            elif not d:
                cells.append(rliable_text(d, 3))
            elif d["n_runs"] == 1:  # nothing to resample: the interval is the point
                cells.append(rliable_text(d, 3, interval=False) + f" (1 run × {plural(d['n_goals'], 'goal')}, no interval)")
            else:
                cells.append(rliable_text(d, 3) + f" ({d['n_runs']} runs × {plural(d['n_goals'], 'goal')})")
        rows.append([f"{METHOD_LABELS[method]} IQM", *cells])
    pair = [((view.get(p) or {}).get("probability_of_improvement") or {}).get("rl_vs_baseline") for p in PROTOCOLS]
    rows.append(
        [
            "P(RL better than baseline)",
            *(
                NOT_RUN if any(not_run(e, m, p) for m in ("rl", "baseline")) else rliable_text(d, 2)
                for d, p in zip(pair, PROTOCOLS, strict=True)
            ),
        ]
    )
    return rows


def reachability_text(e: Mapping[str, Any]) -> str:
    reach = e.get("reachability")
    if not reach:
        return "reachability: missing (no end-pose-replay evaluation)"
    per = ", ".join(f"{p} {v['n_unreachable']}/{v['n_goals']}" for p, v in reach["per_protocol"].items())
    return (
        f"reachability ({reach['protocol']} protocol, end-pose replay within {reach['tol_m']} m): "
        f"{reach['n_reachable']}/{reach['n_goals']} goals reachable; unreachable per protocol: {per or 'n/a'}"
    )


def render_table1_md(table: Mapping[str, Any], mode: str) -> str:
    """Table I as Markdown, one block per material, with the reasons of missing entries."""
    lines = [
        f"# Table I ({mode} evaluation)",
        "",
        "RMSE (m): mean [95% bootstrap CI over rollouts (training run × rollout seed) × goals, or whole sequences for the chained paper, inversion and random] (rollouts × columns, share of the do-nothing error removed).",
        "RL − baseline: mean paired difference per goal with its 95% CI (below 0: RL is better).",
    ]
    for material, e in table.items():
        sel = e["rl_selection"]
        lines += [
            "",
            f"## {material}",
            "",
            f"RL runs: {', '.join(sel['runs']) or 'none'} ({selection_text(sel)})",
            "",
            "| " + " | ".join(TABLE1_HEADER) + " |",
            "|" + "---|" * len(TABLE1_HEADER),
            *("| " + " | ".join(row) + " |" for row in table1_rows(e)),
            "",
            reachability_text(e),
        ]
        if e.get("stand_ins"):
            lines.append("stand-ins: " + ", ".join(f"episode {s['episode']} for {s['stands_for']}" for s in e["stand_ins"]))
        if e.get("rliable"):
            lines += [
                "",
                RLIABLE_NOTE,
                "",
                "| " + " | ".join(TABLE1_HEADER) + " |",
                "|" + "---|" * len(TABLE1_HEADER),
                *("| " + " | ".join(row) + " |" for row in rliable_rows(e)),
            ]
        missing = [f"- {material} {method}: {why}" for method, why in e["missing"].items()]
        if missing:
            lines += ["", "Missing:", *missing]
        if sel["notes"]:
            lines += ["", "Notes:", *(f"- {material} rl: {n}" for n in sel["notes"])]
    return "\n".join(lines) + "\n"
