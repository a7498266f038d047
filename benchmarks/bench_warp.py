"""Benchmark: Stage III c, joint FFD warp. Recovery of known drifts, and speed at 10 views x 512 px.

Usage: ``python benchmarks/bench_warp.py [--size 192] [--views 8] [--quick] [--no-timing]``

Recovery. spot (own texture), duck (own texture) and mug (nearly flat texture), ``--views``
cameras on one ring (elevation 10 degrees) at ``--size`` px, clean renders drifted with
``perturb.drift_fields`` only (``drift_px`` 2 and 4, seeds 0 and 1, every view drifted), and one
case per mesh with the pipeline's illumination fields on top (drift 3 px, severity 0.25: SIFT
Flow's flat-region failures, where the confidence matters). Flows
from ``pair_flow`` (SIFT Flow, what the pipeline uses) and, as a control, the exact ones of
``drift_residual``; each warped with confidence "none" and "both". Reported:

* ``rel_epe``: the error of the *relative* deformation of every overlapping ordered pair,
  ``|D_i(p) - g_ij(D_j(g_ji(p))) + f*_ij(p)|`` with f* the exact residual flow of the drifts, over
  f*'s valid pixels; before = identity = mean |f*|. A deformation common to all views (the same
  surface motion seen in each) changes no pair's alignment and the data cannot see it: this
  measure is blind to it, so it is the ambiguity-free EPE of the recovered deformation.
* ``abs_epe``: mean |(D_i(p) - p) - t_i(p)| over the object, t_i the inverse of view i's drift;
  includes the unobservable common part (the regularizer picks the smallest one), so it can stay
  well above ``rel_epe``.
* ``rmse``: warped views against the clean renders over the object (uint8 units), before/after;
  also blind to nothing, so also contains the common part.

Speed. spot, 10 ring views at 512 px, L = 40, exact flows (SIFT Flow would dominate):
objective per Gauss-Newton iteration, iterations, wall and CPU seconds of assembly and solve
(flows and correspondences not included; ``prepare`` separately), serial and with the per-view
blocks on 2 processes (``concurrent.futures.ProcessPoolExecutor.map`` as ``map_fn``: the terms
pickled with every call) and on 2 Dask workers (``tasks.blocks.DaskViewBlocks``, what
``runtime.warp_blocks="dask"`` runs: each view's terms sent once per solve).
Also mu1/mu2 scaled by 0.1 and 10 on one case, to show the data-term normalization.

Writes ``benchmarks/results/warp.json``. The machine is shared: wall times are noisy, CPU times
less so; compare ratios within one run.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402

MESHES = Path(os.environ.get("CONSISTENTEX_MESHES", Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes"))
CASES = {"spot": (MESHES / "spot" / "spot_triangulated.obj", MESHES / "spot" / "spot_texture.png"),
         "duck": (MESHES / "duck" / "Duck.glb", None),
         "mug": (MESHES / "mug" / "mug.obj", None)}


def scene(name: str, size: int, n_views: int):
    from consistentex.mesh import load_mesh
    from consistentex.render import render_gbuffers
    from consistentex.rig import RigConfig, default_rig

    path, tex = CASES[name]
    mesh = load_mesh(path, texture=tex) if tex else load_mesh(path)
    cams = default_rig(RigConfig(width=size, height=size, n_azimuth=n_views, elevations_deg=[10.0], top=False, bottom=False))
    return mesh, cams, render_gbuffers(mesh, cams)


def inverse_drift(d: np.ndarray) -> np.ndarray:
    """``D(p) - p`` with ``D(p) + d(D(p)) = p`` (what undoes ``apply_drift``), (H, W, 2) float32."""
    H, W = d.shape[:2]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    u = -d.copy()
    for _ in range(20):
        u = -cv2.remap(d, xx + u[..., 0], yy + u[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return u


def exact_flows(mesh, gb, cams, drift, pairs):
    from consistentex.align.pairs import PairFlow, drift_residual

    out = {}
    for i, j in pairs:
        fij, vi = drift_residual(mesh, gb, cams, i, j, drift[i], drift[j])
        fji, vj = drift_residual(mesh, gb, cams, j, i, drift[j], drift[i])
        out[(i, j)] = PairFlow(np.where(vi[..., None], fij, 0).astype(np.float32),
                               np.where(vj[..., None], fji, 0).astype(np.float32), vi, vj, 0.0)
    return out


def rel_epe(res, mesh, gb, cams, true_flows, L: int, corr: dict) -> tuple[float, float]:
    """Mean |f*| (before) and mean |r against f*| (after) over f*'s valid pixels (module doc)."""
    from consistentex.align.ffd import Lattice, identity_controls
    from consistentex.align.warp import composed_residual, prepare_pair_terms
    from consistentex.correspond import correspondence

    H, W = gb.mask.shape[1:]
    lat = Lattice(L, H, W)
    delta = res.controls - identity_controls(lat)[None]

    def cor(a, b):
        if (a, b) not in corr:
            corr[(a, b)] = correspondence(mesh, gb, cams, a, b)
        return corr[(a, b)]

    s0 = s1 = cnt = 0.0
    for (i, j), tf in true_flows.items():
        for a, b, f, m in ((i, j, tf.f_ij, tf.mask_i), (j, i, tf.f_ji, tf.mask_j)):
            t = prepare_pair_terms(a, b, lat, m, f, cor(a, b), cor(b, a), None, 1.0, 1, 4.0, with_pattern=False)
            if not t.n:
                continue
            r, _, ok = composed_residual(t, delta, L)
            s0 += float(np.hypot(*t.f[ok].T).sum())
            s1 += float(np.hypot(*r[ok].T).sum())
            cnt += int(ok.sum())
    return s0 / max(cnt, 1), s1 / max(cnt, 1)


