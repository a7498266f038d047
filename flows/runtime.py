"""Where tasks run: a Dask task runner with one BLAS/torch/numba thread per worker, and a Prefect
API server on loopback that the parent and every Dask worker share.

Why (measured, see DESIGN.md): two workers with two threads each on two cores slowed a small torch
pipeline 60x; and Prefect's ephemeral mode starts an API server (9-18 s, sqlite) inside every
process that has no ``PREFECT_API_URL``, Dask workers included ("database is locked" errors).

Usage::

    with ensure_prefect_server():          # reuses PREFECT_API_URL when set
        pairwise_flows(store, address=None, n_workers=2)

or give a flow ``task_runner=dask_task_runner(...)`` (``.with_options``).
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


from .worker_setup import (  # noqa: F401  (public here too, as before)
    ENGINE_LOG_ENV,
    ENGINE_LOGGERS,
    QUIET_ENGINE_LOGGERS,
    THREAD_ENV,
    drain_prefect_services,
    limit_threads,
    route_engine_logs,
    warm_worker,
)

log = logging.getLogger("consistentex")

#: The script that ends a temporary server when its run dies (:mod:`consistentex.flows.watchdog`).
WATCHDOG = Path(__file__).with_name("watchdog.py")

def current_api_url() -> str | None:
    """The Prefect API this process talks to (``PREFECT_API_URL`` or a temporary setting such as
    the one ``prefect_test_harness`` makes); None in ephemeral mode."""
    from prefect.settings import get_current_settings

    url = get_current_settings().api.url
    return str(url) if url else (os.environ.get("PREFECT_API_URL") or None)


def worker_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """Environment for Dask worker processes: one thread per library, this process's Prefect API
    (so that workers never start an ephemeral server), analytics off."""
    env = dict(THREAD_ENV)
    env["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
    url = current_api_url()
    if url:
        env["PREFECT_API_URL"] = url
    for k in ("PYOPENGL_PLATFORM", "PREFECT_HOME", "CONSISTENTEX_MESHES", "PREFECT_API_SSL_CERT_FILE", ENGINE_LOG_ENV):
        if os.environ.get(k):
            env[k] = os.environ[k]
    env.update(extra or {})
    return env


def worker_report() -> dict:
    """What this process runs with: pid, thread env vars, numba/torch threads, Prefect API URL.
    (Run it in a worker, e.g. ``client.run(worker_report)``, to check a cluster's setup.)"""
    rep = {"pid": os.getpid(), "env": {k: os.environ.get(k) for k in (*THREAD_ENV, "PREFECT_API_URL")},
           "api_url": current_api_url()}
    try:
        import numba

        rep["numba_threads"] = numba.get_num_threads()
    except ImportError:
        pass
    if "torch" in sys.modules:
        rep["torch_threads"] = sys.modules["torch"].get_num_threads()
    return rep


def dask_task_runner(address: str | None = None, n_workers: int = 2, warm: bool = False,
                     store_path: str | None = None):
    """A Dask task runner (``prefect_dask.DaskTaskRunner``) for coarse, CPU-bound tasks.

    Parameters
    ----------
    address : scheduler address of an existing Dask cluster (``tcp://host:8786``); None starts a
        ``distributed.LocalCluster`` of ``n_workers`` processes with one thread each.
    n_workers : workers of the local cluster (ignored with ``address``).
    warm : start :func:`warm_worker` on every worker as soon as the runner starts (with
        ``store_path``, the run's mesh is loaded too).

    Every worker gets :func:`worker_env` (one BLAS/torch/numba thread, this process's Prefect API
    URL): a local cluster through its nannies' ``env`` (set before the worker process starts), an
    existing cluster through the :class:`WorkerSetup` plugin (which also caps thread pools the
    workers loaded before).
    """
    from .dask_runner import ConsistentexDaskTaskRunner

    _route_after_distributed()
    env = worker_env()
    if address:
        return ConsistentexDaskTaskRunner(address=address, worker_env=env, warm=warm, store_path=store_path)
    return ConsistentexDaskTaskRunner(cluster_class="distributed.LocalCluster",
                                      cluster_kwargs=_local_cluster_kwargs(n_workers, env), worker_env=env, warm=warm,
                                      store_path=store_path)


def start_local_cluster(n_workers: int = 2, store_path: str | None = None, env: dict[str, str] | None = None):
    """A ``distributed.LocalCluster`` as :func:`dask_task_runner` would start it (same workers,
    environment and setup, warmed up with the run's mesh), started in a thread of its own, so
    that a run's stages go on while its workers start (3-8 s on two cores). Returns a
    :class:`~consistentex.flows.dask_runner.BackgroundCluster`: give its ``address`` to
    :func:`dask_task_runner` (which then waits for it) and close it when done. ``env``: more
    for the workers' environment (e.g. the API of a server that does not answer yet)."""
    from .dask_runner import BackgroundCluster

    _route_after_distributed()
    env = worker_env(env)
    return BackgroundCluster(_local_cluster_kwargs(n_workers, env), env, store_path=store_path).start()


def _route_after_distributed() -> None:
    engine_log = os.environ.get(ENGINE_LOG_ENV)
    if engine_log:  # importing distributed added a terminal handler to its logger: back to the file
        route_engine_logs(engine_log)  # (the cluster keeps its handlers at warnings and up)


def _local_cluster_kwargs(n_workers: int, env: dict) -> dict:
    """``LocalCluster`` arguments of the runs' local clusters (and the dask config they need)."""
    # Two defaults of distributed slow these long numpy/numba tasks down (pair_flow on the mug at
    # 512x512, 16 pairs on 2 workers: 1.38 s per pair in a plain process, 1.95 s in a default
    # worker, 1.53 s with both changes; plain-Dask fan-out 16.4 s -> 13.5 s):
    # - the nannies' MALLOC_TRIM_THRESHOLD_=65536 turns off glibc's dynamic mmap threshold, so
    #   every large temporary is mmapped and unmapped again (None unsets it, as documented);
    # - the statistical profiler samples every thread's stack every 10 ms, holding the GIL.
    # Workers of a local cluster inherit this config; an existing cluster keeps its own.
    import dask

    dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                     "distributed.worker.profile.enabled": False})
    return {"n_workers": int(n_workers), "threads_per_worker": 1, "processes": True, "env": env,
            "dashboard_address": ":0"}  # a free port (8787 may be another cluster's)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _healthy(url: str, timeout: float = 2.0) -> bool:
    try:
        with urllib.request.urlopen(f"{url}/health", timeout=timeout) as r:
            return r.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


