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

    engine_log = os.environ.get(ENGINE_LOG_ENV)
    if engine_log:  # importing distributed added a terminal handler to its logger: back to the file
        route_engine_logs(engine_log)  # (the cluster keeps its handlers at warnings and up)
    env = worker_env()
    if address:
        return ConsistentexDaskTaskRunner(address=address, worker_env=env, warm=warm, store_path=store_path)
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
    return ConsistentexDaskTaskRunner(
        cluster_class="distributed.LocalCluster",
        cluster_kwargs={"n_workers": int(n_workers), "threads_per_worker": 1, "processes": True, "env": env,
                        "dashboard_address": ":0"},  # a free port (8787 may be another cluster's)
        worker_env=env, warm=warm, store_path=store_path,
    )


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _healthy(url: str) -> bool:
    try:
        with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
            return r.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


@contextmanager
def ensure_prefect_server(home: str | os.PathLike | None = None, port: int | None = None,
                          timeout: float = 120.0) -> Iterator[str]:
    """A Prefect API for this process and its Dask workers; yields its URL.

    When ``PREFECT_API_URL`` is set (environment or temporary setting), that server is used and
    nothing is started. Otherwise ``prefect server start --host 127.0.0.1 --port <port>`` runs as
    a subprocess with ``PREFECT_HOME`` = ``home`` (a temporary folder by default, removed at
    exit), analytics off; once ``/api/health`` answers, ``PREFECT_API_URL`` is set for this
    process (environment, inherited by workers started later, and Prefect's settings) until
    the block exits, when the server is stopped.

    Raises ``RuntimeError`` when the server exits or does not answer within ``timeout`` s (its log
    tail is in the message).
    """
    url = current_api_url()
    if url:
        yield url
        return
    from prefect.settings import PREFECT_API_SSL_CERT_FILE, PREFECT_API_URL, temporary_settings

    port = port or _free_port()
    own_home = home is None
    home_dir = Path(home) if home else Path(tempfile.mkdtemp(prefix="consistentex-prefect-"))
    home_dir.mkdir(parents=True, exist_ok=True)
    url = f"http://127.0.0.1:{port}/api"
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(PREFECT_HOME=str(home_dir), PREFECT_SERVER_ANALYTICS_ENABLED="false", PREFECT_UI_ENABLED="false",
               **LOOPBACK_SERVER_ENV)
    template = _template_db() if own_home and _default_database() else None
    if template is not None and template.is_file():
        shutil.copyfile(template, home_dir / "prefect.db")
    log_path = home_dir / "server.log"
    t0 = time.perf_counter()
    server = [sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1", "--port", str(port),
              "--no-ui", "--analytics-off"]
    with open(log_path, "wb") as log_file:
        # In a session of its own (a Ctrl-C reaches the run, which then stops it in order), under
        # a watchdog that ends it when this process dies without doing so (SIGKILL, an unhandled
        # SIGTERM): no server outlives its run.
        rm = ["--rm", str(home_dir)] if own_home else []  # removed by the watchdog too: a killed run leaves none
        proc = subprocess.Popen([sys.executable, str(WATCHDOG), str(os.getpid()), *rm, "--", *server],
                                env=env, stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT,
                                start_new_session=True)
    saved = {k: os.environ.get(k) for k in ("PREFECT_API_URL", "PREFECT_API_SSL_CERT_FILE")}
    try:
        while not _healthy(url):
            if proc.poll() is not None or time.perf_counter() - t0 > timeout:
                try:
                    tail = log_path.read_text(errors="replace")[-2000:]
                except OSError:  # the watchdog removed the home once the server had ended
                    tail = "(its log went with its temporary home)"
                why = f"exited with {proc.returncode}" if proc.poll() is not None else f"did not answer in {timeout:.0f} s"
                raise RuntimeError(f"Prefect server on {url} {why}; log {log_path}:\n{tail}")
            time.sleep(0.25)
        ensure_prefect_server.last_start_seconds = time.perf_counter() - t0
        log.info("Prefect server at %s up in %.1f s", url, ensure_prefect_server.last_start_seconds)
        if template is not None and not template.is_file():
            _save_template(home_dir / "prefect.db", template)
        updates = {PREFECT_API_URL: url}
        os.environ["PREFECT_API_URL"] = url
        if not saved["PREFECT_API_SSL_CERT_FILE"]:
            ca = _small_ca_file(home_dir)
            if ca:
                os.environ["PREFECT_API_SSL_CERT_FILE"] = ca
                updates[PREFECT_API_SSL_CERT_FILE] = ca
        with temporary_settings(updates=updates):
            yield url
    finally:
        drain_prefect_services()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        _stop(proc)
        if own_home:
            shutil.rmtree(home_dir, ignore_errors=True)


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
    starting from a copy skips the migrations (measured: 13.9 s -> 5.7 s to a healthy API)."""
    import prefect

    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "consistentex"
    return cache / f"prefect-{prefect.__version__}-empty.db"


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
