"""A kept Prefect API server on loopback that later runs use: ``consistentex server start|stop|status``.

Prefect's temporary server costs every CLI process 5.6-6 s (12 s with a cold ``PREFECT_HOME``),
the largest cost of a single-mesh run (DESIGN.md). ``consistentex server start`` starts one
``prefect server start --host 127.0.0.1`` that outlives the command, in its own session, with its
own ``PREFECT_HOME`` (:func:`server_home`), the services a per-run server does not need turned
off (:data:`consistentex.flows.runtime.LOOPBACK_SERVER_ENV`), and writes a state file
(:func:`state_path`: url, pid, home, log, Prefect version). A later ``consistentex texture`` or
``flows`` in a process without ``PREFECT_API_URL`` calls :func:`use_kept_server`: when the
recorded server answers ``/api/health`` it sets ``PREFECT_API_URL`` (and the one-certificate CA
file) for the process and its Dask workers; otherwise nothing changes and the run behaves as
without a server (a temporary one).

This module imports no Prefect (a run that finds no server pays nothing); starting and stopping
are plain subprocess and signal work.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator

from consistentex.errors import ConsistentexError

#: Seconds one ``/api/health`` probe may take before the server counts as not answering.
HEALTH_TIMEOUT_S = 1.0


class ServerError(ConsistentexError):
    """The kept server could not be started or stopped (the message says why and where its log is)."""


@dataclass(frozen=True)
class ServerState:
    """What ``server.json`` records about the kept server.

    Attributes
    ----------
    url : str
        Its API, ``http://127.0.0.1:<port>/api``.
    pid : int
        Process id of ``prefect server start`` (leader of its own process group).
    port : int
        TCP port on 127.0.0.1.
    home : str
        Its ``PREFECT_HOME`` (database ``prefect.db``, ``server.log``, ``loopback-ca.pem``).
    log : str
        Path of its stdout/stderr log.
    ca_file : str or None
        One-certificate CA file for the client (see ``runtime._small_ca_file``); None when none.
    prefect_version : str
        Prefect version that started it.
    started : float
        Unix time it became healthy.
    """

    url: str
    pid: int
    port: int
    home: str
    log: str
    ca_file: str | None
    prefect_version: str
    started: float


@dataclass(frozen=True)
class ServerStatus:
    """Answer of :func:`server_status`: ``state`` is None when no state file exists; ``running``
    when its process is alive; ``healthy`` when its API answers ``/health``."""

    state: ServerState | None
    running: bool
    healthy: bool


def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/consistentex`` (``~/.cache/consistentex``)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "consistentex"


def state_path() -> Path:
    """The state file of the kept server: ``$CONSISTENTEX_SERVER_STATE`` when set, else
    ``<cache_dir>/server.json``."""
    if os.environ.get("CONSISTENTEX_SERVER_STATE"):
        return Path(os.environ["CONSISTENTEX_SERVER_STATE"]).expanduser()
    return cache_dir() / "server.json"


def server_home() -> Path:
    """``PREFECT_HOME`` of the kept server: ``server/`` next to the state file (apart from the
    per-run home ``prefect/``, which runs prune)."""
    return state_path().parent / "server"


def healthy(url: str, timeout: float = HEALTH_TIMEOUT_S) -> bool:
    """Whether the Prefect API at ``url`` (``.../api``) answers ``GET /health`` with 200."""
    try:
        with urllib.request.urlopen(f"{url.rstrip('/')}/health", timeout=timeout) as r:
            return r.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def gone(url: str, timeout: float = 5.0) -> bool:
    """Whether the server at ``url`` is gone: its port refuses connections (a server that is only
    slow to answer, on a loaded machine, is not gone)."""
    try:
        with urllib.request.urlopen(f"{url.rstrip('/')}/health", timeout=timeout):
            return False
    except urllib.error.HTTPError:
        return False  # it answered
    except urllib.error.URLError as exc:
        return isinstance(exc.reason, ConnectionRefusedError)
    except ConnectionRefusedError:
        return True
    except OSError:  # a timeout or a reset: slow or busy, not gone
        return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie (our own child that exited) counts as gone
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


def _is_prefect_server(pid: int) -> bool:
    """Whether ``pid`` is a ``prefect server start`` process (never signal a recycled pid)."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return _alive(pid)  # no /proc (not Linux): trust the state file
    return b"prefect" in b" ".join(argv) and b"server" in argv and b"start" in argv


