"""The import rules of docs/design.md, read from the source with ast (nothing is imported):

- tasks/ imports nothing of ours but tasks/;
- policies/ never imports benchmark/ or training/;
- benchmark/ never imports training/ (an evaluation never depends on training code or datasets), except
  that the command line's `collect` and `train` sub-commands import it inside their functions, and
  benchmark/report/ never imports benchmark/run/ (a report needs only summaries);
- no import cycles between our modules at import time (imports inside functions, made when they run,
  and those under TYPE_CHECKING are left out of the cycle check).
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OURS = ("tasks", "policies", "benchmark", "training")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(imported module, at import time?) for every import of ours in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[tuple[str, bool]] = []

    def visit(node: ast.AST, top_level: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                visit(child, False)
                continue
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                visit(child, False)
                continue
            names: list[str] = []
            if isinstance(child, ast.Import):
                names = [alias.name for alias in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    anchor = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                names = [base] + [f"{base}.{alias.name}" for alias in child.names]
            for name in names:
                if name.split(".")[0] in OURS:
                    found.append((name, top_level))
            visit(child, top_level)

    visit(tree, True)
    return found


FILES = sorted(p for root in OURS if (REPO / root).is_dir() for p in (REPO / root).rglob("*.py"))
MODULES = {_module_name(p) for p in FILES}


def _is(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(REPO)))
def test_import_rules(path: Path) -> None:
    module = _module_name(path)
    for name, top_level in _imports(path):
        if _is(module, "tasks"):
            assert _is(name, "tasks"), f"{module} imports {name}: tasks/ imports nothing of ours"
        if _is(module, "policies"):
            assert not _is(name, "benchmark") and not _is(name, "training"), f"{module} imports {name}"
        if _is(module, "benchmark") and not (module == "benchmark.cli" and not top_level):
            assert not _is(name, "training"), f"{module} imports {name}: the harness never imports training"
        if _is(module, "benchmark.report"):
            assert not _is(name, "benchmark.run"), f"{module} imports {name}: a report needs only summaries"


def test_no_import_cycles() -> None:
    graph: dict[str, set[str]] = {}
    for path in FILES:
        targets = set()
        for name, top_level in _imports(path):
            # "from a.b import c": c may be a module (a.b.c) or a name in a.b.
            while name and name not in MODULES:
                name = name.rpartition(".")[0]
            if top_level and name and name != _module_name(path):
                targets.add(name)
        graph[_module_name(path)] = targets
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for target in sorted(graph.get(node, ())):
            if state.get(target) == 1:
                cycle = stack[stack.index(target):] + [target]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if target not in state:
                visit(target)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
