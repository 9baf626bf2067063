"""The code's shape, derived from the code: the import graph of ``pipeline/``
has no cycle, and every DVC stage lists as deps exactly the ``pipeline/`` and
``stages/`` files its command imports, transitively (plus the data files those
modules read next to themselves). Computed with ``ast``, never a hand list, so
a new import that dvc.yaml does not know about fails here instead of leaving a
stage that a code change does not rerun."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.tools.import_graph import (
    dep_paths,
    direct_imports,
    find_cycle,
    pipeline_modules,
    required_deps,
    stage_bodies,
)

REPO = Path(__file__).resolve().parents[1]
MAX_MODULE_LINES = 650  # issue 9's guide: "none is over about 600 lines"


def test_pipeline_import_graph_has_no_cycle() -> None:
    assert find_cycle() is None, f"import cycle inside pipeline/: {' -> '.join(find_cycle() or [])}"


def test_cycle_finder_finds_a_planted_cycle(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The checker itself can fail: two modules importing each other form a cycle."""
    a = REPO / "pipeline" / "_cycle_probe_a.py"
    b = REPO / "pipeline" / "_cycle_probe_b.py"
    try:
        a.write_text("from pipeline import _cycle_probe_b\n")
        b.write_text("def f():\n    from pipeline._cycle_probe_a import x\n")
        direct_imports.cache_clear()
        cycle = find_cycle()
        assert cycle is not None and {"pipeline._cycle_probe_a", "pipeline._cycle_probe_b"} <= set(cycle)
    finally:
        a.unlink(missing_ok=True)
        b.unlink(missing_ok=True)
        direct_imports.cache_clear()


@pytest.mark.parametrize("stage", sorted(stage_bodies()))
def test_stage_deps_are_exactly_its_imports(stage: str) -> None:
    body = stage_bodies()[stage]
    listed = dep_paths(body)
    covered: set[Path] = set()
    code_deps = []
    for dep in listed:
        path = REPO / dep
        if path.is_relative_to(REPO / "pipeline") or path.is_relative_to(REPO / "stages"):
            code_deps.append(dep)
            covered |= set(path.rglob("*")) if path.is_dir() else {path}
    required = required_deps(body)
    missing = sorted(str(p.relative_to(REPO)) for p in required - covered)
    assert not missing, f"{stage}: dvc.yaml deps miss imported code {missing} (python scripts/dvc_deps.py)"
    unused = [d for d in code_deps if not ({REPO / d} | set((REPO / d).rglob("*"))) & required]
    assert not unused, f"{stage}: dvc.yaml lists code its command never imports: {unused} (python scripts/dvc_deps.py)"


def test_deps_check_sees_transitive_imports() -> None:
    """Spot check of the derivation: evaluation is scored by the MCAP reader in pipeline/rawlog/contract.py,
    two imports away from the stage script."""
    body = stage_bodies()["evaluate_sim"]
    assert REPO / "pipeline" / "rawlog" / "contract.py" in required_deps(body)
    assert REPO / "pipeline" / "rawlog" / "ros2_msgdefs.json" in required_deps(body)


@pytest.mark.parametrize("path", pipeline_modules(), ids=lambda p: str(p.relative_to(REPO)))
def test_modules_stay_small(path: Path) -> None:
    n = len(path.read_text().splitlines())
    assert n <= MAX_MODULE_LINES, f"{path.relative_to(REPO)} has {n} lines: split it by concept"


def test_dvc_reads_its_lock_with_the_c_yaml_parser() -> None:
    """dvc parses dvc.lock with ruamel's safe loader, which falls back to pure Python without
    ruamel.yaml.clib: a no-op `dvc repro` of the default pipeline then takes about twice as long."""
    from ruamel.yaml import YAML

    yaml = YAML(typ="safe")
    assert yaml.Parser.__module__.startswith("ruamel.yaml.clib"), yaml.Parser
    assert yaml.load("a: [1, 2]") == {"a": [1, 2]}
