"""Shared fixtures: the real assets in ../shared/data.

Tests that need them skip when the folder is absent (a user's clone) but fail when
SKELGEN4D_SHARED_DATA is set and the data is missing (CI).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")

REPO = Path(__file__).resolve().parents[1]


def _shared_data_root() -> Path:
    return Path(os.environ.get("SKELGEN4D_SHARED_DATA", REPO.parent / "shared" / "data")).resolve()


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = _shared_data_root()
    if not (root / "README.md").exists():
        if os.environ.get("SKELGEN4D_SHARED_DATA"):
            pytest.fail(f"SKELGEN4D_SHARED_DATA={os.environ['SKELGEN4D_SHARED_DATA']} is set but holds no shared data")
        pytest.skip(f"real assets not found at {root} (set SKELGEN4D_SHARED_DATA to point at shared/data)")
    return root


@pytest.fixture
def shared_file(shared_data: Path):
    """Return a function that maps a path under shared/data to an existing file (or fails/skips)."""

    def get(relative: str) -> Path:
        path = shared_data / relative
        if not path.exists():
            if os.environ.get("SKELGEN4D_SHARED_DATA"):
                pytest.fail(f"shared asset {relative} is missing from {shared_data}")
            pytest.skip(f"shared asset {relative} is missing")
        return path

    return get


@pytest.fixture(scope="session")
def validate_glb():
    """The Khronos glTF validator (npm ``gltf-validator`` under tools/, installed by scripts/test) as
    a function: GLB path -> its JSON report. Skips without node; fails in CI, where it must exist."""
    tools = REPO / "tools"
    if shutil.which("node") is None or not (tools / "node_modules" / "gltf-validator").exists():
        if os.environ.get("CI"):
            pytest.fail("node and tools/node_modules/gltf-validator must be installed in CI (npm ci --prefix tools)")
        pytest.skip("glTF validator not installed (run: npm ci --prefix tools)")

    def run(path: Path) -> dict:
        out = subprocess.run(
            ["node", str(tools / "gltf_validate.js"), str(path)],
            capture_output=True,
            text=True,
            timeout=120,
            check=True,
        )
        return json.loads(out.stdout)

    return run