def read_state() -> ServerState | None:
    """The recorded server, or None (no file, or a file this version cannot read)."""
    try:
        data = json.loads(state_path().read_text())
        return ServerState(**data)
    except (OSError, ValueError, TypeError):
        return None


def _write_state(state: ServerState) -> None:
    path = state_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(asdict(state), indent=1) + "\n")
    os.replace(tmp, path)


@contextmanager
def _state_lock(timeout: float | None = None) -> Iterator[bool]:
    """Serialize start, stop and run registrations of the kept server (two ``server start`` at
    once start one). Blocks until held; with ``timeout`` (seconds) it gives up instead and the
    block gets False (held: True)."""
    path = state_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path.with_name(path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o666)
    try:
        if timeout is None:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield True
            return
        t0 = time.perf_counter()
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                if time.perf_counter() - t0 > timeout:
                    yield False
                    return
                time.sleep(0.05)
        yield True
    finally:
        os.close(fd)


def server_status(timeout: float = HEALTH_TIMEOUT_S) -> ServerStatus:
    """The kept server's state file, whether its process lives and whether its API answers."""
    st = read_state()
    if st is None:
        return ServerStatus(None, False, False)
    running = _alive(st.pid) and _is_prefect_server(st.pid)
    return ServerStatus(st, running, running and healthy(st.url, timeout))


def kept_server_url(timeout: float = HEALTH_TIMEOUT_S) -> str | None:
    """URL of the kept server when it is healthy, else None (one health probe, about 5 ms)."""
    st = read_state()
    if st is None or not healthy(st.url, timeout):
        return None
    return st.url


def use_kept_server(timeout: float = HEALTH_TIMEOUT_S) -> str | None:
    """Point this process (and the Dask workers it starts later) at the kept server.

    Does nothing and returns None when ``PREFECT_API_URL`` is already set or no healthy kept
    server is recorded; otherwise sets ``PREFECT_API_URL`` (and ``PREFECT_API_SSL_CERT_FILE`` to
    the server's small CA file when unset) in ``os.environ`` and returns the URL. Call it before
    Prefect reads its settings (the CLI does, first thing before a flow).
    """
    if os.environ.get("PREFECT_API_URL") or os.environ.get(NO_KEPT_SERVER_ENV):
        return None
    st = read_state()
    if st is None or not healthy(st.url, timeout):
        return None
    if not _register_user():
        return None  # a start or stop of the kept server is under way: a temporary server instead
    os.environ["PREFECT_API_URL"] = st.url
    if st.ca_file and os.path.isfile(st.ca_file) and not os.environ.get("PREFECT_API_SSL_CERT_FILE"):
        os.environ["PREFECT_API_SSL_CERT_FILE"] = st.ca_file
    return st.url


# --- runs that use the kept server ----------------------------------------------------------

#: Set (to anything) in a process that must not use the kept server (a run that lost it goes
#: on with a temporary one).
NO_KEPT_SERVER_ENV = "CONSISTENTEX_NO_KEPT_SERVER"
_USER_FD: dict = {}


def users_dir() -> Path:
    """One file per process that uses the kept server, each held under an exclusive flock for
    that process's life (released by the OS however it ends): ``server.runs/`` next to the
    state file."""
    return state_path().parent / "server.runs"


