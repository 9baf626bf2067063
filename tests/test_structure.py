"""The code's shape, derived from the code: the import graph of ``pipeline/``
has no cycle, and every DVC stage lists as deps exactly the ``pipeline/`` and
``stages/`` files its command imports, transitively (plus the data files those
modules read next to themselves). Computed with ``ast``, never a hand list, so
a new import that dvc.yaml does not know about fails here instead of leaving a
stage that a code change does not rerun."""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
ROOTS = ("pipeline", "stages")
CODE_DIRS = tuple(REPO / r for r in ROOTS)
MAX_MODULE_LINES = 650  # issue 9's guide: "none is over about 600 lines"


def module_path(name: str) -> Path | None:
    """The file that ``import name`` executes, if it is ours."""
    if name.split(".")[0] not in ROOTS:
        return None
    base = REPO.joinpath(*name.split("."))
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    return None


def module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _parents(name: str) -> Iterator[str]:
    parts = name.split(".")
    for i in range(1, len(parts)):
        yield ".".join(parts[:i])


def _is_type_checking(node: ast.AST) -> bool:
    test = node.test if isinstance(node, ast.If) else None
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _runtime_nodes(tree: ast.AST) -> Iterator[ast.AST]:
    """Every node except the bodies of ``if TYPE_CHECKING:`` (imports for annotations only never run)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        if _is_type_checking(node):
            todo.extend(node.orelse)  # type: ignore[attr-defined]
            continue
        todo.extend(ast.iter_child_nodes(node))


@cache
def direct_imports(path: Path) -> frozenset[str]:
    """Modules of ours that ``path`` imports anywhere (top level or inside functions)."""
    tree = ast.parse(path.read_text(), str(path))
    own = module_name(path)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]
    names: set[str] = set()
    for node in _runtime_nodes(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([node.module] if node.module else [])])
            else:
                base = node.module or ""
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)  # ``from pkg import submodule``
    return frozenset(n for n in names if module_path(n) is not None)


def edges(path: Path, with_parents: bool) -> set[Path]:
    """Files ``path`` makes Python execute. ``with_parents`` adds the packages' ``__init__``
    that importing a submodule runs (left out for cycle detection inside one package)."""
    own = module_name(path)
    out = set()
    for name in direct_imports(path):
        out.add(module_path(name))
        if with_parents:
            out.update(module_path(p) for p in _parents(name) if module_path(p) is not None)
        else:
            out.update(module_path(p) for p in _parents(name) if module_path(p) is not None and not own.startswith(p + "."))
    out.discard(None)
    out.discard(path)
    return out  # type: ignore[return-value]


def closure(start: Path) -> set[Path]:
    seen: set[Path] = set()
    todo = [start, *(module_path(p) for p in _parents(module_name(start)))]
    while todo:
        path = todo.pop()
        if path is None or path in seen:
            continue
        seen.add(path)
        todo.extend(edges(path, with_parents=True))
    return seen


def data_files(path: Path) -> set[Path]:
    """Non-Python files next to a module that it names in a string literal (e.g. ros2_msgdefs.json)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if (
            isinstance(node, ast.Constant)
            and isinstance(node.value, str)
            and re.fullmatch(r"[\w.-]+\.(json|yaml|txt)", node.value)
        ):
            candidate = path.parent / node.value
            if candidate.is_file():
                out.add(candidate)
    return out


def pipeline_modules() -> list[Path]:
    return sorted((REPO / "pipeline").rglob("*.py"))


def find_cycle() -> list[str] | None:
    graph = {p: {q for q in edges(p, with_parents=False) if q.is_relative_to(REPO / "pipeline")} for p in pipeline_modules()}
    state: dict[Path, int] = {}
    stack: list[Path] = []

    def visit(node: Path) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                loop = stack[stack.index(nxt) :] + [nxt]
                return [module_name(p) for p in loop]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in graph:
        if node not in state and (found := visit(node)):
            return found
    return None


def stage_bodies() -> dict[str, dict]:
    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    return {name: body.get("do", body) for name, body in stages.items()}


def dep_paths(body: dict) -> list[str]:
    return [d if isinstance(d, str) else next(iter(d)) for d in body.get("deps", [])]


def required_deps(body: dict) -> set[Path]:
    modules = re.findall(r"python -m ([\w.]+)", body["cmd"])
    assert modules, f"no `python -m` module in cmd {body['cmd']!r}"
    files: set[Path] = set()
    for name in modules:
        path = module_path(name)
        assert path is not None, f"cmd runs {name}, which is not a module of this repo"
        files |= closure(path)
    files |= {d for f in files for d in data_files(f)}
    # An empty package __init__ runs no code: listing it would only add noise.
    return {
        f
        for f in files
        if any(f.is_relative_to(d) for d in CODE_DIRS) and not (f.name == "__init__.py" and f.stat().st_size == 0)
    }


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
    """Spot check of the derivation: evaluation is scored by the MCAP reader in pipeline/logs.py,
    two imports away from the stage script."""
    body = stage_bodies()["evaluate_sim"]
    assert REPO / "pipeline" / "logs.py" in required_deps(body)
    assert REPO / "pipeline" / "ros2_msgdefs.json" in required_deps(body)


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
