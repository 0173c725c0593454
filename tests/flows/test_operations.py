"""Operations: a real Prefect server (SQLite, PostgreSQL), its UI in headless Chromium, the
deployments (``build_deployments``, ``prefect.yaml``, a process worker), Dask, and the Docker files.

Tools from the system (Chromium, PostgreSQL, docker compose) skip their tests with the reason when
absent, and fail them under CI=true, where ``scripts/ci-services.sh`` installs them. Screenshots
of the UI are kept in ``tests/output/`` (``SKELGEN4D_TEST_OUTPUT`` to move it).
"""

from __future__ import annotations

import asyncio
import contextlib
import glob
import os
import pwd
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from skelgen4d.tasks.zoo import write_zoo

REPO = Path(__file__).resolve().parents[2]
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
OUTPUT = Path(os.environ.get("SKELGEN4D_TEST_OUTPUT", REPO / "tests" / "output"))
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--hide-scrollbars",
    "--window-size=1400,1000",
]


def _missing(tool: str, hint: str):
    if IN_CI:
        pytest.fail(f"{tool} is missing under CI=true ({hint}); scripts/ci-services.sh installs it")
    pytest.skip(f"{tool} not installed ({hint})")


# --- data -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_zoo(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("zoo")
    write_zoo(root, seed=0, count=1, vertices=300)
    return root


@pytest.fixture(scope="module")
def one_file(tiny_zoo, tmp_path_factory) -> Path:
    """A source folder with a single skinned GLB (one sequence: the quick flow runs)."""
    root = tmp_path_factory.mktemp("one")
    shutil.copy(min((tiny_zoo / "gltf").glob("*.glb")), root)
    return root


def _run_flow(url: str, **kwargs):
    from skelgen4d.flows.dataset import DatasetRunParams, run_dataset
    from skelgen4d.flows.server import use_server

    with use_server(url):
        return run_dataset(DatasetRunParams(**{"frames": 8, "windows": "first", "workers": 2} | kwargs))


async def _flow_run_of(data_root: Path):
    """The flow run (on the current API) whose parameters name this data root."""
    from prefect.client.orchestration import get_client

    async with get_client() as client:
        runs = await client.read_flow_runs(limit=50)
    mine = [r for r in runs if (r.parameters.get("params") or {}).get("data_root") == str(data_root)]
    assert len(mine) == 1, [(r.name, r.parameters) for r in runs]
    return mine[0]


def _query(url: str, coroutine_fn, *args):
    from skelgen4d.flows.server import use_server

    with use_server(url):
        return asyncio.run(coroutine_fn(*args))


# --- deployments: no server -------------------------------------------------------------------


def test_build_deployments_names_schedules_parameters(tmp_path):
    from prefect import Flow
    from prefect.flows import load_flow_from_entrypoint

    from skelgen4d.flows.dataset import DatasetRunParams, process_dataset
    from skelgen4d.flows.deployments import build_deployments, training_flow

    deployments = build_deployments(str(tmp_path / "zoo"), str(tmp_path / "data"))
    by_name = {d.name: d for d in deployments}
    expected = {"nightly"} | ({"training"} if training_flow() is not None else set())
    assert set(by_name) == expected
    nightly = by_name["nightly"]
    assert nightly.flow_name == "process-dataset" and nightly.work_pool_name is None
    (schedule,) = nightly.schedules
    assert schedule.schedule.cron == "0 2 * * *" and schedule.schedule.timezone == "UTC" and schedule.active
    assert nightly.parameters == {"params": {"source": str(tmp_path / "zoo"), "data_root": str(tmp_path / "data")}}
    DatasetRunParams(**nightly.parameters["params"])  # the stored parameters are a valid form
    # The UI's form: one object parameter described by the pydantic model.
    schema = nightly._parameter_openapi_schema.model_dump()
    assert schema["required"] == ["params"] and "DatasetRunParams" in schema["definitions"]
    assert set(schema["definitions"]["DatasetRunParams"]["properties"]) == set(DatasetRunParams.model_fields)
    # A module-path entrypoint that a worker can import (the file path cannot: relative imports).
    assert nightly.entrypoint == "skelgen4d.flows.dataset.process_dataset"
    assert load_flow_from_entrypoint(nightly.entrypoint, use_placeholder_flow=False) is process_dataset
    for deployment in deployments:
        assert isinstance(load_flow_from_entrypoint(deployment.entrypoint, use_placeholder_flow=False), Flow)

    # Variants: a work pool, no schedule, a Dask cluster.
    (pooled,) = build_deployments(
        "/src",
        "/data",
        None,
        name="nightly-dask",
        work_pool_name="skelgen4d-cpu",
        runner="dask",
        dask_address="tcp://sched:8786",
        include_training=False,
    )
    assert pooled.name == "nightly-dask" and pooled.work_pool_name == "skelgen4d-cpu" and not pooled.schedules
    assert pooled.parameters["params"] == {
        "source": "/src",
        "data_root": "/data",
        "runner": "dask",
        "dask_address": "tcp://sched:8786",
    }
    if training_flow() is None:
        with pytest.raises(LookupError, match="train"):
            build_deployments("/src", "/data", include_training=True)