def _register_user(wait_s: float = 2.0) -> bool:
    """Record this process as a user of the kept server (once per process), under the state
    lock so that a ``stop`` cannot slip in between its check and our registration. False when
    the state lock stays busy for ``wait_s`` (a start or stop is running)."""
    if "fd" in _USER_FD:
        return True
    d = users_dir()
    d.mkdir(parents=True, exist_ok=True)
    with _state_lock(timeout=wait_s) as held:
        if not held:
            return False
        st = read_state()  # a stop may have ended the server between the caller's health check and the lock
        if st is None or not _alive(st.pid) or _stopping():
            return False
        fd = os.open(d / _user_file_name(), os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # never wait while holding the state lock
            os.close(fd)
            return False
        what = " ".join(sys.argv[1:3]) or "python"
        os.write(fd, f"pid {os.getpid()} (consistentex {what}), since {time.strftime('%H:%M:%S')}".encode())
        _USER_FD["fd"] = fd
        return True


def _user_file_name() -> str:
    """This process's file in :func:`users_dir`: host and pid (processes of other hosts or pid
    namespaces may share the folder)."""
    import socket

    return f"{socket.gethostname()}-{os.getpid()}"


def release_user() -> None:
    """Stop counting this process as a user of the kept server (it no longer talks to it)."""
    fd = _USER_FD.pop("fd", None)
    if fd is not None:
        (users_dir() / _user_file_name()).unlink(missing_ok=True)
        os.close(fd)


def server_users() -> list[str]:
    """The processes using the kept server now, one line each; stale files (their process
    ended) are removed."""
    d = users_dir()
    out = []
    for f in sorted(d.glob("*")) if d.is_dir() else []:
        if f.name == _user_file_name() and "fd" in _USER_FD:
            continue
        try:
            fd = os.open(f, os.O_RDWR)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            out.append(f.read_text(errors="replace").strip() or f"pid {f.name}")
        else:
            f.unlink(missing_ok=True)
        finally:
            os.close(fd)
    return out


class ServerWatch:
    """Probe the kept server from a daemon thread while a run uses it; after ``misses`` probes
    in a row (``every`` s apart) that find it gone (:func:`gone`), call ``on_lost(url)`` once,
    from that thread. A run uses it to go on without the server (:func:`consistentex.flows.cli`)."""

    def __init__(self, url: str, on_lost, every: float = 2.0, misses: int = 3):
        import threading

        self.url, self.on_lost, self.every, self.misses = url, on_lost, every, misses
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="consistentex-server-watch", daemon=True)

    def start(self) -> "ServerWatch":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()

    def _run(self) -> None:
        missed = 0
        while not self._stop.wait(self.every):
            missed = missed + 1 if gone(self.url) else 0
            if missed >= self.misses and not self._stop.is_set():
                self.on_lost(self.url)
                return


def start_server(port: int | None = None, timeout: float = 120.0) -> tuple[ServerState, bool]:
    """Start the kept server, or find the one already running.

    Parameters
    ----------
    port : TCP port on 127.0.0.1; None picks a free one.
    timeout : seconds to wait for ``/api/health`` (the first start migrates a database, 12-14 s
        on two busy cores; later starts copy a migrated template, about 6 s).

    Returns
    -------
    (state, started) : the server's :class:`ServerState`, and False when a healthy one was
        already recorded (nothing started).

    Raises
    ------
    ServerError : the process exited or did not answer within ``timeout`` (message: the log's
        last line and its path); a recorded server that lives but does not answer.
    """
    from consistentex.flows import runtime

    with _state_lock():
        status = server_status()
        if status.healthy:
            return status.state, False
        if status.running:
            # alive but not answering (starting, or hung): give it the timeout, never a second one
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < timeout and _alive(status.state.pid):
                if healthy(status.state.url):
                    return status.state, False
                time.sleep(0.25)
            raise ServerError(f"the kept Prefect server (pid {status.state.pid}, {status.state.url}) runs but does not "
                              f"answer; stop it with `consistentex server stop` (log: {status.state.log})")
        port = int(port) if port else runtime._free_port()
        url = f"http://127.0.0.1:{port}/api"
        home = server_home()
        home.mkdir(parents=True, exist_ok=True)
        env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "PREFECT_PROFILE")}
        env.update(PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false", PREFECT_UI_ENABLED="false",
                   PREFECT_LOGGING_LEVEL="WARNING", **runtime.LOOPBACK_SERVER_ENV)
        template = runtime._template_db() if runtime._default_database() else None
        if template is not None and template.is_file() and not (home / "prefect.db").exists():
            import shutil

            shutil.copyfile(template, home / "prefect.db")
        log_path = home / "server.log"
        t0 = time.perf_counter()
        with open(log_path, "ab") as log_file:
            proc = subprocess.Popen(
                [sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1", "--port", str(port),
                 "--no-ui", "--analytics-off"],
                env=env, stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True,
                cwd=str(home))
        while not healthy(url):
            if proc.poll() is not None or time.perf_counter() - t0 > timeout:
                why = (f"exited with code {proc.returncode}" if proc.poll() is not None
                       else f"did not answer within {timeout:.0f} s")
                _kill_group(proc.pid)
                tail = [ln for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()][-1:]
                raise ServerError(f"Prefect server on {url} {why}: {tail[0].strip() if tail else 'no output'} "
                                  f"(log: {log_path})")
            time.sleep(0.25)
        if template is not None and not template.is_file():
            runtime._save_template(home / "prefect.db", template)
        import importlib.metadata

        state = ServerState(url=url, pid=proc.pid, port=port, home=str(home), log=str(log_path),
                            ca_file=runtime._small_ca_file(home),
                            prefect_version=importlib.metadata.version("prefect"), started=time.time())
        _write_state(state)
        return state, True