def run_case(name, mesh, cams, gb, drift_px, seed, illumination=0.0) -> list[dict]:
    from consistentex.align.pairs import overlapping_pairs, pair_flow
    from consistentex.align.warp import WarpConfig, align_views
    from consistentex.perturb import PerturbConfig, apply_drift, apply_illumination, drift_fields, illumination_fields
    from scipy import ndimage

    pc = PerturbConfig(drift_px=drift_px, seed=seed, illumination_severity=illumination)
    drift, _ = drift_fields(gb.mask, pc)
    clean = gb.albedo
    images = np.stack([apply_drift(clean[k], drift[k], gb.mask[k]) for k in range(gb.n_views)])
    if illumination > 0:  # the pipeline's smooth light fields: SIFT Flow gets worse on flat regions
        gain, offset, _ = illumination_fields(gb.mask, pc)
        lit = [apply_illumination(images[k].astype(np.float32) / 255.0, gain[k], offset[k]) for k in range(gb.n_views)]
        images = np.stack([np.clip(np.rint(v * 255.0), 0, 255).astype(np.uint8) for v in lit])
    pairs = overlapping_pairs(mesh, gb, cams)
    t0 = time.perf_counter()
    truth = exact_flows(mesh, gb, cams, drift, pairs)
    t1 = time.perf_counter()
    sift = {(i, j): pair_flow(mesh, gb, cams, images, i, j) for i, j in pairs}
    t2 = time.perf_counter()
    inner = np.stack([ndimage.binary_erosion(m, iterations=2) for m in gb.mask])
    true_disp = np.stack([inverse_drift(d) for d in drift])
    rows, corr = [], {}
    rmse0 = float(np.sqrt(((images.astype(float) - clean) ** 2)[inner].mean()))  # with illumination: vs clean lit
    abs0 = float(np.hypot(*true_disp[inner].T).mean())
    for flows_name, flows in (("sift", sift), ("exact", truth)):
        for conf in ("none", "both"):
            cfg = WarpConfig(confidence=conf)
            res = align_views(mesh, gb, cams, images, flows=flows, config=cfg)
            before, after = rel_epe(res, mesh, gb, cams, truth, cfg.L, corr)
            row = {"mesh": name, "drift_px": drift_px, "seed": seed, "illumination": illumination,
                   "flows": flows_name, "confidence": conf,
                   "pairs": len(pairs), "rel_epe_before": round(before, 3), "rel_epe_after": round(after, 3),
                   "abs_epe_before": round(abs0, 3),
                   "abs_epe_after": round(float(np.hypot(*(res.displacement - true_disp)[inner].T).mean()), 3),
                   "rmse_before": round(rmse0, 2),
                   "rmse_after": round(float(np.sqrt(((res.images.astype(float) - clean) ** 2)[inner].mean())), 2),
                   "flow_residual_before": round(res.residual_before, 3), "flow_residual_after": round(res.residual_after, 3),
                   "iterations": res.iterations, "objective": [round(o, 1) for o in res.objective],
                   "seconds": {k: round(v, 2) for k, v in res.seconds.items()},
                   "flow_seconds": round((t2 - t1) if flows_name == "sift" else (t1 - t0), 1)}
            rows.append(row)
            print(f"  {name:5s} drift {drift_px:.0f} seed {seed} illum {illumination:.2f} {flows_name:5s} conf {conf:4s}: rel EPE "
                  f"{row['rel_epe_before']:.2f} -> {row['rel_epe_after']:.2f} px, abs EPE {row['abs_epe_before']:.2f} -> "
                  f"{row['abs_epe_after']:.2f} px, RMSE {row['rmse_before']:.2f} -> {row['rmse_after']:.2f}, "
                  f"{res.iterations} GN it, {res.seconds['total']:.1f} s", flush=True)
    return rows