def test_prefect_yaml_declares_the_same_deployments(tmp_path):
    from prefect import Flow
    from prefect.cli.deploy._models import PrefectYamlModel
    from prefect.flows import load_flow_from_entrypoint
    from prefect.utilities.templating import apply_values

    from skelgen4d.flows.deployments import CPU_POOL, build_deployments

    raw = yaml.safe_load((REPO / "prefect.yaml").read_text())
    PrefectYamlModel.model_validate(raw)
    assert raw["pull"] == []  # installed package + module entrypoints: nothing to pull
    env = {
        "SKELGEN4D_SOURCE": str(tmp_path / "zoo"),
        "SKELGEN4D_DATA_ROOT": str(tmp_path / "data"),
        "SKELGEN4D_DASK_ADDRESS": "tcp://dask-scheduler:8786",
    }
    declared = {d["name"]: apply_values(d, env, remove_notset=False) for d in raw["deployments"]}
    assert set(declared) >= {"nightly", "nightly-dask"}
    for name, spec in declared.items():
        flow = load_flow_from_entrypoint(spec["entrypoint"], use_placeholder_flow=False)
        assert isinstance(flow, Flow), spec["entrypoint"]
        assert spec["work_pool"]["name"] == (CPU_POOL if name != "training" else "skelgen4d-gpu")
        if name == "training":
            continue
        crons = [s["cron"] for s in spec.get("schedules") or []]
        params = spec["parameters"]["params"]
        extra = {k: v for k, v in params.items() if k not in ("source", "data_root")}
        (built,) = build_deployments(
            params["source"],
            params["data_root"],
            crons[0] if crons else None,
            name=name,
            work_pool_name=CPU_POOL,
            include_training=False,
            **extra,
        )
        assert built.entrypoint == spec["entrypoint"] and built.flow_name == flow.name
        assert built.parameters == spec["parameters"], name
        assert [s.schedule.cron for s in built.schedules] == crons
        assert all(s.get("timezone") == "UTC" for s in spec.get("schedules") or [])


# --- a real server (SQLite): UI, deployments, worker, Dask ------------------------------------


@pytest.fixture(scope="module")
def server(tmp_path_factory, prefect_home_template):
    from skelgen4d.flows.server import running_server

    home = shutil.copytree(prefect_home_template, tmp_path_factory.mktemp("server") / "prefect-home")
    with running_server(home=home) as url:
        yield url


@pytest.fixture(scope="module")
def dashboard_run(server, tiny_zoo, tmp_path_factory):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId, ArtifactFilterKey

    data = tmp_path_factory.mktemp("dashboard") / "data"
    # The files' own skins (rig="source"): the UI is under test here, not the riggers, and the
    # default geometric rigger takes about a minute longer over the zoo's 8 sequences.
    summary = _run_flow(server, source=str(tiny_zoo), data_root=str(data), rig="source")
    assert summary.total > 0 and summary.succeeded == summary.total

    async def read():
        run = await _flow_run_of(data)
        async with get_client() as client:
            artifacts = await client.read_artifacts(
                artifact_filter=ArtifactFilter(
                    key=ArtifactFilterKey(any_=["success-rate-report"]),
                    flow_run_id=ArtifactFilterFlowRunId(any_=[run.id]),
                )
            )
        return run, artifacts

    run, artifacts = _query(server, read)
    return {"summary": summary, "run": run, "report": artifacts}


