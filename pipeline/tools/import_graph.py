"""The import graph of ``pipeline/`` and ``stages/``, derived with ``ast``: what each DVC stage's
command imports, transitively (its code deps in dvc.yaml, written by ``scripts/dvc_deps.py`` and
checked by tests/test_structure.py), and whether the library has an import cycle (annotation-only
``TYPE_CHECKING`` imports count there)."""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
ROOTS = ("pipeline", "stages")
CODE_DIRS = tuple(REPO / r for r in ROOTS)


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
def direct_imports(path: Path, runtime: bool = True) -> frozenset[str]:
    """Modules of ours that ``path`` imports anywhere (top level or inside functions). ``runtime``
    leaves out ``if TYPE_CHECKING:`` bodies (they never run: not a DVC dep); the cycle check
    counts them (an annotation-only import is still a dependency between two modules)."""
    tree = ast.parse(path.read_text(), str(path))
    own = module_name(path)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]
    names: set[str] = set()
    for node in _runtime_nodes(tree) if runtime else ast.walk(tree):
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


def edges(path: Path, with_parents: bool, runtime: bool = True) -> set[Path]:
    """Files ``path`` makes Python execute. ``with_parents`` adds the packages' ``__init__``
    that importing a submodule runs (left out for cycle detection inside one package)."""
    own = module_name(path)
    out = set()
    for name in direct_imports(path, runtime):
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
    graph = {
        p: {q for q in edges(p, with_parents=False, runtime=False) if q.is_relative_to(REPO / "pipeline")}
        for p in pipeline_modules()
    }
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
        if path is None:
            raise ValueError(f"cmd runs {name}, which is not a module of this repo")
        files |= closure(path)
    files |= {d for f in files for d in data_files(f)}
    # An empty package __init__ runs no code: listing it would only add noise.
    return {
        f
        for f in files
        if any(f.is_relative_to(d) for d in CODE_DIRS) and not (f.name == "__init__.py" and f.stat().st_size == 0)
    }