class TemporaryServer:
    """A run's own Prefect API server on loopback, started by :meth:`start` (a few ms: the
    process only) and used once it answers (:meth:`wait`), so that the run does other work
    while it starts (5-9 s on two cores).

    ``prefect server start --host 127.0.0.1 --port <port>`` runs with ``PREFECT_HOME`` = ``home``
    (a temporary folder by default, removed with it), analytics and the services a run does not
    need off (:data:`LOOPBACK_SERVER_ENV`), from a copy of a migrated database when there is one
    (:func:`_template_db`), in a session of its own under the watchdog
    (:mod:`consistentex.flows.watchdog`): a Ctrl-C reaches the run, which stops it in order, and
    a run that dies without doing so (SIGKILL) takes it along. Nothing of Prefect is imported.
    """

    def __init__(self, home: str | os.PathLike | None = None, port: int | None = None):
        self.port = int(port or _free_port())
        self.url = f"http://127.0.0.1:{self.port}/api"
        self.own_home = home is None
        self.home = Path(home) if home else Path(tempfile.mkdtemp(prefix="consistentex-prefect-"))
        self.home.mkdir(parents=True, exist_ok=True)
        self.log_path = self.home / "server.log"
        self.template = _template_db() if self.own_home and _default_database() else None
        self.proc: subprocess.Popen | None = None
        self.started = self.ready_seconds = self._first = None
        self.ca_file = None if os.environ.get("PREFECT_API_SSL_CERT_FILE") else _small_ca_file(self.home)

    @classmethod
    def start(cls, home: str | os.PathLike | None = None, port: int | None = None) -> "TemporaryServer":
        """Start the server process now; returns at once (see :meth:`wait`)."""
        srv = cls(home, port)
        env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
        env.update(PREFECT_HOME=str(srv.home), PREFECT_SERVER_ANALYTICS_ENABLED="false", PREFECT_UI_ENABLED="false",
                   **LOOPBACK_SERVER_ENV)
        if srv.template is not None and srv.template.is_file():
            shutil.copyfile(srv.template, srv.home / "prefect.db")
        server = [sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1", "--port", str(srv.port),
                  "--no-ui", "--analytics-off"]
        rm = ["--rm", str(srv.home)] if srv.own_home else []  # removed by the watchdog too: a killed run leaves none
        srv.started = time.perf_counter()
        with open(srv.log_path, "wb") as log_file:
            srv.proc = subprocess.Popen([sys.executable, str(WATCHDOG), str(os.getpid()), *rm, "--", *server],
                                        env=env, stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT,
                                        start_new_session=True)
        return srv

    def client_env(self) -> dict[str, str]:
        """The environment of a process that will use this server (a Dask worker started before
        it answers): its API URL and small CA file."""
        return {"PREFECT_API_URL": self.url, **({"PREFECT_API_SSL_CERT_FILE": self.ca_file} if self.ca_file else {})}

    def answers(self) -> bool:
        """Whether it answers: ``/health`` (one probe), then its first API queries, sent from a
        thread (:func:`_first_queries`: the first costs the server 0.5 s, which a run's first
        flow would otherwise wait for); True from then on."""
        if self.ready_seconds is None:
            if self._first is None and _healthy(self.url, timeout=0.5):
                import threading

                self._first = threading.Thread(target=_first_queries, args=(self.url,), daemon=True,
                                               name="consistentex-server-first-queries")
                self._first.start()
            if self._first is not None and not self._first.is_alive():
                self._ready()
        return self.ready_seconds is not None

    def wait(self, timeout: float = 120.0) -> float:
        """Block until it answers; returns the seconds from its start to its first answer.
        Raises ``RuntimeError`` (with its log's tail) when it exits or does not answer within
        ``timeout`` s of its start."""
        while not self.answers():
            if self.proc.poll() is not None or time.perf_counter() - self.started > timeout:
                try:
                    tail = self.log_path.read_text(errors="replace")[-2000:]
                except OSError:  # the watchdog removed the home once the server had ended
                    tail = "(its log went with its temporary home)"
                why = (f"exited with {self.proc.returncode}" if self.proc.poll() is not None
                       else f"did not answer in {timeout:.0f} s")
                raise RuntimeError(f"Prefect server on {self.url} {why}; log {self.log_path}:\n{tail}")
            time.sleep(0.1)
        return self.ready_seconds

    def _ready(self) -> None:
        self.ready_seconds = time.perf_counter() - self.started
        log.info("Prefect server at %s up in %.1f s", self.url, self.ready_seconds)
        if self.template is not None and not self.template.is_file():
            _save_template(self.home / "prefect.db", self.template)

    def stop(self) -> None:
        """Stop it (if it runs) and remove its temporary home. Idempotent."""
        if self.proc is not None:
            _stop(self.proc)
        if self.own_home:
            shutil.rmtree(self.home, ignore_errors=True)


