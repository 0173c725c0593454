"""The built wheel holds every package folder of the tree (a new subpackage cannot go missing).

``skelgen4d/`` holds relative symlinks to the four top-level folders, and setuptools finds the
packages through them; this builds the wheel the way ``docker/`` installs it (``pip install .``
builds one too) and compares its packages with the folders on disk.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CODE_FOLDERS = ("data_schemas", "models", "tasks", "flows")


def _package_folders() -> set[str]:
    """Dotted names of every folder with an ``__init__.py`` under the four code folders."""
    names = {"skelgen4d"}
    for top in CODE_FOLDERS:
        for init in (REPO / top).rglob("__init__.py"):
            relative = init.parent.relative_to(REPO)
            if "__pycache__" not in relative.parts:
                names.add(".".join(("skelgen4d", *relative.parts)))
    return names


def _modules_on_disk() -> set[str]:
    """Wheel paths (``skelgen4d/<folder>/.../x.py``) of every module under the four code folders."""
    paths = {"skelgen4d/__init__.py", "skelgen4d/__main__.py"}
    for top in CODE_FOLDERS:
        for module in (REPO / top).rglob("*.py"):
            relative = module.relative_to(REPO)
            if "__pycache__" not in relative.parts:
                paths.add("skelgen4d/" + relative.as_posix())
    return paths


@pytest.fixture(scope="module")
def wheel_names(tmp_path_factory) -> set[str]:
    # Build from a copy: pip builds in the source tree, and build/ left there would leak into later wheels.
    source = tmp_path_factory.mktemp("source") / "skelgen4d"
    ignored = shutil.ignore_patterns(
        ".git", ".venv", ".prefect", "node_modules", "skelgen4d-data", "build", "*.egg-info"
    )
    shutil.copytree(REPO, source, symlinks=True, ignore=ignored)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(source)],
        check=True,
        capture_output=True,
        timeout=600,
    )
    (wheel,) = out.glob("skelgen4d-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        return set(archive.namelist())


def test_wheel_holds_every_package_folder(wheel_names):
    packages_in_wheel = {
        str(Path(name).parent).replace("/", ".") for name in wheel_names if name.endswith("/__init__.py")
    }
    missing = sorted(_package_folders() - packages_in_wheel)
    assert not missing, f"package folders left out of the wheel: {missing}"


def test_wheel_holds_every_module(wheel_names):
    missing = sorted(_modules_on_disk() - wheel_names)
    assert not missing, f"modules left out of the wheel: {missing}"


def test_wheel_ships_code_not_links_or_tests(wheel_names):
    assert not any(name.startswith(("tests/", "skelgen4d/tests/")) for name in wheel_names)
    assert "skelgen4d/tasks/__init__.py" in wheel_names
    assert any(name.endswith(".dist-info/entry_points.txt") for name in wheel_names)
