"""The packages' layering (``app/__init__.py`` states it): a module imports only from its
own package or from a lower one, packages of one rank never import each other, no two
modules import each other (even inside a function), and the house stays readable:
no folder of more than 15 modules, no module over 800 lines that does not say why."""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("analysis", "hardware", "app")

# Lowest first. A module belongs to the longest package here that holds it.
RANKS: dict[str, int] = {
    "analysis": 0,
    "hardware": 1,
    "app": 2,
    "app.bench": 2,
    "app.classifiers": 3,
    "app.recording": 4,
    "app.experiments": 5,
    "app.console.access": 5,
    "app.experiments.sweep": 6,
    "app.console": 7,
    "app.cli": 8,
}
MAX_MODULES_PER_FOLDER = 15
LONG_MODULE_LINES = 800
LONG_MODULE_REASON = "One module because"


def module_files() -> dict[str, Path]:
    """Every module of the three packages by dotted name (a package by its own name)."""
    found = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


def imports_of(name: str, path: Path, modules: Iterable[str]) -> set[str]:
    """The modules of ours ``name`` imports anywhere in its file (at the top, inside a
    function, under ``TYPE_CHECKING``): ``from a.b import c`` counts as ``a.b.c`` when
    that is a module, else as ``a.b``."""
    known = set(modules)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join([*base, *([node.module] if node.module else [])])
            else:
                source = node.module or ""
            targets = [
                f"{source}.{alias.name}" if f"{source}.{alias.name}" in known else source
                for alias in node.names
            ]
        else:
            continue
        found.update(t for t in targets if t in known and t != name)
    return found


def layer_of(module: str) -> str:
    """The package of ``RANKS`` that holds ``module``."""
    candidates = [p for p in RANKS if module == p or module.startswith(p + ".")]
    if not candidates:
        raise AssertionError(f"{module} is in no package of the layering: add it to RANKS")
    return max(candidates, key=len)


def layering_violations(graph: Mapping[str, set[str]]) -> list[str]:
    """Each import that goes up, or sideways to another package of the same rank."""
    problems = []
    for module, targets in sorted(graph.items()):
        mine = layer_of(module)
        for target in sorted(targets):
            theirs = layer_of(target)
            if theirs == mine or RANKS[theirs] < RANKS[mine]:
                continue
            way = "up" if RANKS[theirs] > RANKS[mine] else "sideways"
            problems.append(f"{module} ({mine}) imports {target} ({theirs}): {way}")
    return problems


def import_cycles(graph: Mapping[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in graph.get(node, ()):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            group = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                group.append(top)
                if top == node:
                    break
            if len(group) > 1:
                cycles.append(sorted(group))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return cycles


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    files = module_files()
    return {name: imports_of(name, path, files) for name, path in files.items()}


def test_no_module_imports_from_a_package_above_or_beside_its_own(graph):
    assert layering_violations(graph) == []


def test_no_two_modules_import_each_other(graph):
    assert import_cycles(graph) == []


def test_the_checks_catch_an_upward_import_a_sideways_one_and_a_cycle():
    bad = {
        "app.bench.build": {"app.recording.session"},  # up
        "app.experiments.report": {"app.console.access.keys"},  # sideways: both rank 5
        "app.recording.session": {"app.recording.jobs"},
        "app.recording.jobs": {"app.recording.session"},
    }
    problems = layering_violations(bad)
    assert problems == [
        "app.bench.build (app.bench) imports app.recording.session (app.recording): up",
        "app.experiments.report (app.experiments) imports app.console.access.keys "
        "(app.console.access): sideways",
    ]
    assert import_cycles(bad) == [["app.recording.jobs", "app.recording.session"]]


def test_a_lazy_import_inside_a_function_counts(tmp_path):
    module = tmp_path / "scan.py"
    module.write_text("def run():\n    from app.console.app import open_console\n")
    known = {"app.recording.scan", "app.console.app"}
    assert imports_of("app.recording.scan", module, known) == {"app.console.app"}


def test_every_folder_holds_at_most_15_modules():
    crowded = {}
    for package in PACKAGES:
        for folder in [ROOT / package, *(ROOT / package).rglob("*/")]:
            modules = [p for p in folder.glob("*.py") if p.name != "__init__.py"]
            if len(modules) > MAX_MODULES_PER_FOLDER:
                crowded[str(folder.relative_to(ROOT))] = len(modules)
    assert crowded == {}


def test_a_module_over_800_lines_says_why_it_is_one_piece():
    unexplained = []
    for path in module_files().values():
        if len(path.read_text().splitlines()) <= LONG_MODULE_LINES:
            continue
        docstring = ast.get_docstring(ast.parse(path.read_text())) or ""
        if LONG_MODULE_REASON not in docstring:
            unexplained.append(str(path.relative_to(ROOT)))
    assert unexplained == []
