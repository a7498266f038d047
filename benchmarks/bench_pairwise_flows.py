"""Benchmark: Stage III b pairwise flows, serial loop vs Dask fan-out (2 one-thread workers).

Usage: ``python benchmarks/bench_pairwise_flows.py [--size 512] [--workers 2] [--max-pairs N] [--quick]``

The run store: the mug (``../shared/data/meshes/mug/mug.obj``, its own texture as ground truth)
seen by 8 cameras on one ring (elevation 10 degrees), synthetic perturbed views as the
``texture_mesh`` flow makes them (content, illumination, drift; default PerturbConfig), all 8
views selected. Timed:

* serial: ``pair_flow`` over every overlapping pair in this process (one numba/BLAS thread, like
  each worker), inputs already in memory;
* parallel: the ``pairwise_flows`` flow (prepare in this process, one task per pair on Dask,
  finish) on an already running ``LocalCluster`` of ``--workers`` processes and an already
  running loopback Prefect server; their start-up, and a warm-up that loads numba's cached
  kernels in every worker (and here), are reported separately.

Parallel efficiency = serial / (workers * parallel). Other engineers share the 2 cores: the
load average before and after every phase is in the JSON. Writes
``benchmarks/results/pairwise_flows.json`` (temporary name, then rename).
"""

from __future__ import annotations

import os

# One thread per process, set before numba/torch/BLAS load (the serial loop must not use both
# cores, or the comparison with 2 one-thread workers means nothing).
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_v] = "1"
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import timed, write_results  # noqa: E402