def _first_queries(url: str, timeout: float = 10.0) -> None:
    """Read-only queries of what a flow run's start reads and writes (flow runs, task runs), so
    that the server has loaded those paths before the run's first flow asks."""
    import json

    for path in ("flow_runs/filter", "task_runs/filter"):
        req = urllib.request.Request(f"{url}/{path}", data=json.dumps({"limit": 1}).encode(), method="POST",
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                r.read()
        except (urllib.error.URLError, OSError, ValueError):
            return  # the flow will say what is wrong


@contextmanager
def ensure_prefect_server(home: str | os.PathLike | None = None, port: int | None = None,
                          timeout: float = 120.0, server: TemporaryServer | None = None) -> Iterator[str]:
    """A Prefect API for this process and its Dask workers; yields its URL.

    When ``PREFECT_API_URL`` is set (environment or temporary setting), that server is used and
    nothing is started. Otherwise a :class:`TemporaryServer` (``server``, started earlier by the
    caller, or one started now with ``home`` and ``port``) is waited for; once ``/api/health``
    answers, ``PREFECT_API_URL`` is set for this process (environment, inherited by workers
    started later, and Prefect's settings) until the block exits, when the server is stopped.

    Raises ``RuntimeError`` when the server exits or does not answer within ``timeout`` s of its
    start (its log tail is in the message).
    """
    url = current_api_url()
    if url:
        yield url
        return
    from prefect.settings import PREFECT_API_SSL_CERT_FILE, PREFECT_API_URL, temporary_settings

    saved = {k: os.environ.get(k) for k in ("PREFECT_API_URL", "PREFECT_API_SSL_CERT_FILE")}
    server = server or TemporaryServer.start(home, port)
    try:
        ensure_prefect_server.last_start_seconds = server.wait(timeout)
        url = server.url
        updates = {PREFECT_API_URL: url}
        os.environ["PREFECT_API_URL"] = url
        if not saved["PREFECT_API_SSL_CERT_FILE"] and server.ca_file:
            os.environ["PREFECT_API_SSL_CERT_FILE"] = server.ca_file
            updates[PREFECT_API_SSL_CERT_FILE] = server.ca_file
        with temporary_settings(updates=updates):
            yield url
    finally:
        drain_prefect_services()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()


#: Services a private per-run API server does not need (no deployments, schedules, workers or
#: automations): they woke every 5-20 s, 1.2 s of CPU per idle 20 s against 0.7 s without them.
#: What a run records (events, task and flow runs) stays.
LOOPBACK_SERVER_ENV = {f"PREFECT_SERVER_SERVICES_{k}_ENABLED": "false" for k in (
    "SCHEDULER", "LATE_RUNS", "FOREMAN", "PAUSE_EXPIRATIONS", "REPOSSESSOR", "CANCELLATION_CLEANUP", "TRIGGERS",
    "CLEANUP_RECONCILER")}


def _default_database() -> bool:
    """Whether the server would use its default sqlite file ``$PREFECT_HOME/prefect.db``."""
    return not any(os.environ.get(k) for k in ("PREFECT_API_DATABASE_CONNECTION_URL",
                                               "PREFECT_SERVER_DATABASE_CONNECTION_URL"))


def _template_db() -> Path:
    """Where a freshly migrated, empty Prefect database is kept, per Prefect version: a new server
    starting from a copy skips the migrations (measured: 13.9 s -> 5.7 s to a healthy API).
    (The version from the package's metadata: importing Prefect here would cost 1.5 s.)"""
    from importlib.metadata import version

    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "consistentex"
    return cache / f"prefect-{version('prefect')}-empty.db"


def _save_template(db: Path, template: Path) -> None:
    """Snapshot the just-migrated database (sqlite's online backup; the server may be writing)."""
    import sqlite3

    try:
        template.parent.mkdir(parents=True, exist_ok=True)
        tmp = template.with_name(f"{template.name}.{os.getpid()}.tmp")
        with sqlite3.connect(db) as src, sqlite3.connect(tmp) as dst:
            src.backup(dst)
        os.replace(tmp, template)
    except (OSError, sqlite3.Error) as exc:  # only start-up time is lost
        log.debug("could not keep a Prefect database template at %s: %s", template, exc)


def _small_ca_file(home: Path) -> str | None:
    """A one-certificate trust store for the plain-HTTP loopback API.

    Prefect's client builds a verifying SSL context for every client it creates, even for
    ``http://`` URLs: 17 ms idle, 40-80 ms on two busy cores, twice per task run in a Dask
    worker. TLS is never negotiated with this server, so any valid CA file will do; the first
    certificate of certifi's bundle loads in 0.4 ms.
    """
    try:
        import certifi

        pem = Path(certifi.where()).read_text()
        end = "-----END CERTIFICATE-----"
        one = pem[pem.index("-----BEGIN CERTIFICATE-----"):pem.index(end) + len(end)]
        path = home / "loopback-ca.pem"
        path.write_text(one + "\n")
        return str(path)
    except (ImportError, OSError, ValueError):
        return None


ensure_prefect_server.last_start_seconds = None


def _stop(proc: subprocess.Popen, grace: float = 15.0) -> None:
    """Stop the server we started: SIGTERM to its own process group (the watchdog passes it on
    and waits for the server), SIGKILL after ``grace`` s."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)  # the group is the server's own (start_new_session)
        proc.wait(grace)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(5)
    except ProcessLookupError:
        pass
