"""Sweep throughput and per-case fan-out, on the CI-sized evaluation set.

1. throughput: the first ``--cases`` cases of the evaluation manifest with ``--method`` (default
   ``average``), (a) one after another with ``consistentex texture`` (one CLI process each, as a
   user would script it), (b) ``consistentex sweep --workers 1`` (one process, serial),
   (c) ``consistentex sweep --workers 2``. Cases per hour each way; parallel efficiency of (c)
   against (a) and against (b): ``T_serial / (2 * T_parallel)``.
2. fan-out (``--fanout``): ``--fanout-cases`` cases with method ``full`` on one 2-worker Dask
   cluster, (a) cases in parallel, each case's pair flows serially in its worker (what
   ``texture_sweep`` does), (b) cases one after another, each case's pair flows fanned out on the
   same cluster (``runtime.dask_address``), by hand, and (c) the sweep itself with ``fanout="pairs"``
   (what its default ``"auto"`` does on 2 local workers: (b) inside ``texture_sweep``).
3. table (``--table``): the 6-case manifest with every method of the paper's table: the table
   and seconds per case and method, extrapolated to the 300-case set.

Timings on a shared 2-core machine are noisy: compare the ratios within one run.
Writes ``benchmarks/results/sweep.json``.

    python benchmarks/bench_sweep.py [--cases 6] [--size 64] [--fanout] [--table]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
MESHES = Path(os.environ.get("CONSISTENTEX_MESHES", REPO.parent / "shared" / "data" / "meshes"))


def small(size: int, held_out: int = 2) -> list[str]:
    return [f"rig.width={size}", f"rig.height={size}", "rig.n_azimuth=4", "rig.elevations_deg=[-20,30]",
            "bake.size=256", f"eval.held_out_views={held_out}"]


def _cli(args: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "consistentex.flows.cli", *args], env=env, capture_output=True, text=True)
    if r.returncode not in (0, 1):
        raise RuntimeError(f"{args[:3]} failed: {r.stderr[-2000:]}")
    return time.perf_counter() - t0


def throughput(manifest: Path, n: int, method: str, sets: list[str], work: Path, env: dict) -> dict:
    from consistentex.manifest import load_manifest

    cases = load_manifest(manifest)[:n]
    sub = work / "sub.csv"
    lines = manifest.read_text().splitlines()
    sub.write_text("\n".join(lines[: n + 1]) + "\n")
    sub_manifest = manifest.parent / "sub.csv"
    sub_manifest.write_text(sub.read_text())
    out = {}
    t = 0.0
    for c in cases:
        args = ["texture", str(c.mesh), "--synthetic", "--out", str(work / "cli" / c.id), "--method", method, "--quiet"]
        if c.texture:
            args += ["--texture", str(c.texture)]
        for s in [*sets, *c.overrides]:
            args += ["--set", s]
        t += _cli(args, env)
    out["cli_serial_s"] = round(t, 1)
    for w in (1, 2):
        args = ["sweep", str(sub_manifest), "--out", str(work / f"sweep{w}"), "--method", method, "--workers", str(w),
                "--quiet", *[a for s in sets for a in ("--set", s)]]
        out[f"sweep_workers{w}_s"] = round(_cli(args, env), 1)
    for k in ("cli_serial_s", "sweep_workers1_s", "sweep_workers2_s"):
        out[k[:-2] + "_cases_per_hour"] = round(3600 * n / out[k], 1)
    out["efficiency_vs_cli"] = round(out["cli_serial_s"] / (2 * out["sweep_workers2_s"]), 3)
    out["efficiency_vs_sweep1"] = round(out["sweep_workers1_s"] / (2 * out["sweep_workers2_s"]), 3)
    out.update(cases=n, method=method, sets=sets)
    return out


def fanout(manifest: Path, n: int, sets: list[str], work: Path) -> dict:
    from distributed import Client, LocalCluster

    from consistentex.config import load_config
    from consistentex.flows.runtime import THREAD_ENV, ensure_prefect_server
    from consistentex.flows.sweep import run_sweep
    from consistentex.flows.texture import texture_mesh
    from consistentex.manifest import load_manifest

    cases = load_manifest(manifest)[:n]
    sub = manifest.parent / "fanout.csv"
    sub.write_text("\n".join(manifest.read_text().splitlines()[: n + 1]) + "\n")
    res = {"cases": n, "sets": sets}
    with ensure_prefect_server() as url:
        env = dict(THREAD_ENV, PREFECT_API_URL=url)
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, env=env) as cl, \
                Client(cl):
            t0 = time.perf_counter()
            r = run_sweep(str(sub), str(work / "fan_cases"), ["full"], sets, dask_address=cl.scheduler_address,
                          fanout="cases")
            res["cases_parallel_pairs_serial_s"] = round(time.perf_counter() - t0, 1)
            res["cases_parallel_counts"] = r["counts"]
            t0 = time.perf_counter()
            r = run_sweep(str(sub), str(work / "fan_turn"), ["full"], sets, dask_address=cl.scheduler_address,
                          fanout="pairs")
            res["sweep_in_turn_pairs_on_cluster_s"] = round(time.perf_counter() - t0, 1)
            res["sweep_in_turn_counts"] = r["counts"]
            t0 = time.perf_counter()
            for c in cases:
                cfg = load_config(None, [*sets, *c.overrides, f"runtime.dask_address={cl.scheduler_address}"],
                                  method="full")
                texture_mesh(str(c.mesh), str(work / "fan_pairs" / c.id), texture=str(c.texture) if c.texture else None,
                             config=cfg.model_dump(mode="json"))
            res["cases_serial_pairs_on_cluster_s"] = round(time.perf_counter() - t0, 1)
    res["speedup_cases_parallel"] = round(res["cases_serial_pairs_on_cluster_s"] / res["cases_parallel_pairs_serial_s"], 3)
    res["speedup_sweep_in_turn_over_cases_parallel"] = round(
        res["cases_parallel_pairs_serial_s"] / res["sweep_in_turn_pairs_on_cluster_s"], 3)
    return res


def table(manifest: Path, sets: list[str], work: Path, workers: int = 2) -> dict:
    from consistentex.flows.sweep import run_sweep
    from consistentex.manifest import PAPER_TABLE

    t0 = time.perf_counter()
    r = run_sweep(str(manifest), str(work / "table"), ["all"], sets, workers=workers)
    wall = time.perf_counter() - t0
    per_method = {e["method"]: {"psnr": e["psnr"]["mean"], "psnr_std": e["psnr"]["std"], "ssim": e["ssim"]["mean"],
                                "seam_error": e["seam_error"]["mean"], "seconds_per_case": e["seconds"]["mean"],
                                "done": e["done"], "failed": e["failed"]} for e in r["table"]}
    cpu_s = sum((row["seconds"] or 0) for row in r["rows"])
    n = len({row["case"] for row in r["rows"]})
    return {"cases": n, "methods": list(PAPER_TABLE), "sets": sets, "wall_s": round(wall, 1),
            "sum_case_seconds": round(cpu_s, 1), "per_method": per_method,
            "estimate_300_cases_hours_2_workers": round(wall / n * 300 / 3600, 1),
            "failed": [f"{row['case']}/{row['method']}: {row['error']}" for row in r["rows"] if row["status"] == "failed"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=6)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--method", default="average")
    ap.add_argument("--fanout", action="store_true")
    ap.add_argument("--fanout-cases", type=int, default=2)
    ap.add_argument("--fanout-size", type=int, default=48, help="view size of the fan-out cases")
    ap.add_argument("--table", action="store_true")
    ap.add_argument("--skip-throughput", action="store_true")
    a = ap.parse_args()

    from _common import write_results

    from consistentex.evalset import write_evalset
    from consistentex.flows.cli import _prefect_env

    _prefect_env()
    work = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    manifest = write_evalset(work / "evalset", max(6, a.cases), MESHES if MESHES.is_dir() else None, texture_size=256)
    sets = small(a.size)
    env = dict(os.environ)
    results = {"machine_cores": os.cpu_count(), "evalset": str(manifest), "note": "2-core shared machine: ratios within one run"}
    if not a.skip_throughput:
        results["throughput"] = throughput(manifest, a.cases, a.method, sets, work, env)
        print(json.dumps(results["throughput"], indent=1), flush=True)
    if a.fanout:
        results["fanout"] = fanout(manifest, a.fanout_cases, small(a.fanout_size, 1), work)
        print(json.dumps(results["fanout"], indent=1), flush=True)
    if a.table:
        six = write_evalset(work / "ci", 6, MESHES if MESHES.is_dir() else None, texture_size=256)
        results["table"] = table(six, sets, work)
        print(json.dumps(results["table"], indent=1), flush=True)
    # sections not measured this time keep their earlier figures
    old = REPO / "benchmarks" / "results" / "sweep.json"
    if old.is_file():
        kept = {k: v for k, v in json.loads(old.read_text()).items() if k not in results and k != "machine"}
        results = {**kept, **results}
    write_results("sweep", results)


if __name__ == "__main__":
    main()
