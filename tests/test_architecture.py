"""The package architecture: twin ← patients ← app, no import cycles, routes independent.

The import graph is built by grimp (import-linter's engine) from the source, lazy
function-level imports included. Imports under ``if TYPE_CHECKING:`` never run and are left
out of the cycle rule for twin/ (see ``[tool.importlinter]`` in pyproject.toml); patients/
and app/ are held to the stricter rule that counts them too. The same contracts run as
``lint-imports``.
"""

from __future__ import annotations

import functools
import importlib.util
import subprocess
import sys
import textwrap
from pathlib import Path

import grimp
import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("twin", "patients", "app")


def test_the_graph_is_of_this_checkout() -> None:
    for package in PACKAGES:
        spec = importlib.util.find_spec(package)
        assert spec is not None and spec.origin is not None, package
        assert Path(spec.origin).resolve().is_relative_to(REPO), (
            f"{package} imports from {spec.origin}, not from {REPO}: run with PYTHONPATH={REPO}"
        )


@functools.cache
def _graph(exclude_type_checking_imports: bool = True) -> grimp.ImportGraph:
    return grimp.build_graph(*PACKAGES, exclude_type_checking_imports=exclude_type_checking_imports)


def import_cycles(graph: grimp.ImportGraph, modules: set[str] | None = None) -> list[list[str]]:
    """Strongly connected groups (> 1 module) of the import graph among ``modules``.

    Args:
        graph: A grimp import graph.
        modules: Modules to consider (all of the graph's if omitted).

    Returns:
        Each cycle as a sorted module list, with no order among the cycles.
    """
    nodes = set(graph.modules) if modules is None else set(modules)
    edges = {m: sorted(graph.find_modules_directly_imported_by(m) & nodes) for m in nodes}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(node: str) -> None:  # Tarjan's algorithm
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in edges[node]:
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            group = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.append(member)
                if member == node:
                    break
            if len(group) > 1:
                cycles.append(sorted(group))

    for node in sorted(nodes):
        if node not in index:
            visit(node)
    return cycles


def _describe(graph: grimp.ImportGraph, cycle: list[str]) -> str:
    lines = [" ↔ ".join(cycle)]
    for importer in cycle:
        for imported in sorted(graph.find_modules_directly_imported_by(importer) & set(cycle)):
            for detail in graph.get_import_details(importer=importer, imported=imported):
                lines.append(
                    f"  {importer} → {imported} (line {detail['line_number']}: "
                    f"{detail['line_contents']})"
                )
    return "\n".join(lines)


def _modules_of(graph: grimp.ImportGraph, package: str) -> set[str]:
    return {package} | graph.find_descendants(package)


@pytest.mark.parametrize(
    ("importer", "imported"),
    [("twin", "patients"), ("twin", "app"), ("patients", "app")],
)
def test_no_import_runs_back_up_the_layers(importer: str, imported: str) -> None:
    graph = _graph(exclude_type_checking_imports=False)
    chains = graph.find_shortest_chains(importer=importer, imported=imported, as_packages=True)
    assert not chains, f"{importer} must not import {imported}: " + "; ".join(
        " → ".join(chain) for chain in sorted(chains)
    )


def test_no_import_cycles_among_the_modules() -> None:
    graph = _graph()
    cycles = import_cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(_describe(graph, c) for c in cycles)


@pytest.mark.parametrize("package", ["patients", "app"])
def test_no_cycles_even_through_annotation_only_imports(package: str) -> None:
    graph = _graph(exclude_type_checking_imports=False)
    cycles = import_cycles(graph, _modules_of(graph, package))
    assert not cycles, "import cycles:\n" + "\n".join(_describe(graph, c) for c in cycles)


def test_route_modules_import_no_other_route_module() -> None:
    graph = _graph(exclude_type_checking_imports=False)
    routes = sorted(graph.find_children("app.api.routes"))
    assert len(routes) >= 5, routes  # the check would pass vacuously on a renamed package
    offenders = [
        f"{a} → {b}"
        for a in routes
        for b in sorted(graph.find_modules_directly_imported_by(a) & set(routes))
    ]
    assert not offenders, "move shared helpers out of app/api/routes/: " + ", ".join(offenders)


def test_only_the_app_factory_imports_the_http_layer() -> None:
    graph = _graph(exclude_type_checking_imports=False)
    http = _modules_of(graph, "app.api")
    importers = sorted(
        module
        for module in set(graph.modules) - http
        if graph.find_modules_directly_imported_by(module) & http
    )
    assert importers == ["app.main"], (
        "only app.main mounts the routes; services, the CLI and the live mirror use "
        f"app.core / app.planning / app.plans_common instead: {importers}"
    )


def _write_package(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))


def test_cycle_finder_sees_a_lazy_import_cycle_and_ignores_annotation_only_ones(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _write_package(
        tmp_path,
        {
            "cyclepkg/__init__.py": "",
            "cyclepkg/a.py": "from cyclepkg import b\n",
            "cyclepkg/b.py": "def late():\n    from cyclepkg import c\n    return c\n",
            "cyclepkg/c.py": "import cyclepkg.a\n",
            "cyclepkg/d.py": (
                "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from cyclepkg import e\n"
            ),
            "cyclepkg/e.py": "def late():\n    from cyclepkg import d\n    return d\n",
        },
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    strict = grimp.build_graph("cyclepkg", cache_dir=None)
    relaxed = grimp.build_graph("cyclepkg", cache_dir=None, exclude_type_checking_imports=True)
    assert sorted(import_cycles(strict)) == [
        ["cyclepkg.a", "cyclepkg.b", "cyclepkg.c"],
        ["cyclepkg.d", "cyclepkg.e"],
    ]
    assert import_cycles(relaxed) == [["cyclepkg.a", "cyclepkg.b", "cyclepkg.c"]]
    assert "line 2" in _describe(strict, ["cyclepkg.a", "cyclepkg.b", "cyclepkg.c"])


def test_lint_imports_keeps_the_pyproject_contracts() -> None:
    result = subprocess.run(
        [sys.executable, "-c", "from importlinter.cli import lint_imports_command as c; c()"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "NO_COLOR": "1"},
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "3 kept, 0 broken" in result.stdout, result.stdout