def mu_scan(mesh, cams, gb) -> list[dict]:
    from consistentex.align.pairs import overlapping_pairs
    from consistentex.align.warp import WarpConfig, align_views
    from consistentex.perturb import PerturbConfig, apply_drift, drift_fields

    drift, _ = drift_fields(gb.mask, PerturbConfig(drift_px=3.0, seed=0))
    images = np.stack([apply_drift(gb.albedo[k], drift[k], gb.mask[k]) for k in range(gb.n_views)])
    truth = exact_flows(mesh, gb, cams, drift, overlapping_pairs(mesh, gb, cams))
    out, corr = [], {}
    for f in (0.1, 1.0, 10.0, 100.0):
        cfg = WarpConfig(mu1=2.0 * f, mu2=200.0 * f, confidence="none")
        res = align_views(mesh, gb, cams, images, flows=truth, config=cfg)
        b, a = rel_epe(res, mesh, gb, cams, truth, cfg.L, corr)
        out.append({"mu_factor": f, "mu1": cfg.mu1, "mu2": cfg.mu2, "rel_epe_before": round(b, 3), "rel_epe_after": round(a, 3),
                    "max_displacement_px": round(float(np.abs(res.displacement).max()), 2)})
        print(f"  mu x{f:<5}: rel EPE {b:.3f} -> {a:.3f} px, max |D - id| {out[-1]['max_displacement_px']} px", flush=True)
    return out


