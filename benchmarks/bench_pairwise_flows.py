"""Benchmark: Stage III b pairwise flows, serial loop vs Dask fan-out (2 one-thread workers).

Usage: ``python benchmarks/bench_pairwise_flows.py [--size 512] [--workers 2] [--rounds 3] [--pairs-per-task 4] [--quick]``

The run store: the mug (``../shared/data/meshes/mug/mug.obj``, its own texture as ground truth)
seen by 8 cameras on one ring (elevation 10 degrees), synthetic perturbed views as the
``texture_mesh`` flow makes them (content, illumination, drift; default PerturbConfig), all 8
views selected: 16 overlapping pairs.

The 2 cores are shared and their speed drifts by 10-30 % within minutes, so the modes are
interleaved: every round times, back to back,

* ``serial``: ``pair_flow`` over every pair in this process (one numba/BLAS thread, like each
  worker), inputs in memory: the work itself;
* ``processes``: the same ``pair_flow`` calls, inputs in memory, in ``workers`` plain processes
  (``ProcessPoolExecutor``, loaded and warmed before timing): what the hardware allows when every
  core runs one of these memory-heavy kernels (no Dask, no store, no Prefect);
* ``dask``: the pair tasks' bodies (``pair_flow_task.fn``: store reads, flows, store writes) on
  the running ``LocalCluster`` through plain ``client.map``: the fan-out without Prefect;
* ``prefect``: the ``pairwise_flows`` flow (prepare, one Prefect task per pair on the same
  running cluster through ``DaskTaskRunner``, finish), workers warm: a long-lived cluster's
  steady state;
* ``prefect_batched``: the same with ``--pairs-per-task`` pairs per Prefect task (default 4, the
  pipeline's ``runtime.pairs_per_task``): what each Prefect task's orchestration costs;

and each round's efficiencies use that round's serial time. Parallel efficiency = serial /
(workers x parallel). Once, at the end, ``prefect_fresh_cluster``: ``pairwise_flows`` starting
its own local cluster (what ``consistentex flows`` does), cluster start-up and cold workers
included. The Prefect server and the first cluster's start-up are reported separately.

For the Prefect runs the JSON also has where the time goes: CPU seconds per process (this
process: flow engine, Dask scheduler and nannies; the Prefect server; the workers), the first
task's start after the call, the idle gap between a worker's consecutive tasks, and task time
beyond ``pair_flow`` (store reads and writes). Writes ``benchmarks/results/pairwise_flows.json``.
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
from _common import build_ring_store, timed, write_results  # noqa: E402

MUG = Path(os.environ.get("CONSISTENTEX_MESHES", Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes")) / "mug" / "mug.obj"


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


class CpuMeter:
    """CPU seconds (user + system) of this process and its descendants, by role."""

    def __init__(self):
        import psutil

        self.me = psutil.Process()

    def _now(self) -> dict[int, tuple[str, float]]:
        import psutil

        out = {}
        for p in [self.me, *self.me.children(recursive=True)]:
            try:
                cmd = " ".join(p.cmdline())
                c = p.cpu_times()
            except psutil.Error:
                continue
            role = ("parent" if p.pid == self.me.pid else "prefect_server" if "prefect server" in cmd
                    else "workers" if "multiprocessing" in cmd and "resource_tracker" not in cmd else "other")
            out[p.pid] = (role, c.user + c.system)
        return out

    def __enter__(self):
        self.start = self._now()
        return self

    def __exit__(self, *exc):
        end = self._now()
        self.seconds: dict[str, float] = {}
        for pid, (role, v) in end.items():
            self.seconds[role] = round(self.seconds.get(role, 0.0) + v - self.start.get(pid, (role, 0.0))[1], 3)
        return False


def timeline(spans: np.ndarray, t0: float, workers: int) -> dict:
    """First start, idle gaps between consecutive tasks of a worker, busy fraction.

    ``spans`` (P, 2) epoch start/end of every task body; tasks are put back on ``workers``
    lanes greedily (a task goes to the lane that finished last before it started), which is
    exact when a worker's next task starts only after its previous one ended.
    """
    order = np.argsort(spans[:, 0])
    lanes = [t0] * workers
    gaps = []
    for k in order:
        s, e = spans[k]
        free = [i for i in range(workers) if lanes[i] <= s + 1e-3]
        i = max(free, key=lambda i: lanes[i]) if free else int(np.argmin(lanes))
        if lanes[i] > t0:
            gaps.append(s - lanes[i])
        lanes[i] = e
    first, last = float(spans[:, 0].min() - t0), float(spans[:, 1].max() - t0)
    busy = float((spans[:, 1] - spans[:, 0]).sum())
    return {"first_task_start_s": round(first, 3), "last_task_end_s": round(last, 3),
            "mean_gap_between_tasks_s": round(float(np.mean(gaps)) if gaps else 0.0, 3),
            "tail_idle_s": round(float(spans[:, 1].max() - np.sort(spans[:, 1])[-workers]) if len(spans) >= workers else 0.0, 3),
            "busy_fraction": round(busy / (workers * (last - first)), 3) if last > first else None}


_PROC: dict = {}


def _proc_init(store_path: str) -> None:
    """Worker of the ``processes`` mode: the run's inputs in memory, kernels loaded."""
    from consistentex.align.sift_flow import warm_up
    from consistentex.tasks.context import RunContext
    from consistentex.tasks.stages import load_gbuffers

    ctx = RunContext.load(store_path)
    _PROC.update(mesh=ctx.mesh, gb=load_gbuffers(ctx), cams=ctx.cameras(), images=ctx.store.read("views", "images"),
                 acfg=ctx.config.align)
    warm_up()


