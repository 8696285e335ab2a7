"""Layers without cycles (issue 17).

The import graph of services/, schemas/ and replay/ is built from the source with ast: every import
statement, at module level or inside a function, resolved to the module it names. Modules may not
import each other in a cycle. Between packages (services/<name>, with services/<module>.py, schemas
and replay each one package), the cycles that remain are listed below as the imports that close
them; the list must shrink to empty. Also: no function outside tests/ is longer than 80 lines, but
the ones listed.

Both lists are checked both ways: a cycle or a long function not listed fails, and so does a listed
one that is gone, so that the lists are pruned as the work goes on.
"""
from __future__ import annotations

import ast
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("services", "schemas", "replay")

# Each entry (importer, imported) is an import that closes a cycle between packages; issue 17 emptied it
# (each dialog kind's modules moved into its skill, the shared ones into models, learners and search).
KNOWN_PACKAGE_CYCLES: set[tuple[str, str]] = set()

MAX_FUNCTION_LINES = 80
# Each entry "path::function" is a function longer than MAX_FUNCTION_LINES; issue 17 emptied it (the last ones
# split: the gateway's create_app, the experiments' run_cli, and the adversary and reliability benches').
KNOWN_LONG_FUNCTIONS: set[str] = set()


def module_files() -> dict[str, Path]:
    """Dotted module name -> its file, for every module of PACKAGES."""
    found = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def imported(tree: ast.AST, module: str, is_package: bool, modules: set[str]) -> set[str]:
    """The modules of `modules` that the statements of `tree` import (wherever they are)."""
    def resolve(name: str) -> str | None:  # a name's longest prefix that is a module
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None
    here = module if is_package else module.rpartition(".")[0]
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package `level - 1` above this module's
                anchor = here.split(".")[:len(here.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            names += [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
    return {target for target in map(resolve, names) if target and target != module}


def module_graph() -> dict[str, set[str]]:
    files = module_files()
    return {module: imported(ast.parse(path.read_text()), module, path.name == "__init__.py", set(files))
            for module, path in files.items()}


def package_of(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "services" else parts[0]


def package_graph(modules: dict[str, set[str]]) -> dict[str, set[str]]:
    packages: dict[str, set[str]] = {}
    for module, targets in modules.items():
        packages.setdefault(package_of(module), set()).update(
            package_of(target) for target in targets if package_of(target) != package_of(module))
    return packages


def cycle_in(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph (its nodes, the first repeated at the end), or None."""
    try:
        TopologicalSorter(graph).prepare()
    except CycleError as error:
        return list(reversed(error.args[1]))  # graphlib lists a cycle against the direction of the imports
    return None


def strongly_connected(graph: dict[str, set[str]]) -> list[set[str]]:
    """The groups of two or more nodes that import each other, directly or not."""
    nodes = sorted(graph.keys() | {t for targets in graph.values() for t in targets})
    index = {node: i for i, node in enumerate(nodes)}
    edges = [(index[a], index[b]) for a, targets in graph.items() for b in targets]
    rows, cols = zip(*edges) if edges else ((), ())
    matrix = csr_matrix((np.ones(len(edges)), (rows, cols)), shape=(len(nodes), len(nodes)))
    _, labels = connected_components(matrix, directed=True, connection="strong")
    groups: dict[int, set[str]] = {}
    for node, label in zip(nodes, labels):
        groups.setdefault(label, set()).add(node)
    return [group for group in groups.values() if len(group) > 1]


def reaches(graph: dict[str, set[str]], start: str, goal: str) -> bool:
    seen, todo = set(), [start]
    while todo:
        node = todo.pop()
        if node == goal:
            return True
        if node not in seen:
            seen.add(node)
            todo += graph.get(node, ())
    return False


def test_no_module_imports_itself_through_others():
    graph = module_graph()
    assert "services.cli" in graph and len(graph) > 100  # the graph was found at all
    cycle = cycle_in(graph)
    assert cycle is None, f"import cycle between modules: {' -> '.join(cycle)}"


def test_nothing_but_the_entry_point_imports_the_cli():
    importers = sorted(module for module, targets in module_graph().items() if "services.cli" in targets)
    assert importers == [], f"services.cli is imported by {importers}"


def test_packages_have_no_cycle_but_the_known_ones():
    packages = package_graph(module_graph())
    without_known = {p: {t for t in targets if (p, t) not in KNOWN_PACKAGE_CYCLES} for p, targets in packages.items()}
    cycle = cycle_in(without_known)
    assert cycle is None, f"a new import cycle between packages: {' -> '.join(cycle)}"
    known_members = {p for edge in KNOWN_PACKAGE_CYCLES for p in edge}
    for group in strongly_connected(packages):  # a new package drawn into the known cycles
        assert group <= known_members, f"packages in an import cycle: {sorted(group - known_members)} with {sorted(group)}"
    gone = sorted((a, b) for a, b in KNOWN_PACKAGE_CYCLES if b not in packages.get(a, ()) or not reaches(packages, b, a))
    assert not gone, f"no longer a cycle, remove from KNOWN_PACKAGE_CYCLES: {gone}"


def python_files_outside_tests() -> list[Path]:
    found = []
    for top in sorted(ROOT.iterdir()):
        if top.name in ("tests", "runs", "build") or top.name.startswith(".") or top.is_symlink():
            continue
        found += [top] if top.suffix == ".py" else sorted(top.rglob("*.py")) if top.is_dir() else []
    return found


def long_functions() -> dict[str, int]:
    """path::qualified name -> lines, for every function outside tests/ longer than MAX_FUNCTION_LINES."""
    found = {}

    def visit(node: ast.AST, path: Path, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                visit(child, path, prefix)
                continue
            lines = child.end_lineno - child.lineno + 1
            if not isinstance(child, ast.ClassDef) and lines > MAX_FUNCTION_LINES:
                found[f"{path.relative_to(ROOT)}::{prefix}{child.name}"] = lines
            visit(child, path, f"{prefix}{child.name}.")
    for path in python_files_outside_tests():
        visit(ast.parse(path.read_text()), path, "")
    return found


def test_no_function_outside_the_tests_is_longer_than_80_lines_but_the_known_ones():
    found = long_functions()
    new = {name: lines for name, lines in found.items() if name not in KNOWN_LONG_FUNCTIONS}
    assert not new, f"functions longer than {MAX_FUNCTION_LINES} lines: {new}"
    gone = sorted(KNOWN_LONG_FUNCTIONS - found.keys())
    assert not gone, f"no longer than {MAX_FUNCTION_LINES} lines (or gone), remove from KNOWN_LONG_FUNCTIONS: {gone}"
