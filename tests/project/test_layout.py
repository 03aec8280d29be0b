"""The layout of harvest_tasks: no import cycle between its packages or modules, no cited file the
repository does not have."""

from __future__ import annotations

import pytest
import ast
import re
from pathlib import Path
from tests.conftest import REPO_ROOT

ROOT = REPO_ROOT
PACKAGE = "harvest_tasks"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def source_modules() -> dict[str, Path]:
    """Dotted name -> file of every module of harvest_tasks."""
    return {module_name(p): p for p in sorted((ROOT / PACKAGE).rglob("*.py"))}


def imported_names(path: Path, name: str) -> set[str]:
    """Absolute dotted names a module imports, at module level or inside functions alike; relative
    imports resolved against the module's package; `from a import b` yields a.b (a name inside
    module a or its submodule b)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            parts = package[:len(package) - node.level + 1] if node.level else []
            base = ".".join(parts + ([node.module] if node.module else []))
            found.update(base if alias.name == "*" else f"{base}.{alias.name}" for alias in node.names)
    return found


def import_graph() -> dict[str, set[str]]:
    """Module -> the harvest_tasks modules it imports: a name counts as the longest module its
    dotted name starts with (a package's __init__ for a name it defines)."""
    modules = source_modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets = set()
        for imported in imported_names(path, name):
            while imported and imported not in modules:
                imported = imported.rpartition(".")[0]
            if imported and imported != name:
                targets.add(imported)
        graph[name] = targets
    return graph


def package_of(module: str, modules: dict[str, Path]) -> str:
    """The package a module lies in (a package's __init__ lies in the package itself), at any depth:
    harvest_tasks.products.exports and harvest_tasks.products.evaluation are distinct packages."""
    return module if modules[module].name == "__init__.py" else module.rpartition(".")[0]


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of a directed graph as [a, b, ..., a], or None (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    for start in sorted(graph):
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, ()))))
    return None


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    modules = source_modules()
    packages: dict[str, set[str]] = {}
    for module, targets in graph.items():
        own = package_of(module, modules)
        packages.setdefault(own, set()).update(
            package_of(t, modules) for t in targets if package_of(t, modules) != own)
    return packages


def test_find_cycle_finds_a_cycle_and_only_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_imports_resolve_relative_and_function_level(tmp_path):
    path = tmp_path / "mod.py"
    path.write_text("from .sibling import f\n\ndef g():\n    from ..other import h\n    import x.y\n")
    names = imported_names(path, "pkg.sub.mod")
    assert "pkg.sub.sibling.f" in names
    assert "pkg.other.h" in names
    assert "x.y" in names


@pytest.mark.slow
def test_no_module_cycle():
    graph = import_graph()
    assert "harvest_tasks.ps.sum_product" in graph["harvest_tasks.ps.sparse"]  # the graph sees real imports
    assert find_cycle(graph) is None


@pytest.mark.slow
def test_no_package_cycle():
    packages = package_graph(import_graph())
    assert "harvest_tasks.products.exports" in packages
    assert find_cycle(packages) is None


# The top-level packages in layers: each may import only those below it (bench and tests sit above).
TOP_LEVEL_LAYERS = ["storage_schemas", "harvest_tasks", "flows"]


def top_level_imports(folder: str) -> set[str]:
    """The top-level packages of ours that the modules under `folder` import, themselves left out."""
    ours = {"storage_schemas", "harvest_tasks", "flows", "bench"}
    found = set()
    for path in sorted((ROOT / folder).rglob("*.py")):
        for imported in imported_names(path, module_name(path)):
            top = imported.split(".")[0]
            if top in ours and top != folder:
                found.add(top)
    return found


@pytest.mark.slow
def test_top_level_packages_import_only_the_layers_below():
    """storage_schemas depends on nothing of ours; harvest_tasks only on storage_schemas; flows on
    both (and bench only inside the bench command, checked below)."""
    assert "storage_schemas" in top_level_imports("harvest_tasks")  # it sees real imports
    for depth, folder in enumerate(TOP_LEVEL_LAYERS):
        above = set(TOP_LEVEL_LAYERS[depth + 1:]) | {"bench"}
        offenders = top_level_imports(folder) & above
        if folder == "flows":
            offenders -= {"bench"}
        assert offenders == set(), f"{folder} imports {sorted(offenders)}"


def test_no_source_cites_a_file_the_repository_does_not_have():
    cited = re.compile(r"\b(DESIGN|PAPER)\.md\b")
    offenders = [str(path.relative_to(ROOT)) for folder in (PACKAGE, "flows", "bench", "storage_schemas", "tests")
                 for path in sorted((ROOT / folder).rglob("*.py")) if cited.search(path.read_text(encoding="utf-8"))]
    assert offenders == []


