"""Stage I by diffusion: what the phases change, and how long the real architecture takes.

1. Consistency (tiny random-weight model, spot, the default 26-view rig at 96x96, 10 DDIM
   steps): for phase 1 = shared noise texture vs i.i.d. noise, with and without phase 2, the
   latent disagreement on shared texels at the first phase-2 step (before its latent UV
   mapping) and after the last phase-2 step, and the decoded views' mean absolute colour
   difference on overlaps (view j brought into view i by the geometry, g_ij). Random weights
   make the images noise shaped by depth: these numbers measure the mechanism, not the look.
2. Timing of the real architecture (SD 1.5 UNet + depth ControlNet sizes, random weights,
   classifier-free guidance): 24 candidates, 30 steps, 512x512 in float16 on a GPU when one
   is available; on a CPU at a reduced size (stated in the results), with the per-UNet-call
   cost and a linear extrapolation to the full job. Target on one H100: <= 60 s.

    python benchmarks/bench_generate.py [--skip-sd15]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402

MESH = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes" / "spot" / "spot_triangulated.obj"


def overlap_difference(mesh, gb, cams, images, pairs) -> float:
    """Mean |view i - view j at g_ij| (uint8 sRGB units) over the overlap pixels of ``pairs``."""
    from consistentex.correspond import correspondence

    diffs = []
    for i, j in pairs:
        coords, ov = correspondence(mesh, gb, cams, i, j)
        if ov.sum() < 20:
            continue
        x = np.clip(np.round(coords[..., 0]).astype(int), 0, images.shape[2] - 1)
        y = np.clip(np.round(coords[..., 1]).astype(int), 0, images.shape[1] - 1)
        d = np.abs(images[i].astype(np.float64) - images[j][y, x].astype(np.float64))[ov]
        diffs.append(d.mean())
    return float(np.mean(diffs))


def consistency(size: int = 96, steps: int = 10) -> dict:
    import torch

    from consistentex.bake.atlas import uv_atlas
    from consistentex.generate import DiffusionModel, GenerateConfig, generate_views, random_components
    from consistentex.generate.latent_uv import latent_uv_map, sync_residual
    from consistentex.mesh import load_mesh
    from consistentex.render import render_gbuffers
    from consistentex.rig import RigConfig, default_rig

    torch.set_num_threads(2)
    mesh = load_mesh(MESH)
    cams = default_rig(RigConfig(width=size, height=size))
    gb = render_gbuffers(mesh, cams, albedo=None)
    atlas = uv_atlas(mesh)
    model = DiffusionModel.from_components(random_components("tiny", seed=0), device="cpu")
    pairs = [(i, j) for i in range(len(cams)) for j in range(len(cams)) if i < j]
    out = {"views": len(cams), "size": size, "steps": steps, "model": "tiny random weights, CPU float32", "runs": {}}
    for phase1 in ("noise_texture", "independent"):
        for phase2 in (True, False):
            cfg = GenerateConfig(prompt="a spotted cow", steps=steps, guidance=1.0, phase1=phase1,
                                 **({} if phase2 else {"phase2_start": 1000, "phase3_start": 1000}))
            um = latent_uv_map(mesh, atlas.uv, atlas.faces, gb, cams, 8, texture_scale=cfg.texture_scale,
                               exponent=cfg.weight_exponent)
            trace = []
            t0 = time.perf_counter()  # includes the residual measurements of the callback
            gv = generate_views(model, mesh, cams, gb, cfg, atlas.uv, atlas.faces, seed=0,
                                callback=lambda k, t, p, z: trace.append((k, t, p, sync_residual(z, um))))
            secs = time.perf_counter() - t0
            from consistentex.generate.latent_uv import initial_latents

            z0 = initial_latents(um, 4, 0, phase1)
            key = f"phase1={phase1},phase2={'on' if phase2 else 'off'}"
            out["runs"][key] = {
                "latent_residual_init": round(sync_residual(z0, um), 5),
                "latent_residual_per_step": [round(r, 5) for *_, r in trace],
                "phases": gv.phases.tolist(),
                "overlap_abs_diff_u8": round(overlap_difference(mesh, gb, cams, gv.images, pairs), 3),
                "seconds": round(secs, 2)}
            print(key, out["runs"][key])
    out["latent_texture_size"] = gv.texture_size
    out["shared_fraction"] = round(gv.shared_fraction, 4)
    out["duplicate_fraction"] = round(gv.duplicate_fraction, 4)
    return out


def sd15_timing() -> dict:
    import torch

    from consistentex.generate import DiffusionModel, GenerateConfig, generate_views, random_components
    from consistentex.bake.atlas import uv_atlas
    from consistentex.mesh import load_mesh
    from consistentex.render import render_gbuffers
    from consistentex.rig import RigConfig, default_rig

    cuda = torch.cuda.is_available()
    n, steps, size = (24, 30, 512) if cuda else (2, 2, 128)
    t0 = time.perf_counter()
    model = DiffusionModel.from_components(random_components("sd15", seed=0), device="auto")
    build = time.perf_counter() - t0
    mesh = load_mesh(MESH)
    cams = default_rig(RigConfig(width=size, height=size, n_azimuth=8, elevations_deg=(-25.0, 5.0, 35.0),
                                 top=False, bottom=False))[:n]
    gb = render_gbuffers(mesh, cams, albedo=None)
    atlas = uv_atlas(mesh)
    cfg = GenerateConfig(prompt="a spotted cow", steps=steps, batch_size=24 if cuda else 2)
    if cuda:  # warm-up (cuDNN autotuning, allocator)
        generate_views(model, mesh, cams[:2], gb.__class__(*(a[:2] for a in (gb.face_id, gb.bary, gb.depth, gb.normal, gb.mask))),
                       cfg.model_copy(update={"steps": 2}), atlas.uv, atlas.faces)
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    gv = generate_views(model, mesh, cams, gb, cfg, atlas.uv, atlas.faces)
    if cuda:
        torch.cuda.synchronize()
    secs = time.perf_counter() - t0
    res = {"device": gv.device, "dtype": gv.dtype, "candidates": n, "steps": steps, "size": size,
           "guidance": cfg.guidance, "seconds": round(secs, 2), "build_random_weights_seconds": round(build, 1),
           "unet_params_m": round(sum(p.numel() for p in model.unet.parameters()) / 1e6, 1),
           "controlnet_params_m": round(sum(p.numel() for p in model.controlnet.parameters()) / 1e6, 1)}
    if not cuda:
        res["note"] = ("no GPU: CPU float32 at a reduced size (2 candidates, 2 steps, 128x128); the full job is "
                       "24 candidates x 30 steps at 512x512 (16x the latent pixels, attention more)")
        res["per_view_step_seconds"] = round(secs / (n * steps), 2)
    print(res)
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-sd15", action="store_true")
    args = ap.parse_args()
    res = {"consistency": consistency()}
    if not args.skip_sd15:
        res["sd15_timing"] = sd15_timing()
    write_results("generate", res)


if __name__ == "__main__":
    main()