def _proc_pair(pair: tuple[int, int]) -> float:
    from consistentex.align.pairs import pair_flow

    a = _PROC["acfg"]
    return pair_flow(_PROC["mesh"], _PROC["gb"], _PROC["cams"], _PROC["images"], *pair, config=a.sift_flow,
                     erode_px=a.erode_px).seconds


def _proc_ready(_: int) -> int:
    time.sleep(0.5)  # every process of the pool gets one (they are all busy at once)
    return os.getpid()


def _stage_figures(store_path: str, t: int) -> dict:
    from consistentex.tasks.sift_pairs import flow_stage
    from consistentex.tasks.store import RunStore

    s = RunStore.open_existing(store_path)
    st = flow_stage(t)
    secs = np.asarray(s.read(st, "seconds"), dtype=np.float64)
    spans = np.asarray(s.read(st, "task_span"), dtype=np.float64)
    return {"secs": secs, "spans": spans, "f_ij": [np.asarray(s.read(st, "f_ij", k)) for k in range(len(secs))],
            "pairs": [tuple(p) for p in np.asarray(s.read(st, "pairs")).tolist()]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--pairs-per-task", type=int, default=4, help="pairs per Prefect task of the prefect_batched mode")
    ap.add_argument("--quick", action="store_true", help="256x256, one round")
    ap.add_argument("--out", default=None, help="folder of the run store (default: a temporary one)")
    args = ap.parse_args()
    if args.quick:
        args.size, args.rounds = 256, 1

    from distributed import Client, LocalCluster

    from consistentex.align.pairs import pair_flow
    from consistentex.align.sift_flow import warm_up
    from consistentex.flows.sift_pairs import pairwise_flows
    from consistentex.tasks.context import RunContext
    from consistentex.tasks.sift_pairs import finish_pairs_task, pair_flow_task, prepare_pairs_task
    from consistentex.flows.runtime import ensure_prefect_server, warm_worker, worker_env
    from consistentex.tasks.stages import load_gbuffers

    tmp = tempfile.TemporaryDirectory(prefix="bench-pairs-")
    out = Path(args.out or tmp.name)
    timings: dict = {}
    loads: dict = {"start": load()}
    w = args.workers
    print(f"mug, {args.views} views at {args.size}x{args.size}, {w} workers, {args.rounds} rounds; load {loads['start']}")

    with timed(timings, "build_store"):
        sp = build_ring_store(out, MUG, args.size, args.views)
    with timed(timings, "prepare_pairs"):
        prep = prepare_pairs_task.fn(sp, 0)
    pairs = [tuple(p) for p in prep["pairs"]]
    print(f"{len(pairs)} overlapping pairs: {pairs}")

    ctx = RunContext.load(sp)
    gb, cams, images = load_gbuffers(ctx), ctx.cameras(), ctx.store.read("views", "images")
    mesh = ctx.mesh
    acfg = ctx.config.align
    timings["warm_up_parent_s"] = round(warm_up(), 3)

    def serial() -> tuple[float, list]:
        t0 = time.perf_counter()
        res = [pair_flow(mesh, gb, cams, images, i, j, config=acfg.sift_flow, erode_px=acfg.erode_px) for i, j in pairs]
        return time.perf_counter() - t0, res

    rounds, t_next = [], 1
    with ensure_prefect_server() as url:
        from consistentex.flows.runtime import ensure_prefect_server as eps

        timings["prefect_server_start_s"] = round(eps.last_start_seconds or 0.0, 3)
        t0 = time.perf_counter()
        with LocalCluster(n_workers=w, threads_per_worker=1, processes=True, dashboard_address=None,
                          env=worker_env()) as cluster, Client(cluster) as client:
            timings["dask_cluster_start_s"] = round(time.perf_counter() - t0, 3)
            t0 = time.perf_counter()
            client.run(warm_worker, sp)
            timings["warm_up_workers_s"] = round(time.perf_counter() - t0, 3)
            # one untimed Prefect run: the task modules and Prefect's engine loaded in the workers
            pairwise_flows(sp, t_next, address=cluster.scheduler_address, n_workers=w)
            t_next += 1
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            pool = ProcessPoolExecutor(w, mp_context=mp.get_context("spawn"), initializer=_proc_init, initargs=(sp,))
            assert len(set(pool.map(_proc_ready, range(w)))) == w
            for r in range(args.rounds):
                row: dict = {"load_before": load()}
                s_wall, ref = serial()
                row["serial_s"] = round(s_wall, 3)
                row["serial_mean_pair_s"] = round(float(np.mean([p.seconds for p in ref])), 3)

                with CpuMeter() as cpu:
                    t0 = time.perf_counter()
                    secs = list(pool.map(_proc_pair, pairs))
                    q_wall = time.perf_counter() - t0
                row["processes"] = {"total_s": round(q_wall, 3), "efficiency": round(s_wall / (w * q_wall), 3),
                                    "mean_pair_s": round(float(np.mean(secs)), 3), "cpu_s": cpu.seconds}

                t_dask, t_next = t_next, t_next + 1
                prepare_pairs_task.fn(sp, t_dask)
                with CpuMeter() as cpu:
                    t0 = time.perf_counter()
                    futs = client.map(pair_flow_task.fn, [sp] * len(pairs), [t_dask] * len(pairs),
                                      [p[0] for p in pairs], [p[1] for p in pairs], pure=False)
                    client.gather(futs)
                    finish_pairs_task.fn(sp, t_dask)
                    d_wall = time.perf_counter() - t0
                fig = _stage_figures(sp, t_dask)
                row["dask"] = {"total_s": round(d_wall, 3), "efficiency": round(s_wall / (w * d_wall), 3),
                               "mean_pair_in_worker_s": round(float(fig["secs"].mean()), 3), "cpu_s": cpu.seconds}

                t_pf, t_next = t_next, t_next + 1
                with CpuMeter() as cpu:
                    t0, e0 = time.perf_counter(), time.time()
                    pairwise_flows(sp, t_pf, address=cluster.scheduler_address, n_workers=w, pairs_per_task=1)
                    p_wall = time.perf_counter() - t0
                fig = _stage_figures(sp, t_pf)
                assert fig["pairs"] == pairs, (fig["pairs"], pairs)
                row["prefect"] = {
                    "total_s": round(p_wall, 3), "efficiency": round(s_wall / (w * p_wall), 3),
                    "mean_pair_in_worker_s": round(float(fig["secs"].mean()), 3),
                    "mean_task_beyond_pair_s": round(float((fig["spans"][:, 1] - fig["spans"][:, 0] - fig["secs"]).mean()), 3),
                    "cpu_s": cpu.seconds, **timeline(fig["spans"], e0, w),
                    "max_abs_diff_f_ij_vs_serial": max(float(np.abs(a - p.f_ij).max()) for a, p in zip(fig["f_ij"], ref)),
                }
                t_pb, t_next = t_next, t_next + 1
                with CpuMeter() as cpu:
                    t0, e0 = time.perf_counter(), time.time()
                    pairwise_flows(sp, t_pb, address=cluster.scheduler_address, n_workers=w,
                                   pairs_per_task=args.pairs_per_task)
                    b_wall = time.perf_counter() - t0
                fig = _stage_figures(sp, t_pb)
                row["prefect_batched"] = {
                    "pairs_per_task": args.pairs_per_task, "total_s": round(b_wall, 3),
                    "efficiency": round(s_wall / (w * b_wall), 3), "cpu_s": cpu.seconds,
                    "max_abs_diff_f_ij_vs_serial": max(float(np.abs(a - p.f_ij).max()) for a, p in zip(fig["f_ij"], ref)),
                }
                row["load_after"] = load()
                rounds.append(row)
                print(f"round {r}: serial {s_wall:.2f} s ({row['serial_mean_pair_s']:.2f} s/pair)   "
                      f"processes {q_wall:.2f} s (efficiency {row['processes']['efficiency']:.2f}, "
                      f"{row['processes']['mean_pair_s']:.2f} s/pair)   "
                      f"dask {d_wall:.2f} s (efficiency {row['dask']['efficiency']:.2f})   "
                      f"prefect {p_wall:.2f} s (efficiency {row['prefect']['efficiency']:.2f}; "
                      f"first task at {row['prefect']['first_task_start_s']:.2f} s, "
                      f"gap {row['prefect']['mean_gap_between_tasks_s']:.3f} s; cpu {row['prefect']['cpu_s']})   "
                      f"prefect, {args.pairs_per_task} pairs a task, {b_wall:.2f} s "
                      f"(efficiency {row['prefect_batched']['efficiency']:.2f})", flush=True)
            pool.shutdown()

        # What `consistentex flows` does: the flow starts its own local cluster (cold workers).
        t_cold = t_next
        with CpuMeter() as cpu:
            t0, e0 = time.perf_counter(), time.time()
            pairwise_flows(sp, t_cold, n_workers=w)
            c_wall = time.perf_counter() - t0
        fig = _stage_figures(sp, t_cold)
        serial_med = float(np.median([r["serial_s"] for r in rounds]))
        fresh = {"cpu_s_what": "the workers have exited when it is read: parent and server only",
                 "total_s": round(c_wall, 3), "efficiency_vs_median_serial": round(serial_med / (w * c_wall), 3),
                 "mean_pair_in_worker_s": round(float(fig["secs"].mean()), 3), "cpu_s": cpu.seconds,
                 **timeline(fig["spans"], e0, w)}
        print(f"prefect, fresh local cluster: {c_wall:.2f} s (efficiency {fresh['efficiency_vs_median_serial']:.2f} "
              f"against the median serial {serial_med:.2f} s; first task at {fresh['first_task_start_s']:.2f} s)")

    med = {k: float(np.median([r[k]["efficiency"] for r in rounds]))
           for k in ("processes", "dask", "prefect", "prefect_batched")}
    result = {
        "note": ("2 CPU cores shared with other jobs, whose speed drifts within minutes: the modes are interleaved "
                 "per round and every efficiency uses its own round's serial time; load averages are per round"),
        "load_average": {**loads, "end": load()},
        "mesh": str(MUG), "views": args.views, "size": args.size, "workers": w, "threads_per_worker": 1,
        "serial_threads": 1, "n_pairs": len(pairs), "pairs": [list(p) for p in pairs],
        "rounds": rounds,
        "efficiency": round(med["prefect"], 3),
        "efficiency_what": "median over rounds of serial_s / (workers * prefect total_s), warm workers",
        "efficiency_dask_without_prefect": round(med["dask"], 3),
        "efficiency_prefect_batched": round(med["prefect_batched"], 3), "pairs_per_task": args.pairs_per_task,
        "efficiency_plain_processes": round(med["processes"], 3),
        "efficiency_plain_processes_what": "the same pair_flow calls in plain processes, inputs in memory: the hardware's ceiling",
        "prefect_share_of_ceiling": round(med["prefect"] / med["processes"], 3) if med["processes"] else None,
        "prefect_fresh_cluster": fresh,
        "startup": {k: timings.get(k) for k in ("prefect_server_start_s", "dask_cluster_start_s", "warm_up_workers_s",
                                                "warm_up_parent_s")},
        "build_store_s": timings["build_store"]["seconds"], "prepare_pairs_s": timings["prepare_pairs"]["seconds"],
        "prefect_api": url,
    }
    print(f"parallel efficiency (median of {len(rounds)} rounds): Prefect tasks {med['prefect']:.2f}, "
          f"{args.pairs_per_task} pairs a Prefect task {med['prefect_batched']:.2f}, "
          f"plain Dask {med['dask']:.2f}, plain processes {med['processes']:.2f}; "
          f"fresh cluster {fresh['efficiency_vs_median_serial']:.2f}")
    print(f"startup: {result['startup']}")
    write_results("pairwise_flows", result)


if __name__ == "__main__":
    main()
