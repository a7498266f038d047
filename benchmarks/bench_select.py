"""Stage II benchmark: optimality of the sequential SDP, speed at the mug's size, and whether
corrupted candidate views are left out.

    python benchmarks/bench_select.py [--quick] [--out benchmarks/results/select.json]

(a) optimality: random instances with n <= 12 (faces on a sphere, cameras around it, random
    scores and consistency), gap of the sequential SDP and of the greedy baseline to the
    integer optimum (brute force).
(b) speed: synthetic arrays of the mug's size (24k faces, 12.7k vertices), n = 24 and 48 views
    on rings: mean shift + image scores + consistency + coverage + all SDP rounds; SCS vs
    Clarabel and the reduced vs masked formulation.
(c) rejection: with some candidates carrying a region of changed content, how many of them
    the selection leaves out (precision / recall), for the SDP, greedy and scores only (lam=0).

Writes JSON via a temporary file and a rename; prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from consistentex.select.scores import (  # noqa: E402
    SelectConfig,
    consistency_matrix,
    coverage_matrix,
    image_scores,
    vertex_color_modes,
)
from consistentex.select.sdp import brute_force_select, greedy_select, select_views  # noqa: E402


# --------------------------------------------------------------------------------------------
# synthetic data


def fibonacci_sphere(k: int) -> np.ndarray:
    """(k, 3) float64 nearly uniform unit vectors."""
    i = np.arange(k) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / k)
    th = np.pi * (1.0 + 5.0**0.5) * i
    return np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=1)


def ring_directions(n: int, rng: np.random.Generator | None = None, jitter: float = 0.0) -> np.ndarray:
    """(n, 3) camera directions on rings of 6-12 views at elevations spread over +-45 degrees."""
    per = 8 if n <= 24 else 12
    rings = int(np.ceil(n / per))
    els = np.deg2rad(np.linspace(-40, 40, rings)) if rings > 1 else np.zeros(1)
    dirs = []
    for r, el in enumerate(els):
        for a in range(per):
            az = 2 * np.pi * (a + 0.5 * (r % 2)) / per
            if rng is not None and jitter:
                az += rng.normal(0, jitter)
                el_ = el + rng.normal(0, jitter)
            else:
                el_ = el
            dirs.append([np.cos(az) * np.cos(el_), np.sin(az) * np.cos(el_), np.sin(el_)])
    return np.asarray(dirs[:n])


def random_instance(n: int, rng: np.random.Generator, n_faces: int = 300, lam: float = 1.0):
    """A small selection problem with realistic coverage structure.

    Faces on a unit sphere, ``n`` cameras at distance 2.5 in random directions (half on a ring,
    half anywhere); a face is covered when the cosine to the camera exceeds 0.35. Scores are
    uniform in [0, 1]; S is a random symmetric non-negative matrix on overlapping pairs
    (values in [0, 0.4], larger for pairs with more overlap). Returns ``(s, S, C, lam)``.
    """
    N = fibonacci_sphere(n_faces)
    k = n // 2
    az = rng.uniform(0, 2 * np.pi, n)
    el = np.concatenate([rng.normal(0, 0.15, k), rng.uniform(-1.2, 1.2, n - k)])
    D = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], axis=1)
    C = (N @ D.T) > 0.35
    s = rng.uniform(0, 1, n)
    ov = C.T.astype(float) @ C.astype(float)
    frac = ov / np.maximum(np.diag(ov)[:, None], 1)
    A = rng.uniform(0, 0.4, (n, n))
    S = 0.5 * (A + A.T) * (0.5 + 0.5 * np.minimum(frac, frac.T)) * (ov > 0)
    np.fill_diagonal(S, 0.0)
    return s, S, C, lam


def simulate_candidates(
    n_views: int,
    *,
    n_vertices: int = 12700,
    n_faces: int = 24000,
    n_corrupted: int = 4,
    seed: int = 0,
    noise: float = 0.02,
    gain: float = 0.03,
    cap_deg: float = 38.0,
):
    """Synthetic candidate views of a textured sphere.

    Views on rings around a unit sphere (distance 2.5); a point is visible when its normal
    faces the camera (``n . c > 1``, the dot-product test for a sphere); its color is the
    ground truth times a per-view gain (1 +- ``gain``) plus Gaussian noise. ``n_corrupted``
    views carry changed content: a cap of angular radius ``cap_deg`` around a point near the
    view's center gets another texture (38 degrees: about 35% of the view's visible surface;
    22 degrees: about 12%).

    Returns
    -------
    dict with colors (n, V, 3) float32 sRGB in [0, 1], visible (n, V) bool, face_area_px and
    face_cos (F, n) float64 (NaN where hidden), corrupted (k,) int.
    """
    rng = np.random.default_rng(seed)
    P = fibonacci_sphere(n_vertices)
    Fn = fibonacci_sphere(n_faces)
    D = ring_directions(n_views, rng, jitter=0.05)
    cam = 2.5 * D

    def texture(X, phase):
        r = 0.5 + 0.35 * np.sin(3.0 * X[:, 0] + 2.0 * X[:, 2] + phase)
        g = 0.5 + 0.35 * np.sin(4.0 * X[:, 1] - X[:, 0] + 1.3 * phase)
        b = 0.5 + 0.35 * np.cos(5.0 * X[:, 2] + 2.0 * X[:, 1] - phase)
        checker = 0.1 * np.sign(np.sin(9 * X[:, 0]) * np.sin(9 * X[:, 1]) * np.sin(9 * X[:, 2]))
        return np.stack([r, g, b], axis=1) + checker[:, None]

    gt = texture(P, 0.0)
    visible = (P @ cam.T).T > 1.0 + 1e-9  # (n, V)
    g = 1.0 + rng.uniform(-gain, gain, (n_views, 1, 3))
    colors = gt[None] * g + rng.normal(0, noise, (n_views, n_vertices, 3))
    corrupted = np.sort(rng.choice(n_views, size=n_corrupted, replace=False)) if n_corrupted else np.zeros(0, int)
    for i in corrupted:
        center = D[i] + rng.normal(0, 0.25, 3)
        center /= np.linalg.norm(center)
        cap = (P @ center) > np.cos(np.deg2rad(cap_deg))
        region = cap & visible[i]
        colors[i, region] = texture(P[region], 2.0 + rng.uniform(0, 3)) + rng.normal(0, noise, (region.sum(), 3))
    colors = np.clip(colors, 0.0, 1.0).astype(np.float32)
    # faces: cosine to the camera and projected area (pinhole, f = 600 px)
    to_cam = cam[None, :, :] - Fn[:, None, :]  # (F, n, 3)
    dist = np.linalg.norm(to_cam, axis=2)
    cos = np.einsum("fk,fnk->fn", Fn, to_cam) / dist
    area_world = 4 * np.pi / n_faces
    area_px = area_world * cos * (600.0 / dist) ** 2
    hidden = (Fn @ cam.T) <= 1.0
    cos[hidden] = np.nan
    area_px[hidden] = 0.0
    return dict(colors=colors, visible=visible, face_area_px=area_px, face_cos=cos, corrupted=corrupted)


# --------------------------------------------------------------------------------------------
# (a) optimality


def bench_optimality(n_instances: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(n_instances):
        n = int(rng.integers(8, 13))
        s, S, C, lam = random_instance(n, rng)
        if not C.any(axis=1).any():
            continue
        opt = brute_force_select(s, S, C, lam)
        sdp = select_views(s, S, C, lam)
        gr = greedy_select(s, S, C, lam)
        gr0 = greedy_select(s, S, C, lam, prune=False)
        cov = C[:, list(sdp.indices)].any(axis=1) | ~C.any(axis=1)
        rows.append(
            dict(
                n=n,
                opt=opt.objective,
                sdp=sdp.objective,
                greedy=gr.objective,
                greedy_noprune=gr0.objective,
                lower_bound=sdp.lower_bound,
                rounds=len(sdp.z_rounds),
                sdp_covers=bool(cov.all()),
                sdp_s=sdp.timings["total"],
            )
        )

    def stats(key):
        gap = np.array([(r[key] - r["opt"]) / r["opt"] for r in rows])
        return dict(
            mean_rel_gap=float(gap.mean()),
            median_rel_gap=float(np.median(gap)),
            worst_rel_gap=float(gap.max()),
            fraction_optimal=float(np.mean(gap <= 1e-6)),
        )

    return dict(
        n_instances=len(rows),
        sdp=stats("sdp"),
        greedy=stats("greedy"),
        greedy_noprune=stats("greedy_noprune"),
        sdp_always_covers=bool(all(r["sdp_covers"] for r in rows)),
        mean_rounds=float(np.mean([r["rounds"] for r in rows])),
        lower_bound_valid=bool(all(r["lower_bound"] <= r["opt"] + 1e-3 * max(1, r["opt"]) for r in rows)),
        instances=rows,
    )


# --------------------------------------------------------------------------------------------
# (b) speed


def bench_speed(n_views: int, seed: int, solvers: tuple[str, ...], masked: bool) -> dict:
    cfg = SelectConfig()
    d = simulate_candidates(n_views, seed=seed)
    colors, vis = d["colors"], d["visible"]
    t = {}
    t0 = time.perf_counter()
    modes = vertex_color_modes(colors, vis, cfg.bandwidth, kernel=cfg.kernel, sigma_min=cfg.sigma_min)
    t["mean_shift"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    s = image_scores(colors, vis, modes, cfg.percentile)
    t["image_scores"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    S = consistency_matrix(colors, vis, min_overlap=cfg.min_overlap, metric=cfg.consistency_metric)
    t["consistency"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    C = coverage_matrix(d["face_area_px"], d["face_cos"], cfg.min_area_px, cfg.min_cos)
    t["coverage"] = time.perf_counter() - t0
    out = dict(n_views=n_views, n_vertices=colors.shape[1], n_faces=C.shape[0], timings=t, solvers={})
    variants = [(sv, "reduced") for sv in solvers] + ([("SCS", "masked")] if masked else [])
    for sv, form in variants:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = select_views(s, S, C, cfg.lam, solver=sv, formulation=form, eps=cfg.solver_eps)
        out["solvers"][f"{sv}/{form}"] = dict(
            indices=list(r.indices),
            objective=r.objective,
            rounds=len(r.z_rounds),
            round_s=list(r.timings["rounds"]),
            sdp_total_s=r.timings["total"],
            n_rows=r.n_rows,
            statuses=list(r.statuses),
        )
    scs = out["solvers"]["SCS/reduced"]["sdp_total_s"]
    out["stage_total_s"] = float(sum(t.values()) + scs)
    out["greedy"] = greedy_select(s, S, C, cfg.lam).objective
    out["corrupted"] = d["corrupted"].tolist()
    return out


# --------------------------------------------------------------------------------------------
# (c) rejection of corrupted views


def bench_rejection(seeds: range, n_views: int = 24, n_corrupted: int = 4, cap_deg: float = 38.0) -> dict:
    cfg = SelectConfig()
    tallies = {m: dict(tp=0, fp=0, fn=0, selected=0, selected_clean=0) for m in ("sdp", "greedy", "scores_only")}
    per_seed = []
    for seed in seeds:
        d = simulate_candidates(n_views, n_vertices=6000, n_faces=8000, n_corrupted=n_corrupted, seed=seed,
                                cap_deg=cap_deg)
        modes = vertex_color_modes(d["colors"], d["visible"], cfg.bandwidth, sigma_min=cfg.sigma_min)
        s = image_scores(d["colors"], d["visible"], modes, cfg.percentile)
        S = consistency_matrix(d["colors"], d["visible"], min_overlap=cfg.min_overlap)
        C = coverage_matrix(d["face_area_px"], d["face_cos"], cfg.min_area_px, cfg.min_cos)
        bad = set(d["corrupted"].tolist())
        sels = {
            "sdp": select_views(s, S, C, cfg.lam).indices,
            "greedy": greedy_select(s, S, C, cfg.lam).indices,
            "scores_only": select_views(s, S, C, 0.0).indices,
        }
        row = dict(seed=seed, corrupted=sorted(bad), scores_of_corrupted=[float(s[i]) for i in sorted(bad)])
        for m, sel in sels.items():
            sel = set(sel)
            rejected = set(range(n_views)) - sel
            tallies[m]["tp"] += len(rejected & bad)
            tallies[m]["fp"] += len(rejected - bad)
            tallies[m]["fn"] += len(sel & bad)
            tallies[m]["selected"] += len(sel)
            tallies[m]["selected_clean"] += len(sel - bad)
            row[m] = sorted(sel)
        per_seed.append(row)
    summary = {}
    for m, tl in tallies.items():
        summary[m] = dict(
            rejection_recall=tl["tp"] / max(tl["tp"] + tl["fn"], 1),
            rejection_precision=tl["tp"] / max(tl["tp"] + tl["fp"], 1),
            selected_clean_fraction=tl["selected_clean"] / max(tl["selected"], 1),
            mean_selected=tl["selected"] / len(seeds),
        )
    chance = 1 - n_corrupted / n_views
    return dict(n_views=n_views, n_corrupted=n_corrupted, seeds=len(seeds), cap_deg=cap_deg,
                chance_clean_fraction=chance, summary=summary, per_seed=per_seed)


# --------------------------------------------------------------------------------------------


REAL_MESHES = {
    "spot": ("spot/spot_triangulated.obj", "spot/spot_texture.png"),
    "duck": ("duck/Duck.glb", None),
    "fuze": ("fuze/fuze.obj", None),
    "mug": ("mug/mug.obj", None),
}
MESH_ROOT = Path("/work/shared/data/meshes")


def _real_candidates(name: str, rig, seeds):
    """Render ``name`` through ``rig`` once, then yield (seed, mesh, gb, cams, images, corrupted)."""
    from consistentex.mesh import load_mesh
    from consistentex.perturb import PerturbConfig
    from consistentex.render import render_gbuffers
    from consistentex.rig import default_rig
    from consistentex.synthetic import ground_truth, synthesize_views

    path, tex = REAL_MESHES[name]
    mesh = load_mesh(str(MESH_ROOT / path))
    cams = default_rig(rig)
    gb = render_gbuffers(mesh, cams, albedo=None)
    gt = ground_truth(mesh, str(MESH_ROOT / tex) if tex else None, seed=0)
    for sd in seeds:
        sv = synthesize_views(gt, cams, gb, PerturbConfig(seed=sd))
        yield sd, mesh, gb, cams, sv.images, list(sv.perturbation.content_views)


def bench_real_speed(n_azimuth: int, size: int = 512) -> dict:
    """Stage II on rendered mug candidates: observations separately, then scores + consistency +
    coverage + all SDP rounds (the budget: < 3 s on 2 cores)."""
    from consistentex.rig import RigConfig
    from consistentex.select.stage import select_candidates

    rig = RigConfig(width=size, height=size, n_azimuth=n_azimuth, elevations_deg=(-25, 5, 35), top=False, bottom=False)
    sd, mesh, gb, cams, images, bad = next(_real_candidates("mug", rig, [0]))
    cfg = SelectConfig()
    # cvxpy/SCS load and set up their caches on the first solve of a process; that is a
    # once-per-worker cost, not part of selecting views for a mesh.
    warm = np.eye(3, dtype=bool)
    select_views(np.zeros(3), np.zeros((3, 3)), warm, **cfg.sdp_kwargs())
    st = select_candidates(mesh, gb, cams, images, cfg)  # exactly what the flow's select task runs
    r, sec = st.selection, st.seconds
    out = dict(mesh="mug", n_faces=int(mesh.n_faces), n_vertices=int(len(mesh.vertices)), n_views=len(cams),
               size=size, vertex_observations_s=sec["vertex_observations"], face_visibility_s=sec["face_visibility"],
               reliable_samples_s=sec["reliable_samples"], scores_consistency_coverage_s=sec["scores"],
               sdp_s=sec["sdp"], budget_total_s=sec["scores"] + sec["sdp"],
               rounds=len(r.z_rounds), selected=len(r.indices), corrupted=bad,
               corrupted_selected=sorted(set(r.indices) & set(bad)))
    print(f"  mug n={len(cams)} {size}px: obs {sec['vertex_observations']:.2f}+{sec['face_visibility']:.2f}+"
          f"{sec['reliable_samples']:.2f} s; scores+S+C {sec['scores']:.2f} s, "
          f"SDP {sec['sdp']:.2f} s ({out['rounds']} rounds) -> {out['budget_total_s']:.2f} s")
    return out


def bench_real_rejection(names, seeds, size: int = 256) -> dict:
    """Corrupted-view rejection on rendered candidates (default 26-view rig, PerturbConfig(seed))."""
    from consistentex.rig import RigConfig
    from consistentex.select.stage import select_candidates

    out = {}
    for name in names:
        rows = []
        for sd, mesh, gb, cams, images, bad in _real_candidates(name, RigConfig(width=size, height=size), seeds):
            st = select_candidates(mesh, gb, cams, images)
            sel = set(st.selection.indices)
            rej = set(range(len(cams))) - sel
            rows.append(dict(seed=sd, corrupted=bad, selected=sorted(sel),
                             recall=len(set(bad) - sel) / max(len(bad), 1),
                             precision=len(rej & set(bad)) / max(len(rej), 1),
                             clean_fraction=len(sel - set(bad)) / max(len(sel), 1), n_selected=len(sel),
                             seconds=st.seconds))
        out[name] = dict(per_seed=rows, **{k: float(np.mean([r[k] for r in rows]))
                                           for k in ("recall", "precision", "clean_fraction", "n_selected")})
        o = out[name]
        print(f"  {name:5s} recall {o['recall']:.2f} precision {o['precision']:.2f} clean {o['clean_fraction']:.2f} "
              f"selected {o['n_selected']:.1f} of 26")
    return out


def write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1, default=float)
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer instances, no Clarabel at n=48")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "select.json")
    ap.add_argument("--real-only", action="store_true", help="only the rendered-candidate sections, merged into --out")
    ap.add_argument("--speed-only", action="store_true", help="only the rendered-candidate timing, merged into --out")
    args = ap.parse_args(argv)
    if args.real_only or args.speed_only:
        res = json.loads(args.out.read_text()) if args.out.exists() else {}
        vertex_color_modes(np.zeros((2, 3, 3)), np.ones((2, 3), bool))  # numba warm-up
        res["real_speed"] = [bench_real_speed(8), bench_real_speed(16)]
        if args.real_only:
            res["real_rejection"] = bench_real_rejection(list(REAL_MESHES), range(5))
        write_json(args.out, res)
        return 0

    # compile the numba kernels outside the timings
    t0 = time.perf_counter()
    warm = simulate_candidates(4, n_vertices=50, n_faces=50, n_corrupted=0)
    consistency_matrix(warm["colors"], warm["visible"])
    vertex_color_modes(warm["colors"], warm["visible"])
    vertex_color_modes(warm["colors"], warm["visible"], kernel="gaussian")
    compile_s = time.perf_counter() - t0

    res = dict(
        machine=dict(python=platform.python_version(), cpus=os.cpu_count(), platform=platform.platform()),
        quick=args.quick,
        numba_warmup_s=compile_s,
    )
    res["optimality"] = bench_optimality(20 if args.quick else 60)
    res["speed"] = [
        bench_speed(24, 1, ("SCS", "CLARABEL"), masked=True),
        bench_speed(48, 2, ("SCS",) if args.quick else ("SCS", "CLARABEL"), masked=True),
    ]
    seeds = range(4 if args.quick else 12)
    res["rejection"] = [bench_rejection(seeds, cap_deg=38.0), bench_rejection(seeds, cap_deg=22.0)]
    write_json(args.out, res)

    o = res["optimality"]
    print(f"(a) optimality, {o['n_instances']} instances (n = 8-12), gap = (obj - opt) / opt")
    print(f"    {'method':16s} {'mean gap':>9s} {'median':>8s} {'worst':>8s} {'optimal':>8s}")
    for m in ("sdp", "greedy", "greedy_noprune"):
        st = o[m]
        print(f"    {m:16s} {st['mean_rel_gap']:9.4f} {st['median_rel_gap']:8.4f} {st['worst_rel_gap']:8.4f} {st['fraction_optimal']:8.2f}")
    print(f"    sdp always covers: {o['sdp_always_covers']}, mean rounds {o['mean_rounds']:.2f}, "
          f"first-round bound valid: {o['lower_bound_valid']}")
    print("(b) speed (s), 24k faces / 12.7k vertices")
    for sp in res["speed"]:
        t = sp["timings"]
        print(f"    n={sp['n_views']}: mean shift {t['mean_shift']:.3f}, image scores {t['image_scores']:.3f}, "
              f"consistency {t['consistency']:.3f}, coverage {t['coverage']:.3f}; stage total (SCS) {sp['stage_total_s']:.3f}")
        for k, v in sp["solvers"].items():
            print(f"      {k:18s} rounds {v['rounds']:2d} total {v['sdp_total_s']:7.3f}  obj {v['objective']:.4f}  "
                  f"sel {v['indices']}")
        print(f"      greedy obj {sp['greedy']:.4f}; corrupted {sp['corrupted']}")
    print("(c) rejection of corrupted views (recall: corrupted left out / corrupted; precision: corrupted / "
          "left out; clean: clean / selected)")
    for rj in res["rejection"]:
        print(f"    {rj['seeds']} seeds, n = {rj['n_views']}, {rj['n_corrupted']} corrupted, cap {rj['cap_deg']:.0f} deg "
              f"(chance clean fraction {rj['chance_clean_fraction']:.2f})")
        for m, st in rj["summary"].items():
            print(f"      {m:12s} recall {st['rejection_recall']:.2f} precision {st['rejection_precision']:.2f} "
                  f"clean {st['selected_clean_fraction']:.2f} mean selected {st['mean_selected']:.1f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
