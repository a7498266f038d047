"""Does the alternation do something? Misalignment against the known drift, per iteration, for
'full' as it is and with ``alternation.residual`` (iterations t >= 1 refine the last warp from
flows between the warped views on the focus).

Every case runs through the CLI (:func:`bench_ablation.run_case`: ``consistentex texture ...
--synthetic``), then its run store is read back. The truth is the synthetic drift: a drifted
view shows ``view_i(p) = clean_i(p + drift_i(p))``, and the warp of iteration t resamples it at
``p + D_i(p)``, so warped view i shows the clean content of ``c_i(p) = q + drift_i(q)``,
``q = p + D_i(p)``. Per iteration:

* ``epe_px``: mean ``|c_i(p) - p|`` over the selected views' object pixels: how far each warped
  view still is from the geometry (what a held-out view sees; the common part of the views' drift
  is in it, which no pairwise flow can see);
* ``seam_px``: the misalignment of two views where the labels cut between them (the cuts of that
  iteration's labels dilated by ``stitch.cut_dilation_px``): ``|g_ij(c_i(p)) - c_j(g_ij(p))|`` in
  view j's pixels, with ``g_ij`` the ground-truth correspondence of the G-buffers;
* the labels' ``changed_fraction`` and TRW-S ``energy``;

and the final held-out PSNR. Writes ``benchmarks/results/alternation.json``.

    python benchmarks/bench_alternation.py                      # spot mug duck pepper, 192 px, drift and all
    python benchmarks/bench_alternation.py --meshes spot --perturb drift
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402
from bench_ablation import METHODS, MESH_ARGS, run_case  # noqa: E402

VARIANTS = {"full": [], "full residual": ["alternation.residual=true"]}


def misalignment(store_path: Path) -> list[dict]:
    """Per iteration of the run in ``store_path``: epe_px, seam_px, changed_fraction, energy."""
    import cv2

    from consistentex.correspond import correspondence
    from consistentex.perturb import drift_fields
    from consistentex.sampling import remap
    from consistentex.stitch.labels import focus_masks
    from consistentex.tasks.alternate import _to_local
    from consistentex.tasks.context import RunContext, as_index
    from consistentex.tasks.stages import load_gbuffers, run_perturbation

    ctx = RunContext.load(store_path)
    s = ctx.store
    sel = as_index(s.read("select", "indices"))
    gb_all = load_gbuffers(ctx)
    drift, _ = drift_fields(gb_all.mask, run_perturbation(ctx.config))
    drift = drift[sel]
    gb = load_gbuffers(ctx, sel)
    cams = [ctx.cameras()[v] for v in sel]
    pairs = _to_local(as_index(s.read("iter/0/flow", "pairs")), sel).reshape(-1, 2)
    H, W = gb.mask.shape[1:]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)

    def at(a, x, y):
        return remap(np.ascontiguousarray(a, dtype=np.float32), x, y, cv2.BORDER_REPLICATE)

    g = {}
    for a, b in pairs.tolist():
        g[(a, b)] = correspondence(ctx.mesh, gb, cams, a, b)
        g[(b, a)] = correspondence(ctx.mesh, gb, cams, b, a)
    rows = []
    steps = []   # (iteration, displacement, labels group): the views unwarped first, at t = 0's cuts
    t = 0
    while s.has(f"iter/{t}/warp", "displacement"):
        steps.append((t, f"iter/{t}/warp", f"iter/{t}/labels"))
        t += 1
    if steps:
        steps.insert(0, ("unwarped", None, "iter/0/labels"))
    for t, wg, lg in steps:
        disp = (np.asarray(s.read(wg, "displacement"), dtype=np.float32) if wg else
                np.zeros((len(sel), H, W, 2), np.float32))
        shown = np.empty_like(disp)            # c_i(p): the clean pixel warped view i shows at p
        for k in range(len(sel)):
            qx, qy = xx + disp[k][..., 0], yy + disp[k][..., 1]
            dq = at(drift[k], qx, qy)
            shown[k] = np.stack([qx + dq[..., 0], qy + dq[..., 1]], -1)
        err = np.hypot(shown[..., 0] - xx, shown[..., 1] - yy)
        epe = float(err[gb.mask].mean())
        labels = _to_local(s.read(lg, "labels"), sel)
        fa, fb = focus_masks(gb, ctx.mesh.faces, labels, pairs, ctx.config.stitch.cut_dilation_px)
        seam = []
        for p, (a, b) in enumerate(pairs.tolist()):
            for (i, j), f in (((a, b), fa[p]), ((b, a), fb[p])):
                coords, ov = g[(i, j)]
                m = f & ov & gb.mask[i]
                if not m.any():
                    continue
                gi = at(coords, shown[i][..., 0], shown[i][..., 1])          # g_ij(c_i(p))
                cj = at(shown[j], coords[..., 0], coords[..., 1])            # c_j(g_ij(p))
                # only where g_ij is defined all around c_i(p) (no -1 of an unseen pixel blended in)
                ok = m & (at(ov.astype(np.float32), shown[i][..., 0], shown[i][..., 1]) > 0.999)
                seam.append(np.hypot(*(gi[ok] - cj[ok]).T))
        la, wa = s.attrs(lg), (s.attrs(wg) if wg else {})
        rows.append({"iteration": t, "epe_px": round(epe, 3),
                     "seam_px": round(float(np.concatenate(seam).mean()), 3) if seam else None,
                     "changed_fraction": la.get("changed_fraction") if wg else None,
                     "energy": la.get("energy") if wg else None,
                     "warp_residual_before": wa.get("residual_before"), "warp_residual_after": wa.get("residual_after")})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=["spot", "mug", "duck", "pepper"], choices=sorted(MESH_ARGS))
    ap.add_argument("--perturb", nargs="+", default=["drift", "all"], choices=["drift", "all"])
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--work", default=None, help="folder for the run folders (default: a temporary one)")
    ap.add_argument("--name", default="alternation")
    a = ap.parse_args()
    work = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="cx-alternation-"))
    METHODS.update({f"full @{v}": ["--method", "full"] for v in VARIANTS})
    rows = []
    for mesh in a.meshes:
        for kind in a.perturb:
            for v in a.variants:
                extra = [x for x in VARIANTS[v]]
                row = run_case(work / v.replace(" ", "_"), mesh, f"full @{v}", a.seed, a.size, kind, extra)
                row["variant"] = v
                if "psnr" in row:
                    from bench_ablation import case_command

                    _, out = case_command(work / v.replace(" ", "_"), mesh, f"full @{v}", a.seed, a.size, kind, extra)
                    row["iterations"] = misalignment(out / "run.zarr")
                rows.append(row)
                it = row.get("iterations", [])
                print(f"  {mesh:6s} {kind:5s} {v:13s} " + (
                    f"PSNR {row['psnr']:6.2f}  " + "  ".join(
                        f"t{r['iteration']}: epe {r['epe_px']:.2f} seam {r['seam_px'] or 0:.2f} "
                        f"chg {r['changed_fraction'] if r['changed_fraction'] is not None else '-'} "
                        f"E {r['energy'] or 0:.1f}" for r in it) + f"  wall {row['wall_s']:.0f} s"
                    if "psnr" in row else f"error: {row['error']}"), flush=True)
                write_results(a.name, {"size": a.size, "rows": rows, "complete": False})
    summary = {}
    for v in a.variants:
        mine = [r for r in rows if r.get("variant") == v and "psnr" in r]
        if mine:
            summary[v] = {"psnr": round(float(np.mean([r["psnr"] for r in mine])), 3),
                          "unwarped_epe_px": round(float(np.mean([r["iterations"][0]["epe_px"] for r in mine])), 3),
                          "final_epe_px": round(float(np.mean([r["iterations"][-1]["epe_px"] for r in mine])), 3),
                          "final_seam_px": round(float(np.mean([r["iterations"][-1]["seam_px"] or 0 for r in mine])), 3),
                          "unwarped_seam_px": round(float(np.mean([r["iterations"][0]["seam_px"] or 0 for r in mine])), 3),
                          "t0_seam_px": round(float(np.mean([r["iterations"][1]["seam_px"] or 0 for r in mine])), 3)}
    print("summary:", json.dumps(summary))
    write_results(a.name, {"size": a.size, "rows": rows, "summary": summary, "complete": True})


if __name__ == "__main__":
    main()
