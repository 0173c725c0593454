"""A real Prefect server for the dataset flow: the UI (runs, artifacts), deployments, workers, Dask.

``start_server`` is what ``skelgen4d server`` runs: ``prefect server start`` with our settings
(SQLite under ``PREFECT_HOME`` by default, PostgreSQL with ``database_url``), bound to 127.0.0.1
unless told otherwise. ``running_server`` starts one as a subprocess for the length of a ``with``
block (tests, and runs on the Dask runner, whose worker processes cannot reach the ephemeral
server that a plain ``skelgen4d dataset run`` starts inside its own process).

The server is configured through the environment, never ``--port``: the UI is a static page that
calls the API URL it is given (``PREFECT_SERVER_UI_API_URL``, else ``PREFECT_API_URL``, else
``PREFECT_SERVER_API_HOST``:``PREFECT_SERVER_API_PORT``), so the port must be in the settings.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

from ..data_schemas.errors import InputError

# Settings a server child must not inherit from the caller (they would point it elsewhere).
_INHERITED = (
    "PREFECT_API_URL",
    "PREFECT_UI_API_URL",
    "PREFECT_SERVER_UI_API_URL",
    "PREFECT_UI_URL",
    "PREFECT_API_DATABASE_CONNECTION_URL",
    "PREFECT_SERVER_DATABASE_CONNECTION_URL",
    "PREFECT_PROFILE",
)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that nothing listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _url_host(host: str) -> str:
    """The host to put in URLs: a wildcard bind is reached on the loopback."""
    if host in ("0.0.0.0", "", "::"):
        return "127.0.0.1"
    return f"[{host}]" if ":" in host else host


def api_url(host: str = "127.0.0.1", port: int = 4200) -> str:
    return f"http://{_url_host(host)}:{port}/api"


def server_env(
    host: str = "127.0.0.1",
    port: int = 4200,
    database_url: str | None = None,
    home: str | os.PathLike | None = None,
    ui_api_url: str | None = None,
    base: dict[str, str] | None = None,
) -> dict[str, str]:
    """The environment of a ``prefect server start`` child: offline, this host/port, this database."""
    env = {k: v for k, v in (os.environ if base is None else base).items() if k not in _INHERITED}
    env.update(
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
        DO_NOT_TRACK="1",
        PREFECT_SERVER_API_HOST=host,
        PREFECT_SERVER_API_PORT=str(port),
        PREFECT_SERVER_UI_API_URL=ui_api_url or api_url(host, port),
        # A client inside the server process (services) talks to this server, not another one.
        PREFECT_API_URL=api_url(host, port),
    )
    # No upgrade banners or newsletter pop-up over the runs (an offline, self-hosted server).
    env.setdefault("PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT", "false")
    if home is not None:
        env["PREFECT_HOME"] = str(home)
    if database_url:
        if not database_url.startswith(("postgresql+asyncpg://", "sqlite+aiosqlite://")):
            raise InputError(
                database_url,
                "the database URL must be postgresql+asyncpg://USER[:PASSWORD]@HOST:PORT/DB (or sqlite+aiosqlite:///PATH)",
            )
        env["PREFECT_API_DATABASE_CONNECTION_URL"] = database_url
    return env


def _server_command() -> list[str]:
    return [sys.executable, "-m", "prefect", "server", "start", "--no-prompt"]


def _print_banner(host: str, port: int, database_url: str | None, home: str | None) -> None:
    ui = api_url(host, port).removesuffix("/api")
    db = (
        _redact(database_url)
        if database_url
        else f"SQLite under {home or os.environ.get('PREFECT_HOME', '~/.prefect')}"
    )
    print(
        f"Prefect UI:  {ui}\nAPI:         {ui}/api\nDatabase:    {db}\nSend runs here with:  export PREFECT_API_URL={ui}/api",
        flush=True,
    )


def _redact(url: str) -> str:
    """The database URL without its password."""
    scheme, sep, rest = url.partition("://")
    creds, at, tail = rest.rpartition("@")
    if at and ":" in creds:
        creds = creds.split(":", 1)[0] + ":***"
    return f"{scheme}{sep}{creds}{at}{tail}"


def health(url: str, timeout: float = 2.0) -> bool:
    """Whether the API at ``url`` (…/api) answers its health check."""
    try:
        with urllib.request.urlopen(f"{url.rstrip('/')}/health", timeout=timeout) as response:
            return response.status == 200 and response.read().strip().lower() == b"true"
    except (urllib.error.URLError, OSError, ValueError):
        return False


class ServerProcess:
    """A ``prefect server start`` child process (its own session, so the whole group stops)."""

    def __init__(self, host: str, port: int, env: dict[str, str], log_path: Path):
        self.host, self.port, self.log_path = host, port, log_path
        self.url = api_url(host, port)
        self.ui_url = self.url.removesuffix("/api")
        self._log = open(log_path, "ab")
        self.process = subprocess.Popen(
            _server_command(),
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def log_tail(self, chars: int = 4000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def wait_healthy(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(
                    f"the Prefect server exited with code {self.process.returncode} before it was healthy; log {self.log_path}:\n{self.log_tail()}"
                )
            if health(self.url):
                return
            time.sleep(0.25)
        self.stop()
        raise RuntimeError(
            f"the Prefect server at {self.url} was not healthy after {timeout:.0f} s; log {self.log_path}:\n{self.log_tail()}"
        )

    def stop(self, timeout: float = 20.0) -> None:
        if self.process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait(10)
        self._log.close()


def start_server(
    host: str = "127.0.0.1",
    port: int = 4200,
    database_url: str | None = None,
    foreground: bool = True,
    home: str | os.PathLike | None = None,
    ui_api_url: str | None = None,
    timeout: float = 120.0,
) -> int | ServerProcess:
    """Start a Prefect server and print its UI URL.

    SQLite under ``PREFECT_HOME`` (``home``, default the current one) unless ``database_url``
    (``postgresql+asyncpg://user:password@host:5432/prefect``; default
    ``$PREFECT_API_DATABASE_CONNECTION_URL``) is given. ``host`` defaults to the
    loopback; bind ``0.0.0.0`` only inside a container or on a trusted network, and then pass
    ``ui_api_url`` as the browser will reach it (e.g. ``http://my-host:4200/api``).

    ``foreground=True`` runs until interrupted and returns the server's exit code (0 on Ctrl-C).
    ``foreground=False`` returns a healthy ``ServerProcess`` that the caller stops with ``.stop()``.
    """
    # Unset arguments fall back on the settings already in the environment (a user's exports).
    database_url = (
        database_url
        or os.environ.get("PREFECT_API_DATABASE_CONNECTION_URL")
        or os.environ.get("PREFECT_SERVER_DATABASE_CONNECTION_URL")
    )
    ui_api_url = ui_api_url or os.environ.get("PREFECT_SERVER_UI_API_URL") or os.environ.get("PREFECT_UI_API_URL")
    env = server_env(host, port, database_url, home, ui_api_url)
    # Also in this process's environment, for what it starts next (prefect commands, workers).
    for key in (
        "PREFECT_SERVER_API_HOST",
        "PREFECT_SERVER_API_PORT",
        "PREFECT_SERVER_ANALYTICS_ENABLED",
        "DO_NOT_TRACK",
    ):
        os.environ[key] = env[key]
    if database_url:
        os.environ["PREFECT_API_DATABASE_CONNECTION_URL"] = database_url
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as exc:
            raise InputError(
                f"{host}:{port}",
                f"cannot listen there ({exc.strerror}): is another server running? pick another --port",
            ) from exc
    prefect_home = env.get("PREFECT_HOME")
    if prefect_home:
        Path(prefect_home).mkdir(parents=True, exist_ok=True)
    if not foreground:
        log_dir = Path(prefect_home or tempfile.mkdtemp(prefix="skelgen4d-prefect-"))
        server = ServerProcess(host, port, env, log_dir / "server.log")
        server.wait_healthy(timeout)
        _print_banner(host, port, database_url, prefect_home)
        return server
    _print_banner(host, port, database_url, prefect_home)
    process = subprocess.Popen(_server_command(), env=env, stdin=subprocess.DEVNULL)
    # SIGTERM/SIGHUP to this process only (docker stop, systemd, a closed terminal) stop the server too.
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGHUP):
            previous[sig] = signal.signal(sig, lambda signum, frame: process.send_signal(signum))
    try:
        return process.wait()
    except KeyboardInterrupt:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(20)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def running_server(
    port: int | None = None,
    database_url: str | None = None,
    home: str | os.PathLike | None = None,
    host: str = "127.0.0.1",
    timeout: float = 120.0,
) -> Iterator[str]:
    """A Prefect server subprocess for the block; yields its API URL (``http://127.0.0.1:PORT/api``).

    ``port`` defaults to a free one, ``home`` (its ``PREFECT_HOME``: SQLite database, server.log)
    to a temporary folder removed afterwards. Point clients at it with ``use_server(url)``.
    """
    owned_home = None
    if home is None:
        owned_home = tempfile.TemporaryDirectory(prefix="skelgen4d-prefect-")
        home = owned_home.name
    Path(home).mkdir(parents=True, exist_ok=True)
    port = port or free_port(host)
    server = ServerProcess(host, port, server_env(host, port, database_url, home), Path(home) / "server.log")
    try:
        server.wait_healthy(timeout)
        yield server.url
    finally:
        server.stop()
        if owned_home is not None:
            owned_home.cleanup()


def _drain_api_workers() -> None:
    """Send the queued logs and events to the current server and stop their background workers.

    They keep the client of the server they started with: left running, they would post to a
    server that has gone (and retry at exit) or to the wrong one after a switch.
    """
    import inspect

    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker
    from prefect.utilities.asyncutils import run_coro_as_sync

    async def drain() -> None:
        for drain_all in (APILogWorker.drain_all, EventsWorker.drain_all):
            result = drain_all(timeout=30, at_exit=False)
            if inspect.isawaitable(result):
                await result

    try:
        run_coro_as_sync(drain())
    except Exception as exc:  # best effort: never hide the block's own outcome
        print(f"warning: could not flush Prefect logs/events: {exc}", file=sys.stderr)


@contextlib.contextmanager
def use_server(url: str) -> Iterator[str]:
    """Send this process's flow runs (and its child processes', e.g. Dask workers) to ``url``."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    previous = os.environ.get("PREFECT_API_URL")
    os.environ["PREFECT_API_URL"] = url
    try:
        with temporary_settings({PREFECT_API_URL: url}):
            try:
                yield url
            finally:
                _drain_api_workers()
    finally:
        if previous is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = previous
