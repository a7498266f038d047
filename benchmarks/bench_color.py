"""Stage III a (colour adjustment) against known illumination fields, and its speed.

Synthetic views: clean renders of textured meshes (their own textures), relit by
``perturb.illumination_fields`` only (no drift, no content change) at several severities and
seeds. For each case: RMSE to the clean views (0-255) after one best global per-channel
gain/offset (the global ambiguity no colour adjustment can resolve) before and after, the mean
overlap residual before/after, and the contrast kept (per-view std of the foreground over that of
the clean view, and over that of the input). sRGB vs linear working space; the fidelity weight
mu1 (contrast vs agreement); the sample stride; and the time of one call for 10 views at 512 x 512
split into setup (pairs, correspondences, samples), solve and apply.

    python benchmarks/bench_color.py            # -> benchmarks/results/color.json
    python benchmarks/bench_color.py --quick    # fewer cases
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402

from consistentex.align.color import ColorConfig, adjust_colors  # noqa: E402
from consistentex.mesh import load_mesh  # noqa: E402
from consistentex.perturb import PerturbConfig, perturb_views  # noqa: E402
from consistentex.render import render_gbuffers  # noqa: E402
from consistentex.rig import RigConfig, default_rig  # noqa: E402

MESHES = Path(os.environ.get("CONSISTENTEX_MESHES", Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes"))
CASES = {  # name: (mesh file, texture or None); spot, duck textured; mug nearly flat; pepper smooth
    "spot": ("spot/spot_triangulated.obj", "spot/spot_texture.png"),
    "duck": ("duck/Duck.glb", None),
    "mug": ("mug/mug.obj", None),
    "bell_pepper": ("bell_pepper/yellow_bell_pepper_no_stem_low.gltf", None),
}


def rig(size: int):
    """10 views: two staggered rings of 5 (elevations -20 and 30 degrees)."""
    return default_rig(RigConfig(width=size, height=size, n_azimuth=5, elevations_deg=(-20.0, 30.0), top=False, bottom=False))


def fit_rmse(images, clean, masks) -> float:
    errs = []
    for c in range(3):
        a = images[..., c][masks].astype(float)
        b = clean[..., c][masks].astype(float)
        A = np.stack([a, np.ones_like(a)], 1)
        coef = np.linalg.lstsq(A, b, rcond=None)[0]
        errs.append(np.mean((A @ coef - b) ** 2))
    return float(np.sqrt(np.mean(errs)))


def contrast(images, ref, masks) -> np.ndarray:
    return np.array([images[v][masks[v]].astype(float).std() / max(ref[v][masks[v]].astype(float).std(), 1e-9)
                     for v in range(len(images)) if masks[v].any()])


def render(name: str, size: int):
    mesh_file, tex = CASES[name]
    mesh = load_mesh(MESHES / mesh_file, texture=(MESHES / tex) if tex else None)
    cams = rig(size)
    gb = render_gbuffers(mesh, cams)
    if gb.albedo is None:
        raise SystemExit(f"{name} has no texture")
    return mesh, cams, gb


def relight(gb, severity: float, seed: int):
    cfg = PerturbConfig(seed=seed, content_severity=0.0, drift_px=0.0, illumination_severity=severity)
    return perturb_views(gb.albedo, gb.mask, cfg).images


def one(mesh, cams, gb, images, cfg: ColorConfig) -> dict:
    clean, m = gb.albedo, gb.mask
    res = adjust_colors(mesh, gb, cams, images, config=cfg)
    c_clean, c_in = contrast(res.images, clean, m), contrast(res.images, images, m)
    return {
        "rmse_before": round(fit_rmse(images, clean, m), 3), "rmse_after": round(fit_rmse(res.images, clean, m), 3),
        "residual_before": round(res.residual_before, 3), "residual_after": round(res.residual_after, 3),
        "contrast_vs_clean_mean": round(float(c_clean.mean()), 3), "contrast_vs_clean_min": round(float(c_clean.min()), 3),
        "contrast_vs_input_mean": round(float(c_in.mean()), 3),
        "input_contrast_vs_clean_mean": round(float(contrast(images, clean, m).mean()), 3),
        "iterations": res.iterations, "converged": res.converged, "samples": res.samples,
        "seconds": round(res.seconds["total"], 3),
    }


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--size", type=int, default=256, help="image size of the quality sweep")
    args = ap.parse_args(argv)
    meshes = ["spot", "mug"] if args.quick else list(CASES)
    severities = [0.3] if args.quick else [0.15, 0.3, 0.45]
    seeds = [0] if args.quick else [0, 1]
    out = {"size": args.size, "views": 10, "config": ColorConfig().model_dump(mode="json"),
           "note": "rmse: 0-255 sRGB, to the clean views after one best global per-channel gain/offset; residual: mean "
                   "Euclidean RGB overlap difference, 0-255; contrast: per-view foreground std ratio. Timings on a shared "
                   "2-core machine (other jobs ran): compare ratios within one run.",
           "quality": [], "color_space": [], "mu1": [], "stride": [], "timing_512": {}}

    print(f"{'mesh':<12s} {'sev':>4s} {'seed':>4s} {'space':<6s} {'rmse in':>8s} {'out':>6s} {'resid in':>8s} {'out':>6s} "
          f"{'c/clean':>7s} {'c/in':>5s} {'it':>4s} {'s':>5s}")
    for name in meshes:
        mesh, cams, gb = render(name, args.size)
        for sev in severities:
            for seed in seeds:
                images = relight(gb, sev, seed)
                for space in ("srgb", "linear"):
                    r = one(mesh, cams, gb, images, ColorConfig(color_space=space))
                    row = {"mesh": name, "severity": sev, "seed": seed, "color_space": space, **r}
                    (out["quality"] if space == "srgb" else out["color_space"]).append(row)
                    print(f"{name:<12s} {sev:4.2f} {seed:4d} {space:<6s} {r['rmse_before']:8.2f} {r['rmse_after']:6.2f} "
                          f"{r['residual_before']:8.2f} {r['residual_after']:6.2f} {r['contrast_vs_clean_mean']:7.3f} "
                          f"{r['contrast_vs_input_mean']:5.3f} {r['iterations']:4d} {r['seconds']:5.2f}")
        # the identity: clean views stay put
        r = one(mesh, cams, gb, gb.albedo, ColorConfig())
        out.setdefault("clean", []).append({"mesh": name, **r})
        print(f"{name:<12s} clean views: residual {r['residual_before']:.2f} -> {r['residual_after']:.2f}, contrast {r['contrast_vs_clean_min']:.3f} (min)")

    def summary(rows):
        keys = ("rmse_before", "rmse_after", "residual_before", "residual_after", "contrast_vs_clean_mean", "contrast_vs_input_mean")
        return {k: round(float(np.mean([r[k] for r in rows])), 3) for k in keys}

    out["summary"] = {"srgb": summary(out["quality"]), "linear": summary(out["color_space"])}
    print("mean over cases:", out["summary"])

    # fidelity weight: contrast against agreement (spot, severity 0.3, seed 0)
    mesh, cams, gb = render("spot", args.size)
    images = relight(gb, 0.3, 0)
    for mu1 in ([0.01, 0.05, 0.2] if args.quick else [0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5]):
        r = one(mesh, cams, gb, images, ColorConfig(mu1=mu1))
        out["mu1"].append({"mu1": mu1, **r})
        print(f"mu1 {mu1:6.3f}: rmse {r['rmse_after']:6.2f}  residual {r['residual_after']:6.2f}  contrast/clean {r['contrast_vs_clean_mean']:.3f}")

    # 10 views at 512 x 512: time of one call, and what the sample stride costs
    mesh, cams, gb = render("spot", 512)
    images = relight(gb, 0.3, 0)
    adjust_colors(mesh, gb, cams, images)  # warm-up (imports, caches)
    runs = []
    for _ in range(3):
        t = time.process_time()
        res = adjust_colors(mesh, gb, cams, images)
        runs.append({**{k: round(v, 3) for k, v in res.seconds.items()}, "cpu": round(time.process_time() - t, 3)})
    best = min(runs, key=lambda r: r["total"])
    out["timing_512"] = {"mesh": "spot", "views": 10, "size": 512, "samples": res.samples, "stride": res.stride,
                         "iterations": res.iterations, "pairs": len(res.pairs), "runs": runs, "best": best,
                         "load_average_1min": round(os.getloadavg()[0], 2)}
    print(f"512 x 512, 10 views: best total {best['total']:.2f} s (setup {best['setup']:.2f}, solve {best['solve']:.2f}, "
          f"apply {best['apply']:.2f}; cpu {best['cpu']:.2f}), {res.samples} samples, {res.iterations} iterations, "
          f"load {out['timing_512']['load_average_1min']}")
    ref = None
    for stride in [4, 8, 12, 16, 24]:
        t = time.process_time()
        r = one(mesh, cams, gb, images, ColorConfig(stride=stride))
        r["cpu"] = round(time.process_time() - t, 3)
        out["stride"].append({"stride": stride, **r})
        print(f"stride {stride:3d}: samples {r['samples']:7d}  rmse {r['rmse_after']:6.2f}  contrast/clean {r['contrast_vs_clean_mean']:.3f}  "
              f"{r['seconds']:6.2f} s (cpu {r['cpu']:.2f})")
    write_results("color", out)


if __name__ == "__main__":
    main()