# The bench command's own functions: its handler and the parser's lazy list of its choices.
BENCH_COMMAND_FUNCTIONS = {("flows/commands/operations.py", "cmd_bench"), ("flows/cli_parser.py", "_benchmark_names")}


def bench_imports(path: Path) -> list[tuple[str | None, int]]:
    """(enclosing function name, or None at module level, line) of each import of `bench` or a
    submodule in one file; a class body at module level runs at import, so it counts as module level."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []

    def visit(node: ast.AST, function: str | None) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                names = [alias.name for alias in child.names]
            elif isinstance(child, ast.ImportFrom):
                names = [child.module or ""] if child.level == 0 else []
            else:
                names = []
            if any(name == "bench" or name.startswith("bench.") for name in names):
                found.append((function, child.lineno))
            inner = child.name if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) else function
            visit(child, inner)

    visit(tree, None)
    return found


def test_bench_imports_see_module_level_and_function_level(tmp_path):
    path = tmp_path / "mod.py"
    path.write_text("import bench.bench_ps\nclass C:\n    from bench import BENCHMARKS\n\n"
                    "def f():\n    def g():\n        from bench import run_benchmark\n    import benchmark\n")
    assert bench_imports(path) == [(None, 1), (None, 3), ("g", 7)]


def test_flows_import_bench_only_inside_the_bench_command():
    imports = {(str(path.relative_to(ROOT)), function, line)
               for path in sorted((ROOT / "flows").rglob("*.py")) for function, line in bench_imports(path)}
    seen = {(path, function) for path, function, _ in imports}
    assert ("flows/commands/operations.py", "cmd_bench") in seen  # it sees real imports
    assert sorted((path, line) for path, function, line in imports if function is None) == []
    assert sorted((path, function, line) for path, function, line in imports
                  if function is not None and (path, function) not in BENCH_COMMAND_FUNCTIONS) == []


def private_names_imported(path: Path, name: str) -> set[str]:
    """The names starting with `_` that module `name` (at `path`) imports from other modules, as
    imported_names spells them (`from x import _y` gives x._y); dunders such as __version__ are
    public and left out."""
    found = set()
    for imported in imported_names(path, name):
        last = imported.rpartition(".")[2]
        if last.startswith("_") and not (last.startswith("__") and last.endswith("__")):
            found.add(imported)
    return found


def test_private_names_imported_are_found_at_any_level(tmp_path):
    path = tmp_path / "mod.py"
    path.write_text("from a import _b, c\nfrom harvest_tasks import __version__\n\ndef f():\n    from .d import _e\n")
    assert private_names_imported(path, "pkg.mod") == {"a._b", "pkg.d._e"}


@pytest.mark.slow
def test_no_module_imports_another_modules_private_names():
    offenders = sorted(f"{path.relative_to(ROOT)}: {imported}"
                       for folder in (PACKAGE, "flows", "bench", "storage_schemas")
                       for path in sorted((ROOT / folder).rglob("*.py"))
                       for imported in private_names_imported(path, module_name(path)))
    assert offenders == []


@pytest.mark.slow
def test_no_stage_module_imports_another_stage_module():
    """A stage reads what another wrote from the store, never its code: what stages share lives
    in stages/context.py or below (harvest_tasks/evidence)."""
    from harvest_tasks.stages import _STAGE_FUNCTIONS

    stage_modules = {module for module, _ in _STAGE_FUNCTIONS.values()}
    graph = import_graph()
    assert stage_modules <= set(graph)
    crossing = {module: sorted(graph[module] & (stage_modules - {module})) for module in stage_modules}
    assert {module: targets for module, targets in crossing.items() if targets} == {}


def test_the_test_tree_mirrors_the_package_tree():
    """tests/<package path>/test_*.py for the code of that package; tests/project/ for the
    repository's own checks (docs, layout, dependencies, deployment)."""
    tests = REPO_ROOT / "tests"
    folders = {path.parent.relative_to(tests) for path in tests.rglob("test_*.py")}
    assert Path("harvest_tasks/ps") in folders  # it sees real folders
    unmirrored = sorted(str(folder) for folder in folders
                        if folder.parts[:1] != ("project",) and not (REPO_ROOT / folder / "__init__.py").exists())
    assert unmirrored == []
    assert not list(tests.glob("test_*.py")), "a test file at the top of tests/ belongs in its package's folder"