def _kill_group(pid: int, grace: float = 15.0) -> bool:
    """SIGTERM to the process group led by ``pid``, SIGKILL after ``grace`` s; True when it is gone."""
    try:
        os.killpg(pid, signal.SIGTERM)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < grace:
        try:
            if os.waitpid(pid, os.WNOHANG)[0] == pid:  # our own child (start failed)
                return True
        except ChildProcessError:
            pass
        if not _alive(pid):
            return True
        time.sleep(0.1)
    try:
        os.killpg(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    return True


def _stopping_path() -> Path:
    return state_path().with_name(state_path().name + ".stopping")


def _stopping() -> bool:
    """Whether a ``server stop --wait`` is waiting for the server's runs (new runs then take a
    temporary server, so that the wait ends); a mark left by a stop that died does not count."""
    try:
        pid = int(_stopping_path().read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return False
    return _alive(pid)


class ServerInUse(ServerError):
    """``stop`` was asked while runs use the kept server (the message names them)."""


def stop_server(grace: float = 15.0, force: bool = False, wait: bool = False, on_wait=None,
                poll: float = 1.0) -> ServerState | None:
    """Stop the kept server (SIGTERM to its process group, SIGKILL after ``grace`` s) and remove
    the state file. Returns the state of the server stopped, or None when none was running (a
    stale state file is removed too).

    While runs use it (:func:`server_users`) it is not stopped: :class:`ServerInUse` names them,
    unless ``wait`` (stop it once they have ended; ``on_wait(message)`` is called once) or
    ``force`` (stop it now: those runs notice within seconds and go on with a temporary server).
    """
    said = False
    try:
        while True:
            with _state_lock():
                st = read_state()
                users = server_users() if st is not None and _alive(st.pid) and not force else []
                if not users:
                    return _stop_locked(st, grace)
                if wait and not said:  # runs that start from now on take a temporary server
                    _stopping_path().write_text(f"{os.getpid()}\n")
            msg = (f"the kept Prefect server at {st.url} is in use by {len(users)} run{'s' * (len(users) > 1)} "
                   f"({'; '.join(users)})")
            if not wait:
                raise ServerInUse(f"{msg}; `consistentex server stop --wait` stops it when they end, `--force` "
                                  "stops it now (they go on with a temporary server)")
            if on_wait is not None and not said:
                on_wait(f"{msg}; waiting for them to end (new runs take a temporary server meanwhile)")
            said = True
            time.sleep(poll)
    finally:
        if said:
            _stopping_path().unlink(missing_ok=True)


def _stop_locked(st: ServerState | None, grace: float) -> ServerState | None:
    """Stop ``st``'s server and remove the state file (the caller holds the state lock)."""
    if st is None:
        state_path().unlink(missing_ok=True)
        return None
    stopped = None
    if _alive(st.pid) and _is_prefect_server(st.pid):
        if not _kill_group(st.pid, grace):
            raise ServerError(f"cannot stop the Prefect server pid {st.pid}: permission denied")
        stopped = st
    state_path().unlink(missing_ok=True)
    return stopped


def describe(status: ServerStatus) -> str:
    """One line for ``consistentex server status``."""
    st = status.state
    if st is None:
        return f"no kept server (state file {state_path()} absent); runs start a temporary one"
    if not status.running:
        return f"not running (stale state file {state_path()} of pid {st.pid}); runs start a temporary one"
    up = time.time() - st.started
    if not status.healthy:
        return f"pid {st.pid} at {st.url} runs but does not answer (log: {st.log})"
    return (f"running at {st.url} (pid {st.pid}, up {up / 60:.0f} min, Prefect {st.prefect_version}, "
            f"home {st.home}); runs without PREFECT_API_URL use it")
