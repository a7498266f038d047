"""The joint warp's per-view normal-equation blocks on the run's Dask cluster (Stage III c).

:func:`consistentex.align.warp.solve_controls` assembles, every Gauss-Newton iteration, one
block per view (:func:`~consistentex.align.warp.assemble_view_block`: the rows that view's pair
terms contribute) through a ``map_fn``. :class:`DaskViewBlocks` is that ``map_fn`` on a Dask
client: one Dask task per view and iteration, each view's terms sent to the cluster once per
solve (they do not change between iterations; shipping them every call cost more than the
assembly: ``benchmarks/bench_warp.py``), the control displacements once per iteration.

:func:`view_blocks` picks it for a run: with ``runtime.warp_blocks = "dask"``, on the run's cluster
(``runtime.dask_address``, or the local cluster of the ``alternate`` subflow's Dask runner), else
a thread per core (``"threads"``, the default), or the builtin ``map`` (``"serial"``). On 2 cores
the assembly does not get faster on 2 Dask workers (figures in ``benchmarks/results/warp.json``,
``timing_10x512``): shipping the terms costs what the second core saves; threads share them.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterator


class DaskViewBlocks:
    """``map_fn(fn, view_terms, deltas, Ls)`` computing ``fn`` per view on ``client``'s workers.

    The terms of a view are scattered on first sight and reused while the same list object comes
    back (as it does in every iteration of one solve); ``deltas`` (the same array for every view)
    is scattered once per call. Results come back in view order.
    """

    def __init__(self, client):
        self.client = client
        self._terms: dict[int, tuple] = {}   # id(terms) -> (terms, future); terms held so the id stays theirs
        self.scattered = 0                   # views whose terms were sent (a test reads it)

    def _future(self, terms):
        k = id(terms)
        if k not in self._terms:
            [fut] = self.client.scatter([terms], hash=False)
            self._terms[k] = (terms, fut)
            self.scattered += 1
        return self._terms[k][1]

    def __call__(self, fn: Callable, view_terms, deltas, Ls) -> list:
        view_terms, deltas, Ls = list(view_terms), list(deltas), list(Ls)
        futs = [self._future(t) for t in view_terms]
        if deltas and all(d is deltas[0] for d in deltas):
            [d] = self.client.scatter([deltas[0]], hash=False)
            deltas = [d] * len(futs)
        return self.client.gather(self.client.map(fn, futs, deltas, Ls, pure=False))


def flow_scheduler_address() -> str | None:
    """The scheduler of the Dask runner of the flow this runs in (its cluster started), else None."""
    from prefect.context import FlowRunContext

    runner = getattr(FlowRunContext.get(), "task_runner", None)
    client = getattr(runner, "_client", None)  # prefect_dask's own get_dask_client reads it the same way
    return client.scheduler.address if client is not None else None


def _cluster_address(runtime) -> str | None:
    """The scheduler of the run's cluster: ``runtime.dask_address``, else the Dask runner of the
    flow this runs in (the ``alternate`` subflow's local cluster), else None."""
    return runtime.dask_address or flow_scheduler_address()


def _cores() -> int:
    """The cores this process may run on."""
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@contextmanager
def core_threads(serial: bool = False) -> Iterator[Callable]:
    """A thread pool's ``map``, one thread per core of this process, for work whose kernels
    release the GIL (numba ``nogil``, numpy); the builtin ``map`` on one core or with ``serial``."""
    n = 1 if serial else _cores()
    if n <= 1:
        yield map
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=n, thread_name_prefix="consistentex-cores") as pool:
        yield pool.map


@contextmanager
def view_blocks(runtime) -> Iterator[Callable]:
    """The ``map_fn`` of the warp's per-view blocks for a run's ``runtime`` config: a
    :class:`DaskViewBlocks` on a client of the run's cluster with ``runtime.warp_blocks = "dask"``
    (when there is a cluster); with ``"threads"`` a thread pool's ``map`` of one thread per core;
    else the builtin ``map``."""
    address = _cluster_address(runtime) if runtime.warp_blocks == "dask" else None
    if address is None:
        # the assembly's kernels release the GIL (numba nogil, numpy), so threads share the cores
        with core_threads(serial=runtime.warp_blocks != "threads") as map_fn:
            yield map_fn
        return
    from distributed import Client

    with Client(address, set_as_default=False) as client:
        yield DaskViewBlocks(client)
