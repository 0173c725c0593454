"""The ephemeral Prefect server of a run stops with the run, even when the run is SIGKILLed, and
leaves no temporary folder behind.

Prefect's own ephemeral server (stopped by an ``atexit`` hook) outlived 3 of 3 SIGKILLed runs here;
``ephemeral_server`` runs the same API server under a parent watchdog."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from skelgen4d.flows.server import ephemeral_server, health, watched_command

RUN = textwrap.dedent(
    """
    import time
    from prefect import flow
    from skelgen4d.flows.server import ephemeral_server

    @flow
    def hello() -> int:
        return 1

    with ephemeral_server() as server:
        print(server.process.pid, server.url, server.log_path.parent, flush=True)
        print("ran", hello(), flush=True)
        time.sleep(600)
    """
)


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie waiting for a reaper does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


@pytest.fixture
def prefect_env(prefect_home):
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env["PREFECT_HOME"] = str(prefect_home)
    return env


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_server_stops_after_sigkill_of_its_run(prefect_env):
    for _ in range(2):
        run = subprocess.Popen(
            [sys.executable, "-c", RUN], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=prefect_env
        )
        try:
            pid_text, url, folder = run.stdout.readline().split()
            assert run.stdout.readline().strip() == "ran 1", run.stderr.read()[-3000:]
            server = int(pid_text)
            assert alive(server) and health(url)
        finally:
            run.send_signal(signal.SIGKILL)
            run.wait()
        deadline = time.monotonic() + 10
        while alive(server) and time.monotonic() < deadline:
            time.sleep(0.1)
        if alive(server):
            os.kill(server, signal.SIGKILL)
            pytest.fail(f"the server {server} outlived its SIGKILLed run")
        assert not health(url, timeout=1.0)
        assert not Path(folder).exists(), f"the SIGKILLed run left its server folder {folder}"


def test_server_stops_with_its_block_and_a_configured_url_starts_none(monkeypatch, prefect_home):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.setenv("PREFECT_HOME", str(prefect_home))
    with ephemeral_server() as server:
        assert server is not None and health(server.url)
        assert os.environ["PREFECT_API_URL"] == server.url
        with ephemeral_server() as inner:
            assert inner is None  # the run's URL is configured now: nothing more starts
    assert server.process.poll() is not None and not health(server.url, timeout=1.0)
    assert "PREFECT_API_URL" not in os.environ


def test_watched_child_refuses_an_orphaned_start(tmp_path):
    """A child whose parent is already gone when it starts stops at once (exit 1), and removes
    the scratch folder the parent gave it."""
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    (scratch / "server.log").write_text("")
    done = subprocess.run(
        watched_command("http.server", "0", parent=1, scratch=scratch), capture_output=True, timeout=60
    )
    assert done.returncode == 1
    assert not scratch.exists()


def watched_children(parent: int) -> list[int]:
    """Pids of the live processes started under the watchdog of ``parent``."""
    marker = f"\0--watch-parent\0{parent}\0"
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmdline = "\0" + (entry / "cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if marker in cmdline and alive(int(entry.name)):
                pids.append(int(entry.name))
    return pids


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_sigkill_of_the_dataset_command_leaves_no_server(prefect_env, tmp_path):
    """`skelgen4d dataset run` owns its API server: killing the command stops the server too, and
    the server's temporary folder goes with it."""
    from skelgen4d.tasks.zoo import write_zoo

    scratch = tmp_path / "tmp"
    scratch.mkdir()
    prefect_env = prefect_env | {"TMPDIR": str(scratch)}

    source = tmp_path / "zoo"
    write_zoo(source, count=2, seed=3)
    command = [sys.executable, "-m", "skelgen4d", "dataset", "run", "--source", str(source)]
    command += ["--data-root", str(tmp_path / "root"), "--frames", "4", "--json"]
    run = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=prefect_env)
    servers: list[int] = []
    try:
        deadline = time.monotonic() + 180
        while not servers and run.poll() is None and time.monotonic() < deadline:
            servers = watched_children(run.pid)
            time.sleep(0.2)
        assert servers, f"no server started under the command (rc {run.poll()}): {run.stderr.read()[-3000:]}"
    finally:
        run.send_signal(signal.SIGKILL)
        run.wait()
    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in servers) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [pid for pid in servers if alive(pid)]
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"the server(s) {left} outlived the SIGKILLed dataset command"
    assert not list(scratch.glob("skelgen4d-ephemeral-*")), "the server's folder outlived the command"


def test_a_port_taken_by_another_server_is_not_mistaken_for_ours(tmp_path):
    """The health check must come from our server: another one on the port does not count."""
    from skelgen4d.flows.server import ServerProcess, free_port

    port = free_port()
    (tmp_path / "api").mkdir()
    (tmp_path / "api" / "health").write_text("true")  # what Prefect's health endpoint answers
    other = subprocess.Popen(
        [sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=tmp_path,
    )
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not health(f"http://127.0.0.1:{port}/api", timeout=0.5):
            time.sleep(0.1)
        assert health(f"http://127.0.0.1:{port}/api"), "the stand-in server did not answer"
        # a command that never listens: the other server answers on the port, ours does not
        sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
        ours = ServerProcess("127.0.0.1", port, dict(os.environ), tmp_path / "server.log", sleeper)
        assert not ours.listens()
        with pytest.raises(RuntimeError, match="not healthy"):
            ours.wait_healthy(timeout=3)
    finally:
        other.kill()
        other.wait()