def timing(size: int, n_views: int) -> dict:
    from consistentex.align.pairs import overlapping_pairs
    from consistentex.align.warp import WarpConfig, align_views
    from consistentex.perturb import PerturbConfig, apply_drift, drift_fields

    mesh, cams, gb = scene("spot", size, n_views)
    drift, _ = drift_fields(gb.mask, PerturbConfig(drift_px=3.0, seed=0))
    images = np.stack([apply_drift(gb.albedo[k], drift[k], gb.mask[k]) for k in range(n_views)])
    pairs = overlapping_pairs(mesh, gb, cams)
    flows = exact_flows(mesh, gb, cams, drift, pairs)
    cfg = WarpConfig()
    out = {"size": size, "views": n_views, "pairs": len(pairs), "L": cfg.L}
    from contextlib import ExitStack

    from distributed import Client, LocalCluster

    from consistentex.tasks.blocks import DaskViewBlocks

    stack = ExitStack()
    env = {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}
    cl = stack.enter_context(LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                          env=env))
    client = stack.enter_context(Client(cl, set_as_default=False))
    # "2 dask workers" is what runtime.warp_blocks="dask" runs (each view's terms sent once per
    # solve, the deltas once per iteration); its first run also loads the kernels in the workers
    for mode in ("serial", "2 processes", "2 dask workers (cold)", "2 dask workers", "serial again"):
        if mode == "2 processes":
            with ProcessPoolExecutor(2) as ex:
                list(ex.map(abs, [1, 2]))  # workers started outside the timing
                c0, t0 = time.process_time(), time.perf_counter()
                res = align_views(mesh, gb, cams, images, flows=flows, config=cfg, map_fn=ex.map)
        elif mode.startswith("2 dask"):
            c0, t0 = time.process_time(), time.perf_counter()
            res = align_views(mesh, gb, cams, images, flows=flows, config=cfg, map_fn=DaskViewBlocks(client))
        else:
            c0, t0 = time.process_time(), time.perf_counter()
            res = align_views(mesh, gb, cams, images, flows=flows, config=cfg)
        out[mode] = {"wall_seconds": round(time.perf_counter() - t0, 2), "parent_cpu_seconds": round(time.process_time() - c0, 2),
                     "seconds": {k: round(v, 2) for k, v in res.seconds.items()},
                     "solve_per_alternation_wall": round(res.seconds["assembly"] + res.seconds["solve"], 2),
                     "iterations": res.iterations, "objective": [round(o, 1) for o in res.objective],
                     "n_terms": res.n_terms, "stride": res.stride, "solver": res.solver,
                     "residual_before": round(res.residual_before, 3), "residual_after": round(res.residual_after, 3)}
        s = res.seconds
        print(f"  {mode:13s}: assembly {s['assembly']:.2f} s (CPU {s['assembly_cpu']:.2f}), solve {s['solve']:.2f} s "
              f"(CPU {s['solve_cpu']:.2f}), prepare {s['prepare']:.2f} s, {res.iterations} GN it, objective "
              f"{[round(o) for o in res.objective]}, CG its {res.solver.get('cg_iterations')}", flush=True)
    stack.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--quick", action="store_true", help="one seed, one severity")
    ap.add_argument("--no-timing", action="store_true")
    ap.add_argument("--timing-only", action="store_true", help="only the 10 x 512 timing (merged into the JSON)")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    if args.timing_only:
        print("timing (spot, 10 views, 512 px, exact flows):")
        t = timing(512, 10)
        t["load_average"] = [round(load0, 2), round(os.getloadavg()[0], 2)]
        write_results("warp", {**_previous(), "timing_10x512": t})
        return
    rows = []
    seeds = (0,) if args.quick else (0, 1)
    severities = (3.0,) if args.quick else (2.0, 4.0)
    scenes = {}
    for name in CASES:
        scenes[name] = scene(name, args.size, args.views)
        for sev in severities:
            for seed in seeds:
                rows.append(run_case(name, *scenes[name], sev, seed))
        rows.append(run_case(name, *scenes[name], 3.0, 0, illumination=0.25))
    rows = [r for rs in rows for r in rs]
    print("mu scan (spot, exact flows, drift 3 px):")
    mus = mu_scan(*scenes["spot"])
    summary = {}
    for cond, illum in (("drift", False), ("drift+illum", True)):
        for name in CASES:
            for fl in ("sift", "exact"):
                for conf in ("none", "both"):
                    sel = [r for r in rows if r["mesh"] == name and r["flows"] == fl and r["confidence"] == conf
                           and (r["illumination"] > 0) == illum]
                    summary[f"{cond}/{name}/{fl}/{conf}"] = {
                        k: round(float(np.mean([r[k] for r in sel])), 3) for k in
                        ("rel_epe_before", "rel_epe_after", "abs_epe_before", "abs_epe_after", "rmse_before", "rmse_after")}
    print(f"\n{'condition/mesh/flows/confidence':36s} {'rel EPE before':>15s} {'after':>7s} {'abs EPE before':>15s} {'after':>7s} "
          f"{'RMSE before':>12s} {'after':>7s}")
    for k, v in summary.items():
        print(f"{k:36s} {v['rel_epe_before']:15.3f} {v['rel_epe_after']:7.3f} {v['abs_epe_before']:15.3f} "
              f"{v['abs_epe_after']:7.3f} {v['rmse_before']:12.2f} {v['rmse_after']:7.2f}")
    payload = {"size": args.size, "views": args.views, "load_average_at_start": round(load0, 2),
               "what": "joint FFD warp: recovery of known drifts (rel EPE is ambiguity-free, see module doc)",
               "summary": summary, "mu_scan": mus, "cases": rows}
    if not args.no_timing:
        print("timing (spot, 10 views, 512 px, exact flows):")
        payload["timing_10x512"] = timing(512, 10)
        payload["timing_10x512"]["load_average"] = round(os.getloadavg()[0], 2)
    elif "timing_10x512" in _previous():
        payload["timing_10x512"] = _previous()["timing_10x512"]
    payload["load_average_at_end"] = round(os.getloadavg()[0], 2)
    write_results("warp", payload)


def _previous() -> dict:
    import json

    from _common import RESULTS

    path = RESULTS / "warp.json"
    if not path.exists():
        return {}
    d = json.loads(path.read_text())
    d.pop("machine", None)
    return d


if __name__ == "__main__":
    main()