MUG = Path(os.environ.get("CONSISTENTEX_MESHES", Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes")) / "mug" / "mug.obj"


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def warm_up() -> float:
    """Load numba's cached SIFT Flow kernels (first call of each) on a tiny pair."""
    from consistentex.align.sift_flow import sift_flow

    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    a = (rng.random((48, 48, 3)) * 255).astype(np.uint8)
    sift_flow(a, np.roll(a, 1, axis=1))
    return time.perf_counter() - t0


def build_store(out: Path, size: int, n_views: int) -> str:
    from consistentex.config import RunConfig
    from consistentex.mesh import load_mesh
    from consistentex.tasks.context import RunContext
    from consistentex.tasks.stages import cameras_task, render_task, select_task, views_task

    cfg = RunConfig.model_validate({"rig": {"width": size, "height": size, "n_azimuth": n_views,
                                            "elevations_deg": [10.0], "top": False, "bottom": False}})
    ctx = RunContext.create(out / "run.zarr", load_mesh(MUG), str(MUG), cfg, out)
    sp = str(ctx.store.path)
    fp = cameras_task.fn(sp)
    for stage in (render_task, views_task, select_task):
        fp = stage.fn(sp, fp)
    return sp


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-pairs", type=int, default=None, help="time only the first N pairs (both modes)")
    ap.add_argument("--quick", action="store_true", help="256x256, at most 4 pairs")
    ap.add_argument("--out", default=None, help="folder of the run store (default: a temporary one)")
    args = ap.parse_args()
    if args.quick:
        args.size, args.max_pairs = 256, args.max_pairs or 4

    from distributed import Client, LocalCluster

    from consistentex.align.pairs import pair_flow
    from consistentex.flows.align import pairwise_flows
    from consistentex.tasks.context import RunContext
    from consistentex.tasks.flows_pairs import flow_stage, prepare_pairs_task
    from consistentex.tasks.runtime import ensure_prefect_server, worker_env
    from consistentex.tasks.stages import load_gbuffers
    from consistentex.tasks.store import RunStore

    tmp = tempfile.TemporaryDirectory(prefix="bench-pairs-")
    out = Path(args.out or tmp.name)
    timings: dict = {}
    loads: dict = {"start": load()}
    print(f"mug, {args.views} views at {args.size}x{args.size}, {args.workers} workers; load {loads['start']}")

    with timed(timings, "build_store"):
        sp = build_store(out, args.size, args.views)
    with timed(timings, "prepare_pairs"):
        prep = prepare_pairs_task.fn(sp, 0)
    pairs = [tuple(p) for p in prep["pairs"]]
    n_all = len(pairs)
    if args.max_pairs:
        pairs = pairs[: args.max_pairs]
    print(f"{n_all} overlapping pairs, timing {len(pairs)}: {pairs}")

    # ---- serial -----------------------------------------------------------------------------
    ctx = RunContext.load(sp)
    gb, cams, images = load_gbuffers(ctx), ctx.cameras(), ctx.store.read("views", "images")
    mesh = ctx.mesh
    timings["warm_up_parent_s"] = round(warm_up(), 3)
    loads["before_serial"] = load()
    serial = []
    t0 = time.perf_counter()
    for i, j in pairs:
        serial.append(pair_flow(mesh, gb, cams, images, i, j))
    serial_s = time.perf_counter() - t0
    loads["after_serial"] = load()
    per_pair = [round(p.seconds, 3) for p in serial]
    print(f"serial: {serial_s:.2f} s, per pair {np.mean(per_pair):.2f} s (min {min(per_pair):.2f}, max {max(per_pair):.2f})")

    # ---- parallel ---------------------------------------------------------------------------
    # Twice on the same cluster: t=1 with cold workers (they import the task modules and load
    # the mesh on their first pair), t=2 with warm ones (a long-lived cluster's steady state).
    runs = {}
    with ensure_prefect_server() as url:
        from consistentex.tasks.runtime import ensure_prefect_server as eps

        timings["prefect_server_start_s"] = round(eps.last_start_seconds or 0.0, 3)
        t0 = time.perf_counter()
        with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True, dashboard_address=None,
                          env=worker_env()) as cluster, Client(cluster) as client:
            timings["dask_cluster_start_s"] = round(time.perf_counter() - t0, 3)
            t0 = time.perf_counter()
            client.run(warm_up)
            timings["warm_up_workers_s"] = round(time.perf_counter() - t0, 3)
            for name, t_par in (("cold_workers", 1), ("warm_workers", 2)):
                if args.max_pairs and len(pairs) < n_all:
                    _cut_pairs(sp, t_par, pairs)
                loads[f"before_parallel_{name}"] = load()
                t0 = time.perf_counter()
                pairwise_flows(sp, t_par, address=cluster.scheduler_address, n_workers=args.workers)
                runs[name] = (t_par, time.perf_counter() - t0)
                loads[f"after_parallel_{name}"] = load()
                print(f"parallel ({name}): {runs[name][1]:.2f} s")
    s = RunStore.open_existing(sp)
    w = args.workers
    parallel = {}
    for name, (t_par, secs) in runs.items():
        st = flow_stage(t_par)
        got = [tuple(p) for p in np.asarray(s.read(st, "pairs")).tolist()]
        assert got == pairs, (got, pairs)
        wp = [round(float(x), 3) for x in s.read(st, "seconds")]
        prep_s = float(s.attrs(st).get("prepare_seconds", 0.0))
        parallel[name] = {
            "total_s": round(secs, 3), "prepare_in_flow_s": round(prep_s, 3),
            "per_pair_in_worker_s": wp, "mean_pair_in_worker_s": round(float(np.mean(wp)), 3),
            "efficiency": round(serial_s / (w * secs), 3), "speedup": round(serial_s / secs, 3),
            "max_abs_diff_f_ij_vs_serial": max(float(np.abs(s.read(st, "f_ij", k) - p.f_ij).max())
                                               for k, p in enumerate(serial)),
        }
    parallel_s = runs["warm_workers"][1]
    result = {
        "note": ("2 CPU cores shared with other engineers running tests and benchmarks at the same time; "
                 "timings are noisy, see load_average (1/5/15 min) before and after each phase"),
        "load_average": loads,
        "mesh": str(MUG), "views": args.views, "size": args.size, "workers": w,
        "threads_per_worker": 1, "serial_threads": 1,
        "n_overlapping_pairs": n_all, "n_pairs_timed": len(pairs), "pairs": [list(p) for p in pairs],
        "serial": {"total_s": round(serial_s, 3), "per_pair_s": per_pair, "mean_pair_s": round(float(np.mean(per_pair)), 3),
                   "what": "pair_flow over the pairs in one process, one thread, inputs in memory"},
        "parallel": parallel,
        "parallel_what": ("pairwise_flows flow (prepare: pair list from overlap fractions + arrays, in this process; "
                          "one Dask task per pair; finish), on a running LocalCluster and Prefect server: their "
                          "start-up is under 'startup'"),
        "efficiency": parallel["warm_workers"]["efficiency"],
        "efficiency_definition": "serial_s / (workers * parallel_s)",
        "startup": {k: timings.get(k) for k in ("prefect_server_start_s", "dask_cluster_start_s", "warm_up_workers_s",
                                                "warm_up_parent_s")},
        "build_store_s": timings["build_store"]["seconds"], "prepare_pairs_s": timings["prepare_pairs"]["seconds"],
        "prefect_api": url,
    }
    print(f"parallel (warm workers): {parallel_s:.2f} s, efficiency {result['efficiency']}; cold workers: "
          f"{runs['cold_workers'][1]:.2f} s, efficiency {parallel['cold_workers']['efficiency']}")
    print(f"startup: {result['startup']}")
    write_results("pairwise_flows", result)


def _cut_pairs(store_path: str, t: int, pairs: list[tuple[int, int]]) -> None:
    """Prepare ``iter/<t>/flow`` for only ``pairs`` (for --max-pairs), with a valid pending marker."""
    from consistentex.tasks.flows_pairs import create_flow_arrays, prepare_pairs_task
    from consistentex.tasks.store import RunStore

    prepare_pairs_task.fn(store_path, t)
    s = RunStore.open_existing(store_path)
    st = f"iter/{t}/flow"
    g = s.root[st]
    H, W = g["f_ij"].shape[1:3]
    create_flow_arrays(s, st, pairs, H, W)
    g.attrs["prepare_seconds"] = 0.0


if __name__ == "__main__":
    main()
