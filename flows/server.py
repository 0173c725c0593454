"""A real Prefect server for the dataset flow: the UI (runs, artifacts), deployments, workers, Dask.

``start_server`` is what ``skelgen4d server`` runs: ``prefect server start`` with our settings
(SQLite under ``PREFECT_HOME`` by default, PostgreSQL with ``database_url``), bound to 127.0.0.1
unless told otherwise. ``running_server`` starts one as a subprocess for the length of a ``with``
block (tests, and runs on the Dask runner, whose worker processes cannot reach the ephemeral
server that a plain ``skelgen4d dataset run`` starts inside its own process). ``ephemeral_server``
is the API-only server a run uses when no ``PREFECT_API_URL`` is set, started and owned by the run
itself instead of by Prefect.

Every server child runs under a parent watchdog (``python -m skelgen4d.flows.server --watch-parent
PID MODULE ARGS...``): when the process that started it dies, even by SIGKILL, which runs no
``atexit`` hook and no ``finally``, the server stops within a second. Prefect's own ephemeral
server (``SubprocessASGIServer``, stopped by an ``atexit`` hook) outlived 4 of 5 killed runs.

The server is configured through the environment, never ``--port``: the UI is a static page that
calls the API URL it is given (``PREFECT_SERVER_UI_API_URL``, else ``PREFECT_API_URL``, else
``PREFECT_SERVER_API_HOST``:``PREFECT_SERVER_API_PORT``), so the port must be in the settings.
"""

from __future__ import annotations

import contextlib
import os
import runpy
import shutil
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
    """The API URL of a server on ``host``:``port`` (``http://HOST:PORT/api``)."""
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


# Seconds between the watchdog's looks at its parent, and the grace a server gets to stop on SIGTERM.
WATCH_INTERVAL = 0.25
STOP_GRACE = 10.0


def watched_command(
    module: str, *args: str, parent: int | None = None, scratch: str | os.PathLike | None = None
) -> list[str]:
    """The command that runs ``python -m MODULE ARGS`` under the parent watchdog (:func:`watch_parent`).

    Parameters
    ----------
    module : the module to run as ``__main__`` (``prefect``, ``uvicorn``); args : its arguments
    parent : the process whose death stops the child (default: this process)
    scratch : a temporary folder of the parent's (the server's log, home) that the watchdog
        removes when the parent dies, since a SIGKILLed parent cannot
    """
    parent = os.getpid() if parent is None else parent
    owned = ["--scratch", str(scratch)] if scratch is not None else []
    return [sys.executable, "-m", "skelgen4d.flows.server", "--watch-parent", str(parent), *owned, module, *args]


def watch_parent(
    parent: int,
    interval: float = WATCH_INTERVAL,
    grace: float = STOP_GRACE,
    scratch: str | os.PathLike | None = None,
) -> threading.Thread:
    """Stop this process when ``parent`` is no longer its parent (it died: the child was re-parented).

    A daemon thread polls ``os.getppid()``; on a change it removes ``scratch`` (if given), sends
    this process SIGTERM (a server shuts down cleanly) and, if it is still alive ``grace`` seconds
    later, leaves with exit 1. The folder goes first: this process's open files in it stay usable
    until it exits, and after SIGTERM there may be no time left. Polling, not
    ``PR_SET_PDEATHSIG``: that signal fires when the parent *thread* that forked the child exits,
    so a server started from a short-lived worker thread would be killed while its run goes on.
    """

    def run() -> None:
        while os.getppid() == parent:
            time.sleep(interval)
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(grace)
        os._exit(1)

    thread = threading.Thread(target=run, name="skelgen4d-parent-watchdog", daemon=True)
    thread.start()
    return thread


def _watched_main(argv: list[str]) -> None:
    """``--watch-parent PID [--scratch DIR] MODULE ARGS...``: run MODULE as ``__main__`` while PID lives."""
    if len(argv) < 3 or argv[0] != "--watch-parent" or not argv[1].isdigit():
        raise SystemExit("usage: python -m skelgen4d.flows.server --watch-parent PID [--scratch DIR] MODULE [ARGS...]")
    parent, rest = int(argv[1]), argv[2:]
    scratch = None
    if rest[0] == "--scratch" and len(rest) >= 3:
        scratch, rest = rest[1], rest[2:]
    if os.getppid() != parent:  # the parent died before this child got here
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
        raise SystemExit(1)
    watch_parent(parent, scratch=scratch)
    module = rest[0]
    sys.argv = [module, *rest[1:]]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


def _server_command(scratch: str | os.PathLike | None = None) -> list[str]:
    return watched_command("prefect", "server", "start", "--no-prompt", scratch=scratch)


def _ephemeral_command(port: int, scratch: str | os.PathLike | None = None) -> list[str]:
    """The API-only server Prefect's ``SubprocessASGIServer`` runs, under the parent watchdog."""
    import prefect

    return watched_command(
        "uvicorn",
        "--app-dir",
        str(prefect.__module_path__.parent),
        "--factory",
        "prefect.server.api.server:create_app",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--log-level",
        "error",
        "--lifespan",
        "on",
        scratch=scratch,
    )


