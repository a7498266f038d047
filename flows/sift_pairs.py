"""Stage III b as Prefect flows: the pairwise SIFT flows of alternation ``t``, one Dask task per batch of pairs.

Names: "flow" alone is a Prefect flow (``@flow``); the optical flows f_ij / f_ji between two
views are "SIFT flows" or "pair flows" (module names ``sift_pairs``; the store group
``iter/<t>/flow`` and the CLI command ``flows`` keep their earlier names)."""

from __future__ import annotations

from prefect import flow, unmapped
from prefect.futures import as_completed

from consistentex.tasks.context import RunContext
from consistentex.tasks.sift_pairs import (
    batches,
    finish_pairs_task,
    flow_stage,
    flow_stage_complete,
    flows_picture_task,
    pair_flows_task,
    prepare_pairs_task,
)
from consistentex.flows.runtime import dask_task_runner, ensure_prefect_server


def pairs_on_runner(store_path: str, t: int, progress: bool, pairs_per_task: int | None = None) -> str:
    """Inside a flow: prepare in this process (a Dask runner has already started the cluster,
    whose workers warm up meanwhile), one ``pair_flows_task`` per batch of ``runtime.pairs_per_task`` pairs
    (largest overlap first) on the flow's task runner,
    then the completion marker (``pairs_per_task`` None: the run's ``runtime.pairs_per_task``).
    Returns the stage's fingerprint."""
    from tqdm import tqdm

    prep = prepare_pairs_task(store_path, t)
    todo = prep["todo"]
    results: list[str] = []
    if todo:
        size = pairs_per_task or RunContext.load(store_path).config.runtime.pairs_per_task
        groups = batches([[int(i), int(j)] for i, j in todo], size)
        futures = pair_flows_task.map(unmapped(store_path), unmapped(t), groups)
        with tqdm(total=len(todo), desc=f"SIFT Flow pairs ({flow_stage(t)})", unit="pair",
                  disable=not progress, leave=False) as bar:
            for fut in as_completed(futures):
                lines = fut.result()
                results.extend(lines)
                bar.update(len(lines))
    return finish_pairs_task(store_path, t, results)


@flow(name="pairwise-flows-on-dask", validate_parameters=False)
def _on_dask(store_path: str, t: int, progress: bool, pairs_per_task: int | None = None) -> str:
    return pairs_on_runner(store_path, t, progress, pairs_per_task)


def pair_task_runner(ctx: RunContext, address: str | None = None, n_workers: int | None = None, cluster=None):
    """The task runner of the pair tasks: a Dask cluster at ``address``, or a local one of
    ``n_workers`` one-thread processes (both default to the run's ``runtime`` config; ``cluster``:
    that local cluster, started ahead by :func:`start_pair_cluster`); with one worker and no
    address, a single thread of this process (no cluster to start)."""
    rt = ctx.config.runtime
    address = address if address is not None else rt.dask_address
    n_workers = int(n_workers if n_workers is not None else rt.workers)
    if address is None and cluster is not None:  # set up and warmed already
        return dask_task_runner(address=cluster.address)
    if address is None and n_workers <= 1:
        from prefect.task_runners import ThreadPoolTaskRunner

        return ThreadPoolTaskRunner(max_workers=1)
    return dask_task_runner(address=address, n_workers=n_workers, warm=True, store_path=str(ctx.store.path))


def start_pair_cluster(ctx: RunContext, env: dict | None = None):
    """The local Dask cluster of the run's pair tasks, started now in the background
    (:func:`consistentex.flows.runtime.start_local_cluster`) so that its workers start and warm
    up while the stages before the pair flows run; None when the run has no local cluster to
    start (one worker, an existing cluster, or no alignment). Give it to :func:`pair_task_runner`
    and close it. ``env``: more for the workers' environment."""
    cfg = ctx.config
    rt = cfg.runtime
    if cfg.method != "full" or not cfg.alternation.align or rt.dask_address is not None or int(rt.workers) <= 1:
        return None
    from consistentex.flows.runtime import start_local_cluster

    return start_local_cluster(int(rt.workers), store_path=str(ctx.store.path), env=env)


def needs_server(ctx_config, address: str | None = None, n_workers: int | None = None) -> bool:
    """Whether the pair tasks will run in Dask worker processes (which need a shared Prefect API
    server: :func:`ensure_prefect_server`)."""
    rt = ctx_config.runtime
    address = address if address is not None else rt.dask_address
    return address is not None or int(n_workers if n_workers is not None else rt.workers) > 1


@flow(name="pairwise-flows", validate_parameters=False)
def pairwise_flows(store_path: str, t: int = 0, address: str | None = None, n_workers: int | None = None,
                   progress: bool = False, picture: bool = False, pairs_per_task: int | None = None) -> str:
    """f_ij / f_ji of the overlapping pairs of selected views (each view with its ``align.max_neighbours`` largest overlaps) -> ``iter/<t>/flow/``.

    The pairs run on Dask: an existing cluster at ``address``, or a local cluster of
    ``n_workers`` one-thread processes (both default to the run's ``runtime`` config:
    ``dask_address``, ``workers``); with one worker and no address, in this process. A stage already complete returns at once, without a
    cluster; a half-done one computes only its missing pairs. ``picture``: also write
    ``<out>/flows_iter<t>.png`` (``flows_picture_task``, about 1 s in this process).
    ``pairs_per_task``: pairs per Prefect task (None: the run's ``runtime.pairs_per_task``). Returns the
    stage's fingerprint.
    Run it inside :func:`ensure_prefect_server` (or with ``PREFECT_API_URL`` set) so that the Dask
    workers share one Prefect API server (:func:`run_pairwise_flows` does).
    """
    ctx = RunContext.load(store_path)
    if flow_stage_complete(ctx, t):
        fingerprint = ctx.store.fingerprint(flow_stage(t))
    else:
        runner = pair_task_runner(ctx, address, n_workers)
        fingerprint = _on_dask.with_options(task_runner=runner)(store_path, t, progress, pairs_per_task)
    if picture:
        flows_picture_task(store_path, t)
    return fingerprint


def run_pairwise_flows(store_path: str, t: int = 0, address: str | None = None, n_workers: int | None = None,
                       progress: bool = False, picture: bool = False) -> str:
    """:func:`pairwise_flows` with a Prefect server on loopback when none is configured."""
    with ensure_prefect_server():
        return pairwise_flows(store_path, t, address, n_workers, progress, picture)
