"""pyproject.toml lists ranges, constraints.txt the exact versions tested together: every listed
dependency is pinned there inside its range, is imported by the code that lists it, and the
installed environment is the pinned one."""

from __future__ import annotations

import ast
import importlib.metadata
import re
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version
from tests.conftest import REPO_ROOT

REPO = REPO_ROOT
PROJECT_CODE = ("flows", "harvest_tasks", "storage_schemas", "bench", "deploy")
# Used without an import: pytest loads it as a plugin, the tests use `pytest.mark.timeout`.
PYTEST_PLUGINS = {"pytest-timeout"}


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def _requirements(group: str) -> list[Requirement]:
    """group: "project" ([project] dependencies) or the name of an optional-dependencies extra."""
    project = _pyproject()["project"]
    listed = project["dependencies"] if group == "project" else project["optional-dependencies"][group]
    return [Requirement(line) for line in listed]


def _pins() -> dict[str, Version]:
    """constraints.txt as {canonical name: pinned version}; every line is `name==version`."""
    pins = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        name, sep, version = line.partition("==")
        assert sep, f"constraints.txt: {line!r} is not an exact pin"
        pins[canonicalize_name(name)] = Version(version)
    return pins


def _imported_top_levels(directories: tuple[str, ...]) -> set[str]:
    """Top-level module names imported anywhere under the directories (any depth, lazy imports too)."""
    names = set()
    for directory in directories:
        for path in (REPO / directory).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                if isinstance(node, ast.Import):
                    names.update(alias.name.split(".")[0] for alias in node.names)
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names.add(node.module.split(".")[0])
    return names


def _distributions_imported(directories: tuple[str, ...]) -> set[str]:
    providers = importlib.metadata.packages_distributions()
    return {canonicalize_name(dist) for module in _imported_top_levels(directories)
            for dist in providers.get(module, [])}


@pytest.mark.parametrize("group", ["project", "test"])
def test_dependencies_are_ranges(group):
    exact = [str(r) for r in _requirements(group) if any(s.operator in ("==", "===") for s in r.specifier)]
    assert not exact, f"{group} dependencies pinned exactly in pyproject.toml (pin them in constraints.txt): {exact}"


@pytest.mark.parametrize("group", ["project", "test"])
def test_every_dependency_is_pinned_inside_its_range(group):
    pins = _pins()
    for requirement in _requirements(group):
        name = canonicalize_name(requirement.name)
        assert name in pins, f"constraints.txt lacks {requirement.name}"
        pinned = pins[name]
        assert requirement.specifier.contains(pinned), f"constraints.txt's {name}=={pinned} is not in {requirement}"


@pytest.mark.slow
@pytest.mark.parametrize("group, directories", [("project", PROJECT_CODE), ("test", ("tests",))])
def test_every_dependency_is_imported(group, directories):
    imported = _distributions_imported(directories) | (PYTEST_PLUGINS if group == "test" else set())
    unused = [r.name for r in _requirements(group) if canonicalize_name(r.name) not in imported]
    assert not unused, f"{group} dependencies that {', '.join(directories)} never import: {unused}"


@pytest.mark.slow
def test_every_import_is_declared():
    project = {canonicalize_name(r.name) for r in _requirements("project")} | {"harvest"}
    test = {canonicalize_name(r.name) for r in _requirements("test")}
    undeclared_by_code = _distributions_imported(PROJECT_CODE) - project
    assert not undeclared_by_code, f"imported by the project's code, not in [project]: {undeclared_by_code}"
    undeclared_by_tests = _distributions_imported(("tests",)) - project - test
    assert not undeclared_by_tests, f"imported by tests, missing from the test extra: {undeclared_by_tests}"


@pytest.mark.slow
def test_test_only_imports_are_not_project_dependencies():
    project = {canonicalize_name(r.name) for r in _requirements("project")}
    only_tests = _distributions_imported(("tests",)) - _distributions_imported(PROJECT_CODE)
    assert not project & only_tests, f"imported by tests only, so they belong in the test extra: {project & only_tests}"


def test_the_installed_environment_is_the_pinned_one():
    pins = _pins()
    wrong = {}
    for dist in importlib.metadata.distributions():
        name = canonicalize_name(dist.metadata["Name"])
        installed = Version(dist.version)
        if name in pins and Version(installed.public) != pins[name]:
            wrong[name] = (str(installed), str(pins[name]))
    assert not wrong, f"installed vs constraints.txt (run `make install`, or `make constraints` to re-pin): {wrong}"


def test_install_paths_use_the_constraints_and_one_torch():
    torch_pin = f"torch=={_pins()['torch']}"
    makefile = (REPO / "Makefile").read_text()
    dockerfile = (REPO / "Dockerfile").read_text()
    assert "-c constraints.txt -e '.[test]'" in makefile
    assert "pip install -c constraints.txt ." in dockerfile
    # torch is installed on its own first (Makefile, Dockerfile): the same version as the pin
    assert set(re.findall(r"torch==[\w.+]+", makefile)) == {torch_pin}
    assert set(re.findall(r"torch==[\w.+]+", dockerfile)) == {torch_pin}