def _print_banner(host: str, port: int, database_url: str | None, home: str | None) -> None:
    ui = api_url(host, port).removesuffix("/api")
    db = (
        _redact(database_url)
        if database_url
        else f"SQLite under {home or os.environ.get('PREFECT_HOME', '~/.prefect')}"
    )
    print(
        f"Prefect UI:  {ui}\nAPI:         {ui}/api\nDatabase:    {db}\n"
        f"Send runs here with:  export PREFECT_API_URL={ui}/api",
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
    """A server child process (``prefect server start`` unless ``command`` says otherwise), in its
    own session so that the whole group stops, under the parent watchdog.

    Parameters
    ----------
    host, port : where it listens; env : its environment; log_path : its stdout and stderr
    command : the command line (default :func:`_server_command`)
    """

    def __init__(self, host: str, port: int, env: dict[str, str], log_path: Path, command: list[str] | None = None):
        self.host, self.port, self.log_path = host, port, log_path
        self.url = api_url(host, port)
        self.ui_url = self.url.removesuffix("/api")
        self._log = open(log_path, "ab")  # noqa: SIM115 - the child writes to it until stop()
        self.process = subprocess.Popen(
            command or _server_command(),
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def log_tail(self, chars: int = 4000) -> str:
        """The last ``chars`` characters of the server's log ("" when unreadable)."""
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def listens(self) -> bool:
        """Whether this server's process (or a child of it) holds the listening socket on its port."""
        import psutil

        try:
            root = psutil.Process(self.process.pid)
            processes = [root, *root.children(recursive=True)]
            return any(
                conn.status == psutil.CONN_LISTEN and conn.laddr and conn.laddr.port == self.port
                for process in processes
                for conn in process.net_connections(kind="inet")
            )
        except psutil.Error:
            return False

    def wait_healthy(self, timeout: float = 120.0) -> None:
        """Return when the API answers its health check; RuntimeError (with the log) when the
        server exits first or is not healthy after ``timeout`` seconds (it is stopped then)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(
                    f"the Prefect server exited with code {self.process.returncode} before it was healthy; "
                    f"log {self.log_path}:\n{self.log_tail()}"
                )
            # Healthy only when the answer comes from this server: a port taken between free_port()
            # and the bind would otherwise pass another server's health check, and the run would
            # lose its API when that one stops.
            if health(self.url) and self.listens():
                return
            time.sleep(0.25)
        self.stop()
        raise RuntimeError(
            f"the Prefect server at {self.url} was not healthy after {timeout:.0f} s; "
            f"log {self.log_path}:\n{self.log_tail()}"
        )

    def stop(self, timeout: float = 20.0) -> None:
        """SIGTERM to the server's process group, SIGKILL after ``timeout`` seconds; closes the log."""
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
    env = server_env(host, port, database_url, home)
    command = _server_command(scratch=home if owned_home is not None else None)
    server = ServerProcess(host, port, env, Path(home) / "server.log", command)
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


def configured_api_url() -> str | None:
    """The Prefect API URL this process's flow runs go to (environment or profile), None for none."""
    if os.environ.get("PREFECT_API_URL"):
        return os.environ["PREFECT_API_URL"]
    from prefect.settings import get_current_settings

    return get_current_settings().api.url or None


@contextlib.contextmanager
def ephemeral_server(timeout: float = 120.0) -> Iterator[ServerProcess | None]:
    """The API server a run without a configured one uses, started and owned by this process.

    Prefect would start its own ephemeral server (``SubprocessASGIServer``) on the first flow call
    and stop it from an ``atexit`` hook, which a SIGKILL of the run never reaches: the server then
    runs on with nobody to stop it. This one is the same API-only server (same app, same database
    settings) run under the parent watchdog, so it stops when the block ends, and within a second
    when this process is killed. Call it from the main thread, around the whole run.

    Yields
    ------
    the :class:`ServerProcess` (its ``url`` is in ``PREFECT_API_URL`` for the block), or None when
    an API URL is configured already (nothing is started, runs go there)
    """
    if configured_api_url():
        yield None
        return
    from prefect.settings import get_current_settings

    port = free_port()
    env = {
        **os.environ,
        **get_current_settings().to_environment_variables(exclude_unset=True),
        "PREFECT_UI_ENABLED": "0",
        "PREFECT__SERVER_EPHEMERAL": "1",
        "PREFECT__SERVER_FINAL": "1",
    }
    env.pop("PREFECT_API_URL", None)
    with tempfile.TemporaryDirectory(prefix="skelgen4d-ephemeral-") as folder:
        server = ServerProcess("127.0.0.1", port, env, Path(folder) / "server.log", _ephemeral_command(port, folder))
        try:
            server.wait_healthy(timeout)
            with use_server(server.url):
                yield server
        finally:
            server.stop()


if __name__ == "__main__":
    _watched_main(sys.argv[1:])
