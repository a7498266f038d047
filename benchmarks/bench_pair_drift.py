"""Benchmark: how well the pairwise flows recover the synthetic drift, on the pipeline's own views.

Usage: ``python benchmarks/bench_pair_drift.py [--size 384] [--views 8] [--set key=value ...] [--name pair_drift]``

For the mug and spot (their own textures as ground truth), 8 cameras on one ring, the synthetic
views of ``texture_mesh`` (default PerturbConfig: drift up to 3 px, smooth illumination fields,
changed content in some views), every overlapping pair goes through ``pair_flow`` with the run's
``align.sift_flow``, on the raw views: the pipeline's flows see the colour-adjusted ones. Ground truth
is ``drift_residual`` from the drift fields the views were made with (``perturb_views`` is
deterministic, so they are recomputed from the stored clean images). Reported per mesh: mean
endpoint error of f_ij over ``mask_i`` (valid ground truth, changed content of view i left out),
against the zero flow (geometry alone), and the share of pixels the flow made worse by more
than 1 px. Writes ``benchmarks/results/pair_drift.json``.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import build_ring_store, write_results  # noqa: E402

MESHES = Path(os.environ.get("CONSISTENTEX_MESHES", Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes"))
CASES = {"mug": (MESHES / "mug" / "mug.obj", None),
         "spot": (MESHES / "spot" / "spot_triangulated.obj", MESHES / "spot" / "spot_texture.png")}


def run_case(name: str, size: int, n_views: int, out: Path, overrides=()) -> dict:
    from consistentex.align.pairs import drift_residual, pair_flow, pair_overlaps
    from consistentex.perturb import perturb_views
    from consistentex.tasks.context import RunContext
    from consistentex.tasks.stages import load_gbuffers

    mesh_path, texture = CASES[name]
    ctx = RunContext.load(build_ring_store(out / name, mesh_path, size, n_views, texture, overrides))
    cfg = ctx.config
    s = ctx.store
    gb, cams = load_gbuffers(ctx), ctx.cameras()
    images = s.read("views", "images")
    pert = perturb_views(s.read("views", "clean"), s.read("views", "masks"), cfg.perturb)
    assert np.array_equal(pert.images, images), "views were not made by perturb_views with this config"
    pairs, _ = pair_overlaps(ctx.mesh, gb, cams, None, cfg.align.min_overlap)
    rows = []
    t0 = time.perf_counter()
    for i, j in pairs:
        pf = pair_flow(ctx.mesh, gb, cams, images, i, j, config=cfg.align.sift_flow, erode_px=cfg.align.erode_px)
        want, valid = drift_residual(ctx.mesh, gb, cams, i, j, pert.drift[i], pert.drift[j])
        sel = pf.mask_i & valid & ~pert.content_masks[i]
        if sel.sum() < 100:
            continue
        e_flow = np.hypot(*(pf.f_ij - want)[sel].T)
        e_zero = np.hypot(*want[sel].T)
        rows.append({"pair": [i, j], "pixels": int(sel.sum()), "epe_flow": round(float(e_flow.mean()), 3),
                     "epe_zero": round(float(e_zero.mean()), 3),
                     "worse_by_1px": round(float((e_flow > e_zero + 1.0).mean()), 3),
                     "content_changed": bool(i in pert.content_views or j in pert.content_views)})
        print(f"  {name} ({i},{j}): EPE flow {rows[-1]['epe_flow']:.2f} px, zero flow {rows[-1]['epe_zero']:.2f} px, "
              f"worse by >1 px on {100 * rows[-1]['worse_by_1px']:.0f}% of {sel.sum()} px", flush=True)
    w = np.array([r["pixels"] for r in rows], dtype=float)
    summary = {
        "pairs": len(rows), "seconds": round(time.perf_counter() - t0, 1),
        "epe_flow": round(float(np.average([r["epe_flow"] for r in rows], weights=w)), 3),
        "epe_zero": round(float(np.average([r["epe_zero"] for r in rows], weights=w)), 3),
        "worse_by_1px": round(float(np.average([r["worse_by_1px"] for r in rows], weights=w)), 3),
        "pairs_improved": int(sum(r["epe_flow"] < r["epe_zero"] for r in rows)),
    }
    print(f"{name}: pixel-weighted EPE flow {summary['epe_flow']:.2f} px against zero flow {summary['epe_zero']:.2f} px; "
          f"{summary['pairs_improved']} of {len(rows)} pairs improved")
    return {"summary": summary, "per_pair": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--set", action="append", default=[], help="config override (key=value), e.g. align.sift_flow.illumination_sigma=8")
    ap.add_argument("--name", default="pair_drift")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-drift-") as tmp:
        res = {name: run_case(name, args.size, args.views, Path(tmp), args.set) for name in CASES}
    write_results(args.name, {"size": args.size, "views": args.views, "overrides": args.set,
                                 "what": "f_ij of pair_flow against drift_residual of the views' own drift fields", **res})


if __name__ == "__main__":
    main()
