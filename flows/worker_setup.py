"""What runs inside a Dask worker (and the parent) to set it up: one thread per library, the
engine log, the warm-up before the first task, and the flush of Prefect's queues. No Prefect or
Dask imports at module level; :mod:`consistentex.flows.dask_runner` (the worker plugin) and
:mod:`consistentex.flows.runtime` (the runner and server wiring) both import it, neither imports
the other's module at load time.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import time
from contextlib import contextmanager
from pathlib import Path

log = logging.getLogger("consistentex")

#: One thread per worker process for every threaded library the tasks use.
THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}


#: Top-level loggers of the engines (Prefect, Dask, the web stack under them): their lines go to
#: the run's engine log (:func:`route_engine_logs`), never to the terminal.
ENGINE_LOGGERS = ("prefect", "prefect_dask", "distributed", "dask", "uvicorn", "fastapi", "httpx", "httpcore",
                  "tornado", "asyncio", "websockets", "sqlalchemy", "aiosqlite", "alembic", "docket", "fakeredis")
#: Engine loggers whose INFO lines are one per HTTP request: warnings and up only.
QUIET_ENGINE_LOGGERS = {"httpx": logging.WARNING, "httpcore": logging.WARNING}
#: Environment variable naming the engine log, so that Dask workers write there too.
ENGINE_LOG_ENV = "CONSISTENTEX_ENGINE_LOG"


def route_engine_logs(path: str | os.PathLike, level: int = logging.INFO) -> logging.Handler:
    """Send this process's engine log lines (:data:`ENGINE_LOGGERS` and their children) to the
    file ``path`` (appended; created on the first line) at ``level`` and up, and none to the
    terminal: their console handlers are removed and they stop propagating to the root logger.
    Handlers that are not streams (Prefect's API log handler, the UI's record) stay. Call it
    after Prefect is imported (its logging set-up adds a console handler); sets
    :data:`ENGINE_LOG_ENV` so that workers started later do the same. Returns the file handler."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, delay=True, encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s pid %(process)d %(levelname)-7s %(name)s: %(message)s"))
    roots = set(ENGINE_LOGGERS)
    names = [n for n in list(logging.root.manager.loggerDict) if n.split(".")[0] in roots]
    for name in names + list(roots):
        lg = logging.getLogger(name)
        for h in list(lg.handlers):
            if isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler):
                lg.removeHandler(h)
            elif isinstance(h, logging.FileHandler) and getattr(h, "_consistentex_engine", False):
                lg.removeHandler(h)  # an earlier call's file
                h.close()
    handler._consistentex_engine = True
    for name in roots:
        lg = logging.getLogger(name)
        lg.addHandler(handler)
        lg.propagate = False
        lg.setLevel(max(level, QUIET_ENGINE_LOGGERS.get(name, logging.NOTSET)))
    os.environ[ENGINE_LOG_ENV] = str(path)
    _route_engine_warnings()
    return handler


def _route_engine_warnings() -> None:
    """Python warnings raised inside an engine's package (e.g. distributed's "Port 8787 is already
    in use") go to that engine's logger (so to the engine log); every other warning is shown as
    before. Once per process."""
    import warnings

    if getattr(warnings.showwarning, "_consistentex_engine", False):
        return
    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        parts = Path(str(filename)).parts
        engine = next((p for p in parts if p in ENGINE_LOGGERS), None)
        if engine is None:
            return shown(message, category, filename, lineno, file, line)
        logging.getLogger(engine).warning("%s: %s (%s:%s)", category.__name__, message, filename, lineno)

    show._consistentex_engine = True
    warnings.showwarning = show


@contextmanager
def interrupts_stay_here():
    """Block SIGINT in this thread while the body runs, so that what the body starts (a local Dask
    cluster's loop thread, its nannies' worker processes: threads inherit the signal mask, and a
    spawned process keeps it across fork and exec) never takes a Ctrl-C itself.

    A Ctrl-C in a terminal goes to the whole foreground process group, the workers included; a
    worker that takes it prints a KeyboardInterrupt traceback over the run's one-line "interrupted"
    (:func:`consistentex.flows.cli._stoppable`). The run's own process decides: it ends at once,
    and its workers end with it. Meanwhile a SIGINT goes to a thread of this process that does not
    block it (the main thread's handler runs either way). A no-op where threads have no signal
    masks (Windows). A subprocess that a worker's task starts inherits the mask too.

    multiprocessing's resource tracker is started first: starting it later, from the cluster's
    loop thread, unblocks SIGINT in that thread (``resource_tracker.ensure_running`` blocks and
    then *unblocks* SIGINT and SIGTERM around its spawn), and the workers spawned after it would
    take a Ctrl-C again. (A tracker that dies later and is restarted from that thread does the
    same: the workers started after that take a Ctrl-C.)"""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    from multiprocessing import resource_tracker

    old = signal.pthread_sigmask(signal.SIG_BLOCK, set())  # this thread's mask as it came in
    try:
        resource_tracker.ensure_running()  # (it leaves SIGINT and SIGTERM unblocked here)
        signal.pthread_sigmask(signal.SIG_SETMASK, old | {signal.SIGINT})
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def limit_threads(n: int = 1) -> dict:
    """Cap the already-imported thread pools of this process at ``n`` (torch, numba, BLAS).

    Environment variables only act on libraries not yet loaded; this also covers workers of an
    existing cluster that imported them before. Returns what it set.
    """
    done = {}
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)
        done["torch"] = n
    if "numba" in sys.modules:
        import numba

        numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
        done["numba"] = numba.get_num_threads()
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(n)
        done["blas"] = n
    except ImportError:
        pass
    return done


def warm_worker(store_path: str | None = None) -> dict:
    """Do a fresh worker's one-time work before its first task: import the task modules (Prefect's
    task engine, zarr, numba: ~2 s), load the SIFT Flow kernels from numba's cache, and load the
    run's mesh into this process's cache (``RunContext.mesh``). Returns seconds per step."""
    done = {}
    t0 = time.perf_counter()
    import consistentex.align.pairs  # noqa: F401  (what the first pair imports)
    import consistentex.tasks.sift_pairs  # noqa: F401  (what unpickling the first task imports)

    done["imports_s"] = round(time.perf_counter() - t0, 3)
    from consistentex.align.sift_flow import warm_up

    done["kernels_s"] = round(warm_up(), 3)
    if store_path:
        from consistentex.tasks.context import RunContext

        t0 = time.perf_counter()
        RunContext.load(store_path).mesh
        done["mesh_s"] = round(time.perf_counter() - t0, 3)
    return done


def _warm_in_background(store_path: str | None) -> None:
    try:
        log.debug("worker warm-up: %s", warm_worker(store_path))
    except Exception as exc:  # a failed warm-up only costs the first task its time
        log.warning("worker warm-up failed (the first task will do it): %s", exc)


def drain_prefect_services(timeout: float = 10.0) -> None:
    """Send this process's queued Prefect logs and events now (before its API server stops)."""
    try:
        from prefect.events.worker import EventsWorker
        from prefect.logging.handlers import APILogWorker
    except ImportError:  # pragma: no cover - prefect internals moved
        return
    for service in (APILogWorker, EventsWorker):
        try:
            service.drain_all(timeout=timeout, at_exit=False)
        except Exception as exc:  # never fail a run while flushing telemetry
            log.debug("draining %s failed: %s", service.__name__, exc)
