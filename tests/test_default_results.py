"""The default run's recorded Table I (docs/figures/table1_default.json, the copy of its
reports/table1.json) says what issue 25 requires of it, and the README quotes it.

Fast and in-process: this reads the recorded results, it does not produce them (the default
`dvc repro` takes about an hour; docs/benchmarks.md).

* on `from_source`, the simulator planner's mean is at most every other policy's, per material
  (it knows the true physics: the ceiling of this command interface);
* every policy on `from_source` lies between the planner and doing nothing;
* the README's planner and RL − baseline cells are the recorded ones.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
RECORDED = REPO / "docs/figures/table1_default.json"
FROM_SOURCE = "from_source"


def recorded() -> dict[str, Any]:
    return json.loads(RECORDED.read_text())


def from_source_means(entry: dict[str, Any]) -> dict[str, float]:
    return {
        method: float(cells[FROM_SOURCE]["mean"])
        for method, cells in entry.items()
        if isinstance(cells, dict) and isinstance(cells.get(FROM_SOURCE), dict) and "mean" in cells[FROM_SOURCE]
        if method not in ("rl_minus_baseline", "rliable")
    }


@pytest.mark.parametrize("material", ["soft", "elastic"])
def test_the_planner_bounds_every_policy_on_from_source(material: str) -> None:
    means = from_source_means(recorded()[material])
    assert {"sim_planner", "replay", "baseline", "do_nothing", "rl"} <= set(means), sorted(means)
    for method, mean in means.items():
        assert means["sim_planner"] <= mean + 1e-12, (material, method, means)
        assert mean <= means["do_nothing"] + 1e-12, (material, method, means)


def test_the_readme_quotes_the_recorded_from_source_cells() -> None:
    readme = (REPO / "README.md").read_text()
    for material, entry in recorded().items():
        row = next(line for line in readme.splitlines() if re.match(rf"\|\s*{material}\s*\|\s*sim planner", line))
        assert f"{entry['sim_planner'][FROM_SOURCE]['mean']:.4f}" in row, row
        diff = entry["rl_minus_baseline"][FROM_SOURCE]["mean"]
        row = next(line for line in readme.splitlines() if re.match(rf"\|\s*{material}\s*\|\s*\*\*RL − baseline", line))
        assert f"{diff:+.3f}".replace("-", "−") in row, row
