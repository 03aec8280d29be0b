"""The worker image runs `pip install .` (not an editable install), so the wheel must carry every
file the code reads at run time, such as storage_schemas/skeletons/*.toml."""

import importlib.util
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from tests.conftest import REPO_ROOT

REPO = REPO_ROOT
pytestmark = pytest.mark.timeout(300)


@pytest.mark.slow
def test_wheel_ships_the_package_data(tmp_path):
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    packages = [p.rstrip("*") for p in pyproject["tool"]["setuptools"]["packages"]["find"]["include"]]
    source = tmp_path / "src"  # a copy, so the build leaves no build/ or egg-info in the checkout
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for package in packages:
        shutil.copytree(REPO / package, source / package, ignore=ignore)
    # With setuptools at hand, build offline; otherwise pip fetches the build backend.
    isolation = ["--no-build-isolation"] if importlib.util.find_spec("setuptools") else []
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", *isolation, "-q",
                            "-w", str(tmp_path / "dist"), str(source)], capture_output=True, text=True, timeout=240)
    assert build.returncode == 0, build.stderr[-2000:]
    wheel = next((tmp_path / "dist").glob("harvest-*.whl"))
    shipped = set(zipfile.ZipFile(wheel).namelist())

    data_files = sorted(str(p.relative_to(source)) for package in packages for p in (source / package).rglob("*")
                        if p.is_file() and p.suffix not in (".py", ".pyc"))
    missing = [f for f in data_files if f not in shipped]
    assert not missing, (f"`pip install .` (the worker image) would lack {missing}: add them to "
                         "[tool.setuptools.package-data] in pyproject.toml")
    assert "flows/harvest_session.py" in shipped
