"""The Dask side of the runtime wiring: the task runner that registers :class:`WorkerSetup` on its
cluster's workers. Its own module so that importing :mod:`consistentex.flows.runtime` (every CLI
run) does not import distributed and prefect_dask; :func:`consistentex.flows.runtime.dask_task_runner`
imports it when a run starts Dask; it imports only :mod:`consistentex.flows.worker_setup`."""

from __future__ import annotations

import logging
import os
from contextlib import nullcontext

from distributed.diagnostics.plugin import WorkerPlugin
from prefect_dask import DaskTaskRunner

from .worker_setup import (ENGINE_LOG_ENV, _warm_in_background, drain_prefect_services, interrupts_stay_here, limit_threads,
                           route_engine_logs)


class WorkerSetup(WorkerPlugin):
    """Sets the worker's environment (one thread per library, the Prefect API URL), caps the
    thread pools already loaded and, with ``warm``, starts :func:`warm_worker` in a background
    thread (so that a new worker imports and loads while the parent still prepares); registered
    on every worker the runner's client reaches."""

    name = "consistentex-worker-setup"

    def __init__(self, env: dict[str, str], warm: bool = False, store_path: str | None = None):
        self.env = dict(env)
        self.warm = bool(warm)
        self.store_path = store_path

    def setup(self, worker) -> None:  # noqa: D401 - distributed's hook
        os.environ.update(self.env)
        if self.env.get(ENGINE_LOG_ENV):  # this worker's engine lines go to the run's log, not its terminal
            route_engine_logs(self.env[ENGINE_LOG_ENV], level=logging.WARNING)
        limit_threads(int(self.env.get("OMP_NUM_THREADS", "1")))
        if self.warm:
            import threading

            threading.Thread(target=_warm_in_background, args=(self.store_path,), name="consistentex-warm-up",
                             daemon=True).start()

    def teardown(self, worker) -> None:
        # Flush queued Prefect logs/events while the API still answers. drain_all returns a
        # coroutine inside an event loop (teardown runs in the worker's loop), so drain from a
        # plain thread.
        import threading

        th = threading.Thread(target=drain_prefect_services, kwargs={"timeout": 3.0}, daemon=True)
        th.start()
        th.join(3.5)


def _in_dask_worker() -> bool:
    from distributed import get_worker

    try:
        get_worker()
        return True
    except ValueError:
        return False


class ConsistentexDaskTaskRunner(DaskTaskRunner):
    """``DaskTaskRunner`` that registers :class:`WorkerSetup` on its cluster's workers."""

    def __init__(self, *args, worker_env: dict[str, str] | None = None, warm: bool = False,
                 store_path: str | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.worker_env = dict(worker_env or {})
        self.warm, self.store_path = bool(warm), store_path
        self._setup_done = False

    def duplicate(self):
        dup = super().duplicate()
        dup.worker_env = dict(self.worker_env)
        dup.warm, dup.store_path = self.warm, self.store_path
        return dup

    def __enter__(self):
        out = super().__enter__()
        # Start the cluster and register the setup plugin now, so that the workers warm up while
        # the flow still prepares. Not inside a Dask worker: there Prefect enters a duplicate of
        # the parent flow's runner around every task it runs (hydrated_context), and registering
        # the plugin from there again cost every task a round trip to all workers.
        if not _in_dask_worker():
            # a local cluster (no address) starts here: its workers leave a Ctrl-C to this process
            with interrupts_stay_here() if self.address is None else nullcontext():
                self.client  # noqa: B018
        return out

    @property
    def client(self):
        client = super().client
        if not self._setup_done:
            client.register_plugin(WorkerSetup(self.worker_env, self.warm, self.store_path))
            self._setup_done = True
        return client


class BackgroundCluster:
    """A ``distributed.LocalCluster`` started in a thread of its own (:meth:`start`), its workers
    set up (:class:`WorkerSetup`, warm) as soon as they are up; :attr:`address` waits for it.
    :meth:`close` stops it (``wait=False``: in the background too)."""

    def __init__(self, cluster_kwargs: dict, env: dict[str, str], store_path: str | None = None):
        self.cluster_kwargs, self.env, self.store_path = dict(cluster_kwargs), dict(env), store_path
        self.cluster = None
        self._error: BaseException | None = None
        self._started = self._closed = None

    def start(self) -> "BackgroundCluster":
        import threading

        self._started = threading.Thread(target=self._start, name="consistentex-cluster-start", daemon=True)
        self._started.start()
        return self

    def _start(self) -> None:
        try:
            with interrupts_stay_here():  # this thread's workers and loop leave a Ctrl-C to the run
                self._start_cluster()
        except BaseException as exc:  # said by .address, in the thread that needs the cluster
            self._error = exc

    def _start_cluster(self) -> None:
        try:
            from distributed import Client, LocalCluster

            # in the engine log, in the words of the runner that would have started it
            logging.getLogger("prefect.task_runner.consistentexdask").info(
                "Creating a new Dask cluster with `distributed.deploy.local.LocalCluster` (%s workers, in the "
                "background)", self.cluster_kwargs.get("n_workers"))
            self.cluster = LocalCluster(**self.cluster_kwargs)
            with Client(self.cluster, set_as_default=False) as client:
                client.register_plugin(WorkerSetup(self.env, warm=True, store_path=self.store_path))
        except BaseException as exc:  # said by .address, in the thread that needs the cluster
            self._error = exc

    @property
    def address(self) -> str:
        """The scheduler's address, once the cluster is up (raises what its start raised)."""
        self._started.join()
        if self._error is not None:
            raise self._error
        return self.cluster.scheduler_address

    def close(self, wait: bool = True) -> None:
        """Stop the workers and the scheduler (once the start has ended); idempotent."""
        import threading

        if self._closed is None:
            self._closed = threading.Thread(target=self._close, name="consistentex-cluster-close", daemon=True)
            self._closed.start()
        if wait:
            self._closed.join()

    def _close(self) -> None:
        if self._started is not None:
            self._started.join()
        if self.cluster is not None:
            try:
                self.cluster.close()
            except Exception as exc:  # the run's results are written; only its workers' end is late
                logging.getLogger("consistentex").warning("closing the Dask cluster failed: %s", exc)
