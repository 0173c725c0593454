"""Shared fixtures (the real assets in ../shared/data, the glTF validator) and the test tiers.

Tests that need the assets skip when the folder is absent (a user's clone) but fail when
SKELGEN4D_SHARED_DATA is set and the data is missing (CI).

Tiers: ``scripts/test --fast`` runs the unit tests only. A test is in the slow tier when it lives
under ``tests/flows/`` (flows need a Prefect server) or carries ``@pytest.mark.slow``. The fast tier
enforces its promise: there, starting a Prefect server (the test harness or an ephemeral server,
also in a subprocess) fails the test with a message saying to mark it slow.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")

REPO = Path(__file__).resolve().parents[1]
SLOW_FOLDERS = (REPO / "tests" / "flows",)
SERVER_IN_FAST_TIER = "this test starts a Prefect server: mark it @pytest.mark.slow (scripts/test --fast)"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--fast", action="store_true", help="unit tests only: no Prefect server, no demo (deselects the slow tier)"
    )


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: starts a Prefect server, runs the demo or takes minutes")
    if not config.getoption("--fast"):
        return
    # Any flow run without a server now fails instead of quietly starting an ephemeral one.
    os.environ["PREFECT_SERVER_EPHEMERAL_ENABLED"] = os.environ["PREFECT_SERVER_ALLOW_EPHEMERAL_MODE"] = "false"
    os.environ.pop("PREFECT_API_URL", None)
    import prefect.testing.utilities

    def refuse_server(*args, **kwargs):
        raise RuntimeError(SERVER_IN_FAST_TIER)

    prefect.testing.utilities.prefect_test_harness = refuse_server


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if any(Path(item.path).is_relative_to(folder) for folder in SLOW_FOLDERS):
            item.add_marker(pytest.mark.slow)
    if config.getoption("--fast"):
        deselected = [item for item in items if item.get_closest_marker("slow")]
        if deselected:
            config.hook.pytest_deselected(items=deselected)
            items[:] = [item for item in items if not item.get_closest_marker("slow")]


@pytest.fixture(scope="session", autouse=True)
def stop_prefect_temporary_servers():
    """Stop the temporary server Prefect starts for a flow run outside ``prefect_api`` while pytest's
    streams are open: its own ``atexit`` hook logs to a stream pytest has closed by then."""
    yield
    server_module = sys.modules.get("prefect.server.api.server")
    if server_module is not None:
        for server in list(server_module.SubprocessASGIServer._instances.values()):
            server.stop()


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


@pytest.fixture(scope="session")
def prefect_home_template(tmp_path_factory) -> Path:
    """A ``PREFECT_HOME`` whose SQLite database holds every migration, made once per session.

    A server started on a new home migrates its database first: about 8 of the 16 s a first
    ``dataset run`` waits on 2 cores. Homes copied from this one start as a user's second run does.
    """
    home = tmp_path_factory.mktemp("prefect-home-template")
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"} | {"PREFECT_HOME": str(home)}
    command = [sys.executable, "-m", "prefect", "server", "database", "upgrade", "--yes"]
    subprocess.run(command, env=env, check=True, capture_output=True, timeout=300)
    return home


@pytest.fixture
def prefect_home(tmp_path, prefect_home_template) -> Path:
    """A new, migrated ``PREFECT_HOME`` for this test alone (a copy of the session's template)."""
    return Path(shutil.copytree(prefect_home_template, tmp_path / "prefect-home"))


@pytest.fixture(scope="session")
def prefect_api(prefect_home_template, tmp_path_factory, request):
    """A function starting a real Prefect server for a ``with`` block, on a copy of the migrated
    template, with this process's flow runs sent to it: what ``prefect_test_harness`` gives, less
    the 8 s of migrating a new database."""
    from skelgen4d.flows.server import running_server, use_server

    @contextlib.contextmanager
    def start() -> Iterator[str]:
        if request.config.getoption("--fast"):
            raise RuntimeError(SERVER_IN_FAST_TIER)
        folder = tmp_path_factory.mktemp("prefect-api")
        home = shutil.copytree(prefect_home_template, folder / "prefect-home")
        with running_server(home=home) as url, use_server(url):
            yield url

    return start
