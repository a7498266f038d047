"""Stage III b as a flow: the pairwise flows of alternation ``t``, one Dask task per pair."""

from __future__ import annotations

from prefect import flow, unmapped

from consistentex.tasks.flows_pairs import finish_pairs_task, pair_flow_task, prepare_pairs_task
from consistentex.tasks.runtime import dask_task_runner, ensure_prefect_server


@flow(name="pairwise-flows-fan-out", validate_parameters=False)
def _fan_out(store_path: str, t: int, pairs: list[list[int]]) -> list[str]:
    """One ``pair_flow_task`` per pair on this flow's task runner; waits for all."""
    futures = pair_flow_task.map(unmapped(store_path), unmapped(t), [int(p[0]) for p in pairs],
                                 [int(p[1]) for p in pairs])
    return [f.result() for f in futures]


@flow(name="pairwise-flows", validate_parameters=False)
def pairwise_flows(store_path: str, t: int = 0, address: str | None = None, n_workers: int = 2) -> str:
    """f_ij / f_ji of every overlapping pair of selected views -> ``iter/<t>/flow/``.

    Prepare (pair list, arrays) in this process, the pairs on Dask (an existing cluster at
    ``address``, or a local cluster of ``n_workers`` one-thread processes), then the completion
    marker. Returns the stage's fingerprint. Run it inside :func:`ensure_prefect_server` (or with
    ``PREFECT_API_URL`` set) so that the Dask workers share one Prefect API server.
    """
    prep = prepare_pairs_task(store_path, t)
    results: list[str] = []
    if prep["todo"]:
        runner = dask_task_runner(address=address, n_workers=n_workers)
        results = _fan_out.with_options(task_runner=runner)(store_path, t, prep["todo"])
    return finish_pairs_task(store_path, t, results)


def run_pairwise_flows(store_path: str, t: int = 0, address: str | None = None, n_workers: int = 2) -> str:
    """:func:`pairwise_flows` with a Prefect server on loopback when none is configured."""
    with ensure_prefect_server():
        return pairwise_flows(store_path, t, address, n_workers)
