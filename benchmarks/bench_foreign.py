"""Inconsistencies that our own generator does not make, imported through ``--views``.

``consistentex.perturb`` draws smooth drift fields, smooth gain/offset fields and blob-shaped
content changes inside the object mask, and keeps the silhouette bit for bit. Views made by
other tools go wrong in other ways. This benchmark renders the clean views of a mesh with known
texture, corrupts them with its own code (numpy/OpenCV only, nothing from ``consistentex.perturb``)
one kind at a time at three severities, composites them on a white background without alpha,
writes a nerfstudio ``transforms.json`` and runs ``consistentex texture --views`` through the CLI,
the way a user's views come in. The result's OBJ is scored on the held-out cameras the synthetic
runs use (``eval.held_out_views`` of them).

Kinds (severity levels in brackets; pixels at the benchmark's view size):

- ``shift``   every view translated as a whole, silhouette included, by [1, 2, 4] px in a random direction
- ``rotate``  every view rotated about its centre by +-[0.5, 1, 2] degrees (random sign)
- ``exposure`` per view and channel, a global sRGB gain 1 + s*u, u in [-1, 1], s = [0.1, 0.2, 0.4]
              (the channels share 70 % of u: exposure plus white balance)
- ``gamma``   per view, sRGB values raised to 2**(s*u), s = [0.15, 0.3, 0.6]
- ``blur``    half of the views blurred, Gaussian sigma [0.7, 1.5, 3] px
- ``wrong``   [1/8, 1/4, 1/2] of the views replaced by the same view of a different texture
              (the mesh's texture with its hue rotated 120 degrees and its rows flipped)
- ``noise``   Gaussian noise sigma [2, 5, 10] / 255, then JPEG quality [85, 60, 35]
- ``patch``   a quarter of the views get the wrong texture (as ``wrong``) pasted over an elliptic
              region of [10, 25, 40] % of their object pixels (a repainted region: partly wrong views)
- ``patch-mix`` ``patch``, then every view's exposure as ``exposure`` at s = 0.2 and a shift of
              1 px as ``shift`` (views that are partly wrong, lit differently and drifted at once)

    python benchmarks/bench_foreign.py                      # spot, 192 px, all kinds, full/average/mvs
    python benchmarks/bench_foreign.py --meshes duck --kinds shift wrong --levels 1 2

Writes ``benchmarks/results/foreign.json`` (``--name``) and prints a table. Set
``PREFECT_API_URL`` to a kept server (``consistentex server start``) to skip Prefect's start-up.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402
from bench_ablation import MESH_ARGS, MESHES  # noqa: E402

LEVELS = {
    "shift": [1.0, 2.0, 4.0],
    "rotate": [0.5, 1.0, 2.0],
    "exposure": [0.1, 0.2, 0.4],
    "gamma": [0.15, 0.3, 0.6],
    "blur": [0.7, 1.5, 3.0],
    "wrong": [0.125, 0.25, 0.5],
    "noise": [2.0, 5.0, 10.0],
    "patch": [0.1, 0.25, 0.4],
    "patch-mix": [0.1, 0.25, 0.4],
}
JPEG_QUALITY = [85, 60, 35]
BACKGROUND = 255
METHODS = {"full": ["--method", "full"], "average": ["--method", "average"], "mvs": ["--method", "mvs"],
           "best-view": ["--method", "best-view"], "full --iterations 1": ["--method", "full", "--iterations", "1"],
           "full --no-select": ["--method", "full", "--no-select"],
           # the selection of view regions off (the view-level selection alone)
           "full --set selection.regions=false": ["--method", "full", "--set", "selection.regions=false"],
           # the paper's bake (each face from its labelled view alone); the default blends (bake.blend_sigma)
           "full --set bake.blend_sigma=0": ["--method", "full", "--set", "bake.blend_sigma=0"],
           # MVS-Texturing's own inlier start (every view that sees the face); the default starts from the median
           "mvs --set mvs.outlier_init=all": ["--method", "mvs", "--set", "mvs.outlier_init=all"],
           "mvs --set mvs.outlier_init=median": ["--method", "mvs", "--set", "mvs.outlier_init=median"],
           # Stage IV's per-view sharpness term (stitch.sharpness_weight)
           "full --set stitch.sharpness_weight=2": ["--method", "full", "--set", "stitch.sharpness_weight=2"],
           "full --set stitch.sharpness_weight=0": ["--method", "full", "--set", "stitch.sharpness_weight=0"],
           "full --set align.adjusted_illumination_sigma=null": ["--method", "full", "--set",
                                                                 "align.adjusted_illumination_sigma=null"],
           # the pairwise flows' neighbours per view (align.max_neighbours)
           "full --set align.max_neighbours=4": ["--method", "full", "--set", "align.max_neighbours=4"],
           "full --set align.max_neighbours=8": ["--method", "full", "--set", "align.max_neighbours=8"]}


def _affine(img: np.ndarray, M: np.ndarray) -> np.ndarray:
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=(BACKGROUND,) * 3)


def _other_texture(img: np.ndarray) -> np.ndarray:
    """A plausible but wrong texture: hue rotated by 120 degrees, rows flipped."""
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    hsv[..., 0] = (hsv[..., 0].astype(np.int32) + 60) % 180
    return np.ascontiguousarray(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[::-1])


def patch_region(mask: np.ndarray, fraction: float, rng) -> np.ndarray:
    """(H, W) bool: an ellipse (random centre on the object, orientation and aspect in [0.6, 1])
    grown until it covers ``fraction`` of the object pixels of ``mask``."""
    H, W = mask.shape
    ys, xs = np.nonzero(mask)
    if not len(ys):
        return mask.copy()
    c = rng.integers(len(ys))
    ang, aspect = rng.uniform(0, np.pi), rng.uniform(0.6, 1.0)
    yy, xx = np.mgrid[:H, :W]
    u = (xx - xs[c]) * np.cos(ang) + (yy - ys[c]) * np.sin(ang)
    v = (yy - ys[c]) * np.cos(ang) - (xx - xs[c]) * np.sin(ang)
    r2 = u ** 2 + (v / aspect) ** 2
    inside = np.sort(r2[mask])
    return (r2 <= inside[min(int(fraction * len(inside)), len(inside) - 1)]) & mask


def paste_patches(images: np.ndarray, masks: np.ndarray, wrong_views: np.ndarray, fraction: float, rng,
                  share: float = 0.25) -> tuple[np.ndarray, list[int]]:
    """``share`` of the views (at least one) with ``wrong_views`` pasted over a :func:`patch_region`
    of ``fraction`` of their object pixels; returns the images and the views changed."""
    n = len(images)
    changed = sorted(rng.choice(n, max(1, round(share * n)), replace=False).tolist())
    out = images.copy()
    for k in changed:
        region = patch_region(masks[k], fraction, rng)
        out[k][region] = wrong_views[k][region]
    return out, changed


def corrupt(clean: np.ndarray, masks: np.ndarray, wrong_views: np.ndarray | None, kind: str, level: int,
            seed: int) -> tuple[np.ndarray, list[int]]:
    """The corrupted views on a white background, and the indices of the views changed."""
    rng = np.random.default_rng([seed, list(LEVELS).index(kind), level])
    s = LEVELS[kind][level]
    n = len(clean)
    on_white = np.where(masks[..., None], clean, np.uint8(BACKGROUND))
    out = on_white.copy()
    changed = list(range(n))
    if kind == "shift":
        for k in range(n):
            a = rng.uniform(0, 2 * np.pi)
            out[k] = _affine(on_white[k], np.float32([[1, 0, s * np.cos(a)], [0, 1, s * np.sin(a)]]))
    elif kind == "rotate":
        for k in range(n):
            h, w = clean.shape[1:3]
            M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), float(s * rng.choice([-1, 1])), 1.0)
            out[k] = _affine(on_white[k], M)
    elif kind in ("exposure", "gamma"):
        for k in range(n):
            shared, own = rng.uniform(-1, 1), rng.uniform(-1, 1, 3)
            u = 0.7 * shared + 0.3 * own
            x = on_white[k].astype(np.float64) / 255.0
            y = x * (1 + s * u) if kind == "exposure" else x ** (2.0 ** (s * shared))
            y = np.where(masks[k][..., None], np.clip(y, 0, 1), x)
            out[k] = np.round(y * 255).astype(np.uint8)
    elif kind == "blur":
        changed = sorted(rng.choice(n, n // 2, replace=False).tolist())
        for k in changed:
            out[k] = cv2.GaussianBlur(on_white[k], (0, 0), s)
    elif kind == "wrong":
        changed = sorted(rng.choice(n, max(1, round(s * n)), replace=False).tolist())
        for k in changed:
            out[k] = np.where(masks[k][..., None], wrong_views[k], np.uint8(BACKGROUND))
    elif kind in ("patch", "patch-mix"):
        out, changed = paste_patches(on_white, masks, wrong_views, s, rng)
        if kind == "patch-mix":
            for k in range(n):
                shared, own = rng.uniform(-1, 1), rng.uniform(-1, 1, 3)
                x = out[k].astype(np.float64) / 255.0
                y = np.where(masks[k][..., None], np.clip(x * (1 + 0.2 * (0.7 * shared + 0.3 * own)), 0, 1), x)
                a = rng.uniform(0, 2 * np.pi)
                out[k] = _affine(np.round(y * 255).astype(np.uint8), np.float32([[1, 0, np.cos(a)], [0, 1, np.sin(a)]]))
            changed = list(range(n))
    elif kind == "noise":
        for k in range(n):
            y = on_white[k].astype(np.float64) + rng.normal(0, s, on_white[k].shape)
            y = np.clip(np.round(y), 0, 255).astype(np.uint8)
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(y, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY[level]])
            out[k] = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    else:
        raise ValueError(kind)
    return out, changed


def _setup(mesh_name: str, size: int, seed: int):
    from consistentex.config import RunConfig
    from consistentex.mesh import load_mesh
    from consistentex.render import albedo_of, render_gbuffers
    from consistentex.rig import default_rig
    from consistentex.synthetic import ground_truth

    spec = MESH_ARGS[mesh_name]
    path = MESHES / spec[0]
    tex = str(MESHES / spec[spec.index("--texture") + 1]) if "--texture" in spec else None
    up = spec[spec.index("--up") + 1] if "--up" in spec else None
    rig = {"width": size, "height": size, **({"up": "+" + up} if up else {})}
    cfg = RunConfig.model_validate({"rig": rig, "seed": seed})
    mesh = load_mesh(path)
    cams = default_rig(cfg.rig)
    gt = ground_truth(mesh, tex, seed=seed)
    gb = render_gbuffers(gt.mesh, cams, albedo=None)
    clean = np.stack([albedo_of(gt.mesh, gb.face_id[k], gb.bary[k], gt.albedo) for k in range(gb.n_views)])
    if gt.albedo == "texture":
        other = replace(gt.mesh, textures=tuple(_other_texture(t) for t in gt.mesh.textures))
        wrong = np.stack([albedo_of(other, gb.face_id[k], gb.bary[k], "texture") for k in range(gb.n_views)])
    else:  # a solid texture: the same field seen through a permutation of its channels
        wrong = clean[..., ::-1].copy()
    return cfg, mesh, path, cams, gt, gb.mask, clean, wrong


def score(obj: Path, to_unit: np.ndarray, gt, cfg, n_eval: int, cams: list) -> dict:
    """Held-out PSNR/SSIM of a textured OBJ whose vertices ``to_unit`` maps into the unit frame, on
    the ``n_eval`` cameras the run's metrics stage uses (``cams``: the views' cameras)."""
    from consistentex.mesh import load_mesh
    from consistentex.metrics import eval_cameras, evaluate_texture

    res = load_mesh(obj)
    res = type(res)(res.vertices, res.faces, res.uv, res.textures, res.face_material, to_unit, "result")
    ev = evaluate_texture(res, gt.mesh if gt.albedo == "texture" else gt.albedo, eval_cameras(cfg, cams, n_eval))
    return {"psnr": round(float(ev["psnr"]), 2), "ssim": round(float(ev["ssim"]), 4)}


def main() -> None:
    from consistentex.views_io import save_transforms

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=["spot"], choices=sorted(MESH_ARGS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--kinds", nargs="+", default=list(LEVELS), choices=list(LEVELS))
    ap.add_argument("--levels", nargs="+", type=int, default=[0, 1, 2], choices=[0, 1, 2])
    ap.add_argument("--methods", nargs="+", default=["full", "average", "mvs"], choices=list(METHODS))
    ap.add_argument("--held-out", type=int, default=6)
    ap.add_argument("--clean", action="store_true", help="also run every method on the clean views")
    ap.add_argument("--work", default=None)
    ap.add_argument("--name", default="foreign")
    a = ap.parse_args()
    work = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="cx-foreign-"))
    rows = []
    for mesh_name in a.meshes:
        cfg, mesh, path, cams, gt, masks, clean, wrong = _setup(mesh_name, a.size, a.seed)
        cases = [("clean", None)] if a.clean else []
        cases += [(kind, lv) for kind in a.kinds for lv in a.levels]
        for kind, lv in cases:
            tag = f"{mesh_name}-{kind}" + ("" if lv is None else f"-{lv}")
            if lv is None:
                images, changed = np.where(masks[..., None], clean, np.uint8(BACKGROUND)), []
            else:
                images, changed = corrupt(clean, masks, wrong, kind, lv, a.seed)
            tj = save_transforms(work / tag / "views" / "transforms.json", mesh, cams, images)
            for method in a.methods:
                out = work / tag / "".join(c if c.isalnum() else "_" for c in method)
                cmd = [sys.executable, "-m", "consistentex.flows.cli", "texture", str(path), "--views", str(tj),
                       "--out", str(out), "--quiet", "--seed", str(a.seed), *METHODS[method],
                       "--set", f"rig.width={a.size}", "--set", f"rig.height={a.size}", "--set", "bake.size=1024",
                       "--set", f"eval.held_out_views={a.held_out}"]
                if cfg.rig.up != "+y":
                    cmd += ["--up", cfg.rig.up]
                t0 = time.perf_counter()
                r = subprocess.run(cmd, capture_output=True, text=True)
                row = {"mesh": mesh_name, "kind": kind, "level": None if lv is None else LEVELS[kind][lv],
                       "method": method, "size": a.size, "views_changed": len(changed),
                       "wall_s": round(time.perf_counter() - t0, 1)}
                if r.returncode != 0:
                    row["error"] = (r.stderr.strip().splitlines() or ["?"])[-1]
                else:
                    row.update(score(out / "textured.obj", mesh.to_unit, gt, cfg, a.held_out, cams))
                rows.append(row)
                print(f"  {mesh_name:6s} {kind:9s} {str(row['level']):6s} {method:20s} "
                      + (f"PSNR {row['psnr']:6.2f}  SSIM {row['ssim']:.3f}  wall {row['wall_s']:6.1f} s"
                         if "psnr" in row else f"error: {row['error']}"), flush=True)
                write_results(a.name, {"size": a.size, "seed": a.seed, "rows": rows, "complete": False})
    margins = {}
    for r in rows:
        if r["method"] != "full" or "psnr" not in r:
            continue
        others = [o["psnr"] for o in rows if o["mesh"] == r["mesh"] and o["kind"] == r["kind"]
                  and o["level"] == r["level"] and o["method"] != "full" and "psnr" in o]
        if others:
            margins[f"{r['mesh']}/{r['kind']}/{r['level']}"] = round(r["psnr"] - max(others), 2)
    print("full minus the best other method, dB:", json.dumps(margins))
    write_results(a.name, {"size": a.size, "seed": a.seed, "rows": rows, "full_margin_db": margins, "complete": True})


if __name__ == "__main__":
    main()
