"""Seam leveling after the labels of method 'full': on or off? (``bake.seam_leveling``)

The issue allowed MVS-Texturing's global seam leveling after the full method's bake "if it
measures better". This re-bakes finished 'full' runs (synthetic, with ground truth) both ways from
the same final labels and adjusted, warped views, and measures held-out PSNR/SSIM exactly as the
pipeline's evaluate stage does. Writes ``benchmarks/results/bake_choice.json``.

    python benchmarks/bench_bake_choice.py RUN_DIR [RUN_DIR ...]

Each RUN_DIR is the ``--out`` folder of a ``consistentex texture ... --synthetic --method full``
run (for example the folders ``bench_ablation.py --work DIR`` leaves).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402


def evaluate_both(run_dir: Path) -> dict:
    from consistentex.bake.atlas import uv_atlas
    from consistentex.bake.bake import bake
    from consistentex.metrics import eval_cameras, evaluate_texture
    from consistentex.mesh import validate_mesh
    from consistentex.synthetic import ground_truth
    from consistentex.tasks.alternate import bake_images
    from consistentex.tasks.context import RunContext, as_index
    from consistentex.tasks.stages import load_gbuffers

    ctx = RunContext.load(run_dir / "run.zarr")
    cfg, s = ctx.config, ctx.store
    if cfg.method != "full" or s.attrs("views").get("source") != "synthetic":
        raise SystemExit(f"{run_dir}: not a synthetic run of method 'full'")
    mesh = ctx.mesh.without_texture()
    cams = ctx.cameras()
    atlas = uv_atlas(mesh, use_existing_uv=cfg.bake.use_existing_uv, size=cfg.bake.size, padding=cfg.bake.gutter)
    gt = ground_truth(ctx.mesh, ctx.texture, seed=cfg.seed)
    ev_cams = eval_cameras(cfg, cams)
    images, gb = bake_images(ctx), load_gbuffers(ctx)
    labels, sel = as_index(s.read("labels", "labels")), as_index(s.read("select", "indices"))
    row = {"run": run_dir.name, "mesh": Path(ctx.mesh_path).name,
           "perturbation": {k: v for k, v in cfg.perturb.model_dump().items()
                            if k in ("content_severity", "illumination_severity", "drift_px")}}
    for name, level in (("off", False), ("on", True)):
        res, _ = bake("full", mesh, atlas, cams, images, gb, labels, selected=sel, size=cfg.bake.size,
                      gutter=cfg.bake.gutter, seam_leveling=level)
        result = validate_mesh(atlas.vertices, atlas.faces, uv=atlas.uv, textures=(res.texture,),
                               face_material=np.zeros(len(atlas.faces), np.int32), source="result")
        result = type(result)(result.vertices, result.faces, result.uv, result.textures, result.face_material,
                              ctx.mesh.to_unit, "result")
        ev = evaluate_texture(result, gt.mesh if gt.albedo == "texture" else gt.albedo, ev_cams)
        row[f"psnr_leveling_{name}"] = round(float(ev["psnr"]), 2)
        row[f"ssim_leveling_{name}"] = round(float(ev["ssim"]), 4)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--name", default="bake_choice")
    a = ap.parse_args()
    rows = []
    for run in a.runs:
        row = evaluate_both(run)
        rows.append(row)
        print(f"  {row['run']:24s} leveling off {row['psnr_leveling_off']:6.2f} dB / {row['ssim_leveling_off']:.4f}"
              f"   on {row['psnr_leveling_on']:6.2f} dB / {row['ssim_leveling_on']:.4f}", flush=True)
    mean = {k: round(float(np.mean([r[k] for r in rows])), 3)
            for k in ("psnr_leveling_off", "psnr_leveling_on", "ssim_leveling_off", "ssim_leveling_on")}
    print("mean:", mean)
    write_results(a.name, {"rows": rows, "mean": mean})


if __name__ == "__main__":
    main()
