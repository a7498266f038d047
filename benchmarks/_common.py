"""Shared bits of the benchmarks: timing with peak memory, and atomic JSON results."""

from __future__ import annotations

import json
import os
import platform
import resource
import time
import tracemalloc
from contextlib import contextmanager
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    return {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()}


@contextmanager
def timed(results: dict, name: str):
    """Record wall seconds and peak traced (numpy included) memory of the block in results[name]."""
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        yield
    finally:
        dt = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        results[name] = {"seconds": round(dt, 4), "peak_traced_mb": round(peak / 2**20, 1),
                         "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
        print(f"  {name:<28s} {dt:8.3f} s   peak {peak / 2**20:8.1f} MB")


def write_results(name: str, payload: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"machine": machine(), **payload}, indent=2))
    os.replace(tmp, path)
    print(f"wrote {path}")
    return path


def build_ring_store(out: Path, mesh_path, size: int, n_views: int, texture=None, overrides=()) -> str:
    """A run store through Stage II, as ``texture_mesh`` makes it, of ``n_views`` cameras on one
    ring (elevation 10 degrees) at ``size`` x ``size``: synthetic perturbed views, all selected.
    ``overrides``: ``--set``-style ``key=value`` strings applied after the rig. Returns the store's path."""
    from consistentex.config import load_config
    from consistentex.mesh import load_mesh
    from consistentex.tasks.context import RunContext
    from consistentex.tasks.stages import cameras_task, render_task, select_task, views_task

    cfg = load_config(None, [f"rig.width={size}", f"rig.height={size}", f"rig.n_azimuth={n_views}",
                             "rig.elevations_deg=[10.0]", "rig.top=false", "rig.bottom=false", *overrides])
    ctx = RunContext.create(Path(out) / "run.zarr", load_mesh(mesh_path), str(mesh_path), cfg, Path(out),
                            texture=str(texture) if texture else None)
    sp = str(ctx.store.path)
    fp = cameras_task.fn(sp)
    for stage in (render_task, views_task, select_task):
        fp = stage.fn(sp, fp)
    return sp