def _chromium() -> str:
    for candidate in ("chromium", "chromium-browser"):
        if path := shutil.which(candidate):
            return path
    if os.path.exists("/usr/bin/chromium"):
        return "/usr/bin/chromium"
    _missing("chromium", "apt-get install chromium")


def _browse(url: str, needles: list[str], screenshot: Path) -> str:
    """The page's DOM once the UI has rendered ``needles`` (virtual time), and a screenshot of it."""
    chromium = _chromium()
    dom = ""
    for budget in (10_000, 30_000):  # the single-page UI fetches from the API after loading
        with tempfile.TemporaryDirectory(prefix="skelgen4d-chromium-") as profile:
            flags = [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--virtual-time-budget={budget}"]
            dom = subprocess.run(
                [*flags, "--dump-dom", url], capture_output=True, text=True, timeout=180, check=False
            ).stdout
            if all(n in dom for n in needles):
                screenshot.parent.mkdir(parents=True, exist_ok=True)
                screenshot.unlink(missing_ok=True)
                subprocess.run(
                    [*flags, f"--screenshot={screenshot}", url], capture_output=True, timeout=180, check=True
                )
                return dom
    missing = [n for n in needles if n not in dom]
    raise AssertionError(f"{url} did not render {missing}; DOM starts: {dom[:2000]}")


def _is_png(path: Path) -> bool:
    data = path.read_bytes()
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return data[:8] == b"\x89PNG\r\n\x1a\n" and (width, height) == (1400, 1000) and len(data) > 20_000


def test_dashboard_shows_the_run_and_its_report(server, dashboard_run):
    run, (report,) = dashboard_run["run"], dashboard_run["report"]
    summary = dashboard_run["summary"]
    assert run.state_type.value == "COMPLETED" and report.type == "markdown"
    assert f"{summary.succeeded} / {summary.total} mesh sequences succeeded" in report.data
    ui = server.removesuffix("/api")

    run_png = OUTPUT / "prefect-flow-run.png"
    dom = _browse(f"{ui}/runs/flow-run/{run.id}", [run.name, "Completed", "process-dataset", "Task runs"], run_png)
    assert "Join the Prefect Community" not in dom  # no promotional pop-up over the run
    assert _is_png(run_png)

    artifact_png = OUTPUT / "prefect-success-rate-artifact.png"
    dom = _browse(
        f"{ui}/artifacts/artifact/{report.id}",
        ["sequences succeeded", run.name, "Success rate per category"],
        artifact_png,
    )
    assert f"{summary.succeeded} / {summary.total} mesh sequences succeeded" in dom
    assert _is_png(artifact_png)


def test_deployments_apply_to_the_server(server, tmp_path):
    """What ``serve_deployments`` registers before it polls: the deployments as the server stores them."""
    from prefect.client.orchestration import get_client

    from skelgen4d.flows.deployments import build_deployments
    from skelgen4d.flows.server import use_server

    deployments = build_deployments(
        str(tmp_path / "zoo"), str(tmp_path / "data"), name="served-nightly", include_training=False
    )
    with use_server(server):
        ids = [d.apply() for d in deployments]

    async def read():
        async with get_client() as client:
            return await client.read_deployment(ids[0])

    stored = _query(server, read)
    assert stored.name == "served-nightly" and stored.entrypoint == "skelgen4d.flows.dataset.process_dataset"
    assert stored.parameters == deployments[0].parameters
    assert [s.schedule.cron for s in stored.schedules] == ["0 2 * * *"]
    assert "DatasetRunParams" in stored.parameter_openapi_schema["definitions"]


def test_prefect_deploy_then_a_process_worker_runs_it(server, one_file, tmp_path):
    """``prefect deploy --all`` from prefect.yaml, then ``prefect worker start --pool skelgen4d-cpu``."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.actions import WorkPoolCreate
    from prefect.deployments import run_deployment

    from skelgen4d.flows.server import use_server

    data = tmp_path / "data"
    path = os.pathsep.join(
        [str(Path(sys.executable).parent), os.environ.get("PATH", "")]
    )  # the worker's runs call `prefect`
    env = {
        **os.environ,
        "PATH": path,
        "PREFECT_API_URL": server,
        "SKELGEN4D_SOURCE": str(one_file),
        "SKELGEN4D_DATA_ROOT": str(data),
        "SKELGEN4D_DASK_ADDRESS": "tcp://127.0.0.1:1",
    }

    async def make_pool():
        async with get_client() as client:
            await client.create_work_pool(WorkPoolCreate(name="skelgen4d-cpu", type="process"))

    _query(server, make_pool)
    deploy = subprocess.run(
        [sys.executable, "-m", "prefect", "--no-prompt", "deploy", "--all"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert deploy.returncode == 0, deploy.stdout[-3000:] + deploy.stderr[-3000:]

    async def read():
        async with get_client() as client:
            return {d.name: d for d in await client.read_deployments()}

    stored = _query(server, read)
    assert {"nightly", "nightly-dask"} <= set(stored)
    nightly = stored["nightly"]
    assert nightly.work_pool_name == "skelgen4d-cpu" and nightly.entrypoint == "skelgen4d.flows.dataset.process_dataset"
    assert nightly.parameters == {"params": {"source": str(one_file), "data_root": str(data)}}
    assert [(s.schedule.cron, s.schedule.timezone) for s in nightly.schedules] == [("0 2 * * *", "UTC")]
    assert stored["nightly-dask"].parameters["params"]["runner"] == "dask" and not stored["nightly-dask"].schedules

    # A run of the deployment now, picked up by a worker of the pool (polls once, runs, exits).
    with use_server(server):
        flow_run = run_deployment(
            "process-dataset/nightly",
            parameters={"params": {"source": str(one_file), "data_root": str(data), "frames": 8, "windows": "first"}},
            timeout=0,
        )
    worker = subprocess.run(
        [
            sys.executable,
            "-m",
            "prefect",
            "worker",
            "start",
            "--pool",
            "skelgen4d-cpu",
            "--type",
            "process",
            "--run-once",
            "--prefetch-seconds",
            "60",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )

    async def state():
        async with get_client() as client:
            return (await client.read_flow_run(flow_run.id)).state

    final = _query(server, state)
    assert final.is_completed(), f"{final}\n{worker.stdout[-3000:]}\n{worker.stderr[-3000:]}"
    assert (data / "reports" / "report.json").exists() and list((data / "shards").glob("*.parquet"))


def test_dask_runner_reports_to_the_server(server, one_file, tmp_path):
    """Runner ``dask``: task runs in Dask worker processes, recorded by the real server."""
    pytest.importorskip("prefect_dask")
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    data = tmp_path / "data"
    summary = _run_flow(server, source=str(one_file), data_root=str(data), runner="dask", workers=1)
    assert summary.total == 1 and summary.succeeded == 1

    async def read():
        run = await _flow_run_of(data)
        async with get_client() as client:
            tasks = await client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[run.id])))
        return run, tasks

    run, tasks = _query(server, read)
    assert run.state_type.value == "COMPLETED"
    assert {t.name.rsplit("-", 1)[0] for t in tasks} >= {
        "discover",
        "process-sequences",
        "write-shards",
        "manifest-and-report",
    }
    assert all(t.state_type.value == "COMPLETED" for t in tasks)


def test_dask_and_process_runners_give_the_same_shards_as_threads(server, tiny_zoo, tmp_path):
    """The same run on a local Dask cluster (2 worker processes) and on Prefect's process pool
    writes the same shard rows as the default thread runner."""
    pytest.importorskip("prefect_dask")
    import pyarrow.parquet as pq

    from skelgen4d.tasks.dataset import current_shards

    source = tmp_path / "src"
    source.mkdir()
    for glb in sorted((tiny_zoo / "gltf").glob("*.glb"))[:3]:
        shutil.copy(glb, source)
    tables = {}
    for runner in ("threads", "dask", "processes"):
        summary = _run_flow(server, source=str(source), data_root=str(tmp_path / runner), runner=runner, rig="source")
        assert summary.succeeded == 3
        rows = [r for shard in current_shards(tmp_path / runner) for r in pq.read_table(shard).to_pylist()]
        tables[runner] = {r["id"]: r for r in rows}
    assert tables["threads"].keys() == tables["dask"].keys() == tables["processes"].keys()
    # Same rows; numbers equal up to BLAS summation order (workers run one BLAS thread each).
    numeric = (
        "poses",
        "global_positions",
        "frame_mse",
        "frame_max_error",
        "mse",
        "max_error",
        "relative_error",
        "max_displacement",
        "rms_displacement",
    )
    for seq_id, row in tables["threads"].items():
        for other in (tables["dask"][seq_id], tables["processes"][seq_id]):
            assert {k: v for k, v in row.items() if k not in numeric} == {
                k: v for k, v in other.items() if k not in numeric
            }
            np.testing.assert_allclose(
                np.array(row["global_positions"]), np.array(other["global_positions"]), atol=1e-6
            )
            np.testing.assert_allclose(np.array(row["poses"]), np.array(other["poses"]), atol=1e-4)
            assert row["mse"] < 1e-12 and other["mse"] < 1e-12


# --- PostgreSQL ---------------------------------------------------------------------------------


def _pg_binary(name: str) -> str | None:
    for path in sorted(
        glob.glob(f"/usr/lib/postgresql/*/bin/{name}"),
        key=lambda p: int(Path(p).parts[4]) if Path(p).parts[4].isdigit() else 0,
        reverse=True,
    ):
        return path
    return shutil.which(name)


@contextlib.contextmanager
def local_postgres():
    """A throwaway PostgreSQL server on 127.0.0.1 and a free port; yields (host, port, user)."""
    from skelgen4d.flows.server import free_port

    initdb, pg_ctl = _pg_binary("initdb"), _pg_binary("pg_ctl")
    if not initdb or not pg_ctl:
        _missing("PostgreSQL (initdb, pg_ctl)", "apt-get install postgresql")
    as_user: list[str] = []
    root = Path(tempfile.mkdtemp(prefix="skelgen4d-pg-", dir="/tmp" if os.geteuid() == 0 else None))
    if os.geteuid() == 0:  # PostgreSQL refuses to run as root: as the 'postgres' user
        try:
            account = pwd.getpwnam("postgres")
        except KeyError:
            _missing("the 'postgres' user", "created by the postgresql package")
        os.chown(root, account.pw_uid, account.pw_gid)
        as_user = (
            ["runuser", "-u", "postgres", "--"]
            if shutil.which("runuser")
            else ["su", "postgres", "-s", "/bin/sh", "-c"]
        )
    port = free_port()
    data, log = root / "data", root / "postgres.log"

    def run(*cmd: str) -> None:
        full = [*as_user, shlex.join(cmd)] if as_user[:1] == ["su"] else [*as_user, *cmd]
        done = subprocess.run(full, capture_output=True, text=True, timeout=120, check=False)
        if done.returncode:
            tail = log.read_text()[-2000:] if log.exists() else ""
            raise RuntimeError(f"{cmd[0]} failed ({done.returncode}): {done.stdout[-2000:]}{done.stderr[-2000:]}{tail}")

    run(initdb, "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync")
    try:
        run(
            pg_ctl,
            "-D",
            str(data),
            "-l",
            str(log),
            "-w",
            "-t",
            "60",
            "-o",
            f"-h 127.0.0.1 -p {port} -k {root} -c fsync=off -c full_page_writes=off",
            "start",
        )
        yield "127.0.0.1", port, "postgres"
    finally:
        with contextlib.suppress(Exception):
            run(pg_ctl, "-D", str(data), "-m", "fast", "-w", "stop")
        shutil.rmtree(root, ignore_errors=True)


def test_prefect_server_on_postgresql(one_file, tmp_path):
    import asyncpg

    from skelgen4d.flows.server import running_server

    with local_postgres() as (host, port, user):

        async def sql(query: str, database: str = "postgres"):
            conn = await asyncpg.connect(host=host, port=port, user=user, database=database)
            try:
                return await conn.fetch(query)
            finally:
                await conn.close()

        asyncio.run(sql("CREATE DATABASE prefect"))
        home = tmp_path / "prefect-home"
        with running_server(database_url=f"postgresql+asyncpg://{user}@{host}:{port}/prefect", home=home) as url:
            data = tmp_path / "data"
            summary = _run_flow(url, source=str(one_file), data_root=str(data))
            assert summary.succeeded == summary.total == 1
            run = _query(url, _flow_run_of, data)
            assert run.state_type.value == "COMPLETED"
        # Stored in PostgreSQL (read back without Prefect), not in a SQLite file under PREFECT_HOME.
        rows = asyncio.run(sql(f"SELECT name, state_type FROM flow_run WHERE id = '{run.id}'", "prefect"))
        assert [(r["name"], r["state_type"]) for r in rows] == [(run.name, "COMPLETED")]
        artifacts = asyncio.run(sql(f"SELECT key FROM artifact WHERE flow_run_id = '{run.id}'", "prefect"))
        assert {"success-rate-report", "success-rate"} <= {r["key"] for r in artifacts}
        assert not list(home.glob("*.db")), list(home.iterdir())


# --- Docker files (no engine here: the compose file is checked, not run) ------------------------


def _compose() -> list[str]:
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True, check=False).returncode == 0:
        return [docker, "compose"]
    if legacy := shutil.which("docker-compose"):
        return [legacy]
    _missing("docker compose", "the docker CLI's compose plugin, or Debian's docker-compose")


def test_compose_file_is_valid():
    compose = _compose()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SKELGEN4D_", "POSTGRES_", "COMPOSE_"))}
    done = subprocess.run(
        [*compose, "-f", str(REPO / "docker" / "compose.yaml"), "--profile", "dask", "--profile", "gpu", "config"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    config = yaml.safe_load(done.stdout)
    services = config["services"]
    assert set(services) == {
        "postgres",
        "prefect-server",
        "deploy",
        "worker",
        "worker-gpu",
        "dask-scheduler",
        "dask-worker",
    }
    server = services["prefect-server"]
    assert server["environment"]["PREFECT_API_DATABASE_CONNECTION_URL"].startswith("postgresql+asyncpg://prefect:")
    assert server["environment"]["PREFECT_SERVER_ANALYTICS_ENABLED"] == "false"
    assert "0.0.0.0" in server["command"] and server["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert services["postgres"]["healthcheck"]["test"] and any(
        "postgres-data" in str(v) for v in services["postgres"]["volumes"]
    )
    assert services["worker"]["command"][:4] == ["worker", "start", "--pool", "skelgen4d-cpu"]
    assert services["worker-gpu"]["build"]["args"]["VARIANT"] == "cuda" and services["worker-gpu"]["profiles"] == [
        "gpu"
    ]
    assert services["dask-scheduler"]["profiles"] == ["dask"] == services["dask-worker"]["profiles"]
    assert "tcp://dask-scheduler:8786" in services["dask-worker"]["command"]
    # The UI/API is published on the host's loopback only (compose v2 prints mappings, v1 strings).
    assert all(
        p.get("host_ip") == "127.0.0.1" if isinstance(p, dict) else str(p).startswith("127.0.0.1:")
        for p in server["ports"]
    )
    # Without a profile: server, database, deployments and a CPU worker.
    assert {name for name, service in services.items() if not service.get("profiles")} == {
        "postgres",
        "prefect-server",
        "deploy",
        "worker",
    }


def test_dockerfile_variants():
    text = (REPO / "docker" / "Dockerfile").read_text()
    assert "ARG VARIANT=cpu" in text and "cuda)" in text and "https://download.pytorch.org/whl/cpu" in text
    assert "prefect.yaml" in text  # the deploy service runs `prefect deploy --all` in the image
    assert "ANALYTICS_ENABLED=false" in text and "DO_NOT_TRACK=1" in text
