"""Benchmark: SIFT Flow vs OpenCV DIS, Farneback and DeepFlow on known smooth warps.

Usage: ``python benchmarks/bench_sift_flow.py [--quick | --speed-only]``

Accuracy: real photographs (skimage.data, one with a large sky) and the mug texture are warped by
random low-frequency displacement fields of up to ``AMP`` px with the exact construction
``source(x) = target(x + f(x))`` (``cv2.remap``), so ``f`` is the ground-truth flow in the
source->target convention ``flow[y, x] = (dx, dy)``. The target then gets an appearance change
(none; smooth gain field + tone curve; blur + noise; permuted colour channels; all of them).
Mean endpoint error (EPE) over all pixels whose match lies inside the image (the headline);
the JSON also holds the EPE restricted to "informative" (textured) pixels, near image
structure. The OpenCV methods (DIS medium preset, Farneback, DeepFlow with
``cv2.optflow.createOptFlow_DeepFlow`` defaults) run on the grayscale ``(source, target)`` and
return flow in the same convention; SIFT Flow gets the colour images.

Two image sets: ``TUNED`` (the images the method was developed on, seeds 0 and 1) and
``HELD_OUT`` (other skimage.data images and mesh textures, with field/perturbation seeds never
used during development). ``sift_flow_most_accurate_under_appearance_change`` compares the mean
EPE over the four non-clean conditions, per set.

Speed: one 512x512 pair, median of a few runs, after a warm-up (numba compilation excluded).
Writes ``benchmarks/results/sift_flow.json`` (temporary name, then rename).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np
import skimage.data

from consistentex.align.sift_flow import SiftFlowConfig, sift_flow
from consistentex.align.known_flow import smooth_flow_field, warp_with_flow

RESULTS = Path(__file__).resolve().parent / "results" / "sift_flow.json"
MESHES = Path("/work/shared/data/meshes")
MUG = MESHES / "mug/mug.png"
AMP = 15.0
# images the method was developed on ("tuned") and images it never saw during development
TUNED = ["astronaut", "coffee", "chelsea", "rocket", "mug"]
HELD_OUT = ["camera", "immunohistochemistry", "hubble_deep_field", "retina", "coins",
            "duck_texture", "fuze_uv", "bell_pepper"]
HELD_OUT_SEEDS = [201, 202]  # fields and perturbation seeds never used during development
_FILES = {"mug": MUG, "fuze_uv": MESHES / "fuze/fuze uv.jpg",
          "bell_pepper": MESHES / "bell_pepper/bell_pepper_no_stem_color.png"}


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(path)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_photo(name: str, size: int) -> np.ndarray:
    if name in _FILES:
        img = _read_rgb(_FILES[name])
    elif name == "duck_texture":
        import trimesh  # the duck's texture is embedded in the GLB

        scene = trimesh.load(MESHES / "duck/Duck.glb")
        geom = next(iter(scene.geometry.values()))
        img = np.asarray(geom.visual.material.baseColorTexture.convert("RGB"))
    else:
        img = getattr(skimage.data, name)()
    if img.ndim == 2:
        img = np.stack([img] * 3, axis=-1)
    img = img[:, :, :3]
    h, w = img.shape[:2]
    s = min(h, w)
    img = img[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s]
    return cv2.resize(np.ascontiguousarray(img), (size, size), interpolation=cv2.INTER_AREA)




def informative(img: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    m = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)) > 20
    return cv2.dilate(m.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)


def appearance(img: np.ndarray, kind: str, seed: int) -> np.ndarray:
    rng = np.random.default_rng(1000 + seed)
    h, w = img.shape[:2]
    f = img.astype(np.float32) / 255.0
    if kind in ("gain_tone", "all"):
        gain = cv2.resize(rng.uniform(0.5, 1.5, (3, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        f = np.clip(f * gain[..., None], 0, 1) ** 0.55
    if kind in ("blur_noise", "all"):
        f = cv2.GaussianBlur(f, (0, 0), 1.2) + rng.normal(0, 0.03, f.shape).astype(np.float32)
    if kind in ("permute", "all"):
        f = f[:, :, [2, 0, 1]]
    return np.clip(f * 255 + 0.5, 0, 255).astype(np.uint8)


def _gray(img):
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def flow_dis(s, t):
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    return dis.calc(_gray(s), _gray(t), None)


def flow_farneback(s, t):
    return cv2.calcOpticalFlowFarneback(_gray(s), _gray(t), None, 0.5, 5, 15, 3, 5, 1.2, 0)


def flow_deepflow(s, t):
    return cv2.optflow.createOptFlow_DeepFlow().calc(_gray(s), _gray(t), None)


def flow_siftflow(s, t):
    return sift_flow(s, t)


METHODS = {"sift_flow": flow_siftflow, "dis": flow_dis, "farneback": flow_farneback, "deepflow": flow_deepflow}
CONDITIONS = ["clean", "gain_tone", "blur_noise", "permute", "all"]


def run_accuracy(images, size, seeds):
    rows = []
    for name in images:
        target0 = load_photo(name, size)
        for seed in seeds:
            gt = smooth_flow_field(size, size, AMP, seed + 17 * len(name))
            source, valid = warp_with_flow(target0, gt)
            inf = valid & informative(source)
            for cond in CONDITIONS:
                target = target0 if cond == "clean" else appearance(target0, cond, seed)
                for meth, fn in METHODS.items():
                    t0 = time.perf_counter()
                    fl = fn(source, target).astype(np.float32)
                    dt = time.perf_counter() - t0
                    err = np.linalg.norm(fl - gt, axis=-1)
                    rows.append(
                        dict(image=name, seed=seed, condition=cond, method=meth,
                             epe=float(err[valid].mean()), epe_informative=float(err[inf].mean()),
                             time_s=dt, finite=bool(np.isfinite(fl).all()))
                    )
                print(f"  {name:10s} seed {seed} {cond:10s} " + "  ".join(
                    f"{r['method']}={r['epe']:.2f}" for r in rows[-len(METHODS):]), flush=True)
    return rows


def summarize(rows):
    """Per condition and method: mean EPE over all valid pixels (headline) and over textured
    ("informative") pixels; 'appearance_change' pools the four non-clean conditions."""
    table = {}
    for cond in CONDITIONS + ["appearance_change"]:
        table[cond] = {}
        for meth in METHODS:
            sel = [r for r in rows if r["method"] == meth and
                   (r["condition"] == cond or (cond == "appearance_change" and r["condition"] != "clean"))]
            table[cond][meth] = dict(
                epe=float(np.mean([r["epe"] for r in sel])),
                epe_informative=float(np.mean([r["epe_informative"] for r in sel])),
                n=len(sel))
    per_image = {}
    for r in rows:
        per_image.setdefault(r["image"], {}).setdefault(r["condition"], {}).setdefault(r["method"], []).append(r["epe"])
    per_image = {i: {c: {m: float(np.mean(v)) for m, v in d2.items()} for c, d2 in d.items()} for i, d in per_image.items()}
    return table, per_image


def run_speed(n_runs):
    img = load_photo("astronaut", 512)
    gt = smooth_flow_field(512, 512, AMP, 3)
    source, _ = warp_with_flow(img, gt)
    out = {}
    for meth, fn in METHODS.items():
        fn(source, img)  # warm-up (numba compile / caches)
        ts = []
        for _ in range(n_runs):
            t0 = time.perf_counter()
            fn(source, img)
            ts.append(time.perf_counter() - t0)
        out[meth] = dict(median_s=float(np.median(ts)), runs_s=ts)
        print(f"  512x512 {meth:10s} median {np.median(ts):.3f} s  runs {[round(t, 3) for t in ts]}", flush=True)
    return out


def print_table(title, table):
    print(f"\n{title}: mean EPE (px) over valid pixels [textured pixels]; * = best")
    print(f"{'condition':18s}" + "".join(f"{m:>20s}" for m in METHODS))
    for cond, d in table.items():
        best = min(d, key=lambda m: d[m]["epe"])
        print(f"{cond:18s}" + "".join(
            f"{d[m]['epe']:>11.3f}{'*' if m == best else ' '}[{d[m]['epe_informative']:5.2f}]" for m in METHODS))


def _most_accurate(table):
    return bool(min(table["appearance_change"], key=lambda m: table["appearance_change"][m]["epe"]) == "sift_flow")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer images and seeds, smaller images")
    ap.add_argument("--speed-only", action="store_true",
                    help="rerun only the 512x512 timing and update it in the existing JSON (accuracy kept)")
    args = ap.parse_args()
    if args.speed_only:
        result = json.loads(RESULTS.read_text())
        load_before = os.getloadavg()
        result["speed_512"] = run_speed(3 if not result.get("quick") else 2)
        result["machine"].update(loadavg_before_speed=load_before, loadavg_after_speed=os.getloadavg())
        _write(result)
        return
    if args.quick:
        images, held, size, seeds, held_seeds, n_runs = ["astronaut", "rocket"], ["camera", "fuze_uv"], 192, [0], [201], 2
    else:
        images, held, size, seeds, held_seeds, n_runs = TUNED, HELD_OUT, 256, [0, 1], HELD_OUT_SEEDS, 3
    print(f"accuracy (tuned): {len(images)} images x {len(seeds)} fields (<= {AMP} px) x {len(CONDITIONS)} conditions, {size}x{size}")
    rows = run_accuracy(images, size, seeds)
    table, per_image = summarize(rows)
    print(f"accuracy (held out): {len(held)} images x seeds {held_seeds}")
    rows_h = run_accuracy(held, size, held_seeds)
    table_h, per_image_h = summarize(rows_h)
    print_table("tuned images", table)
    print_table("held-out images", table_h)
    print("\nspeed: one 512x512 pair")
    load_before = os.getloadavg()
    speed = run_speed(n_runs)
    result = dict(
        benchmark="sift_flow", quick=args.quick, size=size, max_displacement_px=AMP, images=images, seeds=seeds,
        conditions=CONDITIONS, config=SiftFlowConfig().model_dump(),
        epe_note="epe: mean over all valid pixels (headline); epe_informative: pixels within 4 px of a Sobel edge > 20",
        table=table, per_image=per_image, rows=rows,
        held_out=dict(images=held, seeds=held_seeds, table=table_h, per_image=per_image_h, rows=rows_h,
                      sift_flow_most_accurate_under_appearance_change=_most_accurate(table_h)),
        speed_512=speed, machine=dict(platform=platform.platform(), cpus=os.cpu_count(),
                                      numba_threads=os.environ.get("NUMBA_NUM_THREADS"),
                                      loadavg_before_speed=load_before, loadavg_after_speed=os.getloadavg()),
        sift_flow_most_accurate_under_appearance_change=_most_accurate(table),
    )
    _write(result)


def _write(result):
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    tmp = RESULTS.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1))
    os.replace(tmp, RESULTS)
    print(f"\nwrote {RESULTS}")


if __name__ == "__main__":
    main()
