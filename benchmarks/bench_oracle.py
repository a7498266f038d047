"""How much of the synthetic illumination any consistency-only method can remove: a bound.

The colour adjustment (Stage III a) can only make the views agree with one another. With each
view lit by its own smooth gain and offset field (``perturb.illumination_*``), agreement leaves
the *common* part of the fields undetermined: every point keeps some mix of the gains of the
views that see it, and under the fidelity term's gauge (the smallest correction per view) that
mix is their mean. So even a perfect colour adjustment, followed by perfect alignment and
stitching, shows each surface point with

    oracle(P) = clip( gbar(P) * truth(P) + obar(P) ),  gbar(P) = mean_i g_i(pi_i(P)),  obar likewise,

the means taken over the views i that see P (depth test) at their projections pi_i(P). This
benchmark computes that image on the held-out cameras of finished runs and scores it against
the truth (the same renders, masks and PSNR as ``metrics.json``), for the run's selected views and
for all its candidates. With ``--clean RUN`` it also applies the common field to a clean-view
run's held-out renders (``clip(gbar * result + obar)``): the figure to expect from that
pipeline if only the common illumination were left, i.e. the best a consistency method can
reach here, to compare with the perturbed run's own PSNR.

    python benchmarks/bench_oracle.py RUN_DIR [RUN_DIR ...] [--clean CLEAN_RUN_DIR] [--name oracle]

RUN_DIR: a finished ``consistentex texture --synthetic`` run (its ``run.zarr`` and
``metrics.json``) with illumination fields on. The mean is taken with equal weights (what the
fidelity gauge gives when every view's correction costs the same); ``cos2`` rows weight each
view by cos^2 of its viewing angle, as the bake's blend does. Not a strict bound (a selection can
be lucky and keep views whose fields cancel), an expectation over the fields. Writes
``benchmarks/results/<name>.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402

from consistentex.correspond import visible_in  # noqa: E402
from consistentex.metrics import held_out_cameras, masked_psnr  # noqa: E402
from consistentex.perturb import drift_fields, illumination_fields  # noqa: E402
from consistentex.render import render_gbuffers, surface_points  # noqa: E402
from consistentex.tasks.context import RunContext  # noqa: E402


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(H, W, C) image at float pixel positions (N, 2), edge-clamped."""
    H, W = img.shape[:2]
    x = np.clip(uv[:, 0], 0, W - 1)
    y = np.clip(uv[:, 1], 0, H - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), W - 2)
    y0 = np.minimum(np.floor(y).astype(np.int64), H - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
            + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])


def _tangent_jacobian(cam, P: np.ndarray, t1: np.ndarray, t2: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """(N, 2, 2) Jacobian of ``cam``'s projection on the tangent planes spanned by (t1, t2) at P."""
    u0, _ = cam.project(P)
    u1, _ = cam.project(P + eps * t1)
    u2, _ = cam.project(P + eps * t2)
    return np.stack([(u1 - u0) / eps, (u2 - u0) / eps], axis=-1)


def _tangent_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


def consensus_at(pts: np.ndarray, nrm: np.ndarray, cams, depth, masks, gain, offset, drift, subset,
                 weighting: str = "equal") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The common part of the views' fields at unit-frame points ``pts (N, 3)`` (normals ``nrm``).

    Returns ``gbar, obar (N, 3)``: the (weighted) mean gain and offset of the views of ``subset``
    that see each point (1 and 0 where none does); ``delta (N, 3)``: the tangent displacement that
    fits the views' drifts best in their own pixels, ``argmin sum_i w_i |J_i delta - d_i(pi_i P)|^2``
    with ``J_i`` the projection's Jacobian on the tangent plane (the joint warp makes the views agree
    with the smallest displacement in each view's pixels; grazing views, whose pixels span much
    surface, pull little); ``seen (N,)``: some view of ``subset`` sees the point.
    """
    acc_g, acc_o = np.zeros((len(pts), 3)), np.zeros((len(pts), 3))
    t1, t2 = _tangent_basis(nrm)
    A, rhs, wsum = np.zeros((len(pts), 2, 2)), np.zeros((len(pts), 2)), np.zeros(len(pts))
    for v in subset:
        uv, vis = visible_in(pts, None, cams[v], depth[v], masks[v])
        if not vis.any():
            continue
        P, uvv = pts[vis], uv[vis]
        if weighting == "cos2":
            to_cam = cams[v].center[None] - P
            w = (np.abs(np.einsum("ij,ij->i", nrm[vis], to_cam)) / np.linalg.norm(to_cam, axis=1)) ** 2
        else:
            w = np.ones(len(P))
        acc_g[vis] += w[:, None] * _bilinear(gain[v], uvv)
        acc_o[vis] += w[:, None] * _bilinear(offset[v], uvv)
        # view v shows at pixel u the clean content of u + drift(u) (perturb.apply_drift)
        J = _tangent_jacobian(cams[v], P, t1[vis], t2[vis])
        A[vis] += w[:, None, None] * np.einsum("nki,nkj->nij", J, J)
        rhs[vis] += w[:, None] * np.einsum("nki,nk->ni", J, _bilinear(drift[v], uvv))
        wsum[vis] += w
    seen = wsum > 0
    g, o, delta = np.ones((len(pts), 3)), np.zeros((len(pts), 3)), np.zeros((len(pts), 3))
    g[seen] = acc_g[seen] / wsum[seen, None]
    o[seen] = acc_o[seen] / wsum[seen, None]
    if seen.any():
        A_s = A[seen] + 1e-9 * np.eye(2)[None] * np.trace(A[seen], axis1=1, axis2=2)[:, None, None]
        d2 = np.linalg.solve(A_s, rhs[seen][..., None])[..., 0]
        delta[seen] = d2[:, :1] * t1[seen] + d2[:, 1:] * t2[seen]
    return g, o, delta, seen


def common_fields(run: Path, views: dict[str, list[int]], weighting: str = "equal") -> dict:
    """The held-out renders of ``run`` and, per view subset, the common part of the views' fields
    at their pixels (:func:`consensus_at`), the drift's as a shift in the held-out image."""
    ctx = RunContext.load(run / "run.zarr")
    cfg, s = ctx.config, ctx.store
    cams = ctx.cameras()
    masks = s.read("views", "masks")
    depth = s.read("render", "depth")
    perturb = cfg.perturb.model_copy(update={"seed": cfg.perturb.seed + cfg.seed})  # as the views stage
    gain, offset, _ = illumination_fields(masks, perturb)
    drift, _ = drift_fields(masks, perturb)
    eval_cams = held_out_cameras(cfg.eval.held_out_views, cams[0].width, cams[0].height, seed=cfg.seed,
                                 fov_deg=cfg.rig.fov_deg, margin=cfg.rig.margin, up=cfg.rig.up)
    gb = render_gbuffers(ctx.mesh, eval_cams, albedo=None)
    truth, mask = s.read("metrics", "truth"), s.read("metrics", "mask")
    normals = ctx.mesh.face_normals()
    out = {"truth": truth, "mask": mask, "fields": {}}
    for name, subset in views.items():
        gbar = np.ones(truth.shape, np.float32)
        obar = np.zeros(truth.shape, np.float32)
        shift = np.zeros(truth.shape[:3] + (2,), np.float32)
        for k, cam in enumerate(eval_cams):
            m = gb.mask[k]
            pts = surface_points(ctx.mesh, gb.face_id[k], gb.bary[k])[m]
            g, o, delta, seen = consensus_at(pts, normals[gb.face_id[k][m]], cams, depth, masks, gain, offset, drift,
                                             subset, weighting)
            q = np.zeros((len(pts), 2))
            if seen.any():
                q0, _ = cam.project(pts[seen])
                q1, _ = cam.project(pts[seen] + delta[seen])
                q[seen] = q1 - q0
            gbar[k][m], obar[k][m], shift[k][m] = g, o, q
        out["fields"][name] = (gbar, obar, shift)
    return out


def _shifted(img: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Each image sampled at ``x + shift(x)`` (bilinear, replicated borders)."""
    import cv2

    H, W = img.shape[1:3]
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    return np.stack([cv2.remap(img[k], xs + shift[k, ..., 0], ys + shift[k, ..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE) for k in range(len(img))])


def _apply(img: np.ndarray, g: np.ndarray, o: np.ndarray) -> np.ndarray:
    return np.clip(np.round((g * (img / 255.0) + o) * 255.0), 0, 255).astype(np.uint8)


def bounds(img: np.ndarray, fields: tuple, truth: np.ndarray, mask: np.ndarray) -> dict:
    """PSNR of ``img`` with the common illumination, the common drift, and both, against the truth."""
    g, o, shift = fields
    return {"illum": round(masked_psnr(_apply(img, g, o), truth, mask), 2),
            "drift": round(masked_psnr(_shifted(img, shift), truth, mask), 2),
            "both": round(masked_psnr(_apply(_shifted(img, shift), g, o), truth, mask), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="finished synthetic runs (perturbed views)")
    ap.add_argument("--clean", type=Path, default=None,
                    help="a run of the same mesh, rig and seed on clean views: its renders get the common fields")
    ap.add_argument("--weights", choices=["equal", "cos2"], default="equal")
    ap.add_argument("--name", default="oracle")
    a = ap.parse_args()
    clean = None
    if a.clean is not None:
        ctx = RunContext.load(a.clean / "run.zarr")
        clean = ctx.store.read("metrics", "result"), json.loads((a.clean / "metrics.json").read_text())["psnr"]
    rows = []
    for run in a.runs:
        m = json.loads((run / "metrics.json").read_text())
        ctx = RunContext.load(run / "run.zarr")
        n = len(ctx.cameras())
        p = ctx.config.perturb
        views = {"selected": [int(v) for v in m["selected_views"]], "candidates": list(range(n))}
        f = common_fields(run, views, a.weights)
        row = {"run": str(run), "psnr": round(m["psnr"], 2), "selected": len(views["selected"]), "candidates": n,
               "weights": a.weights, "drift_px": p.drift_px, "illumination_severity": p.illumination_severity,
               "content_severity": p.content_severity}
        if clean is not None:
            row["clean_psnr"] = round(clean[1], 2)
        for name, fields in f["fields"].items():
            row[f"truth_with_common_{name}"] = bounds(f["truth"], fields, f["truth"], f["mask"])
            if clean is not None:
                row[f"clean_with_common_{name}"] = bounds(clean[0], fields, f["truth"], f["mask"])
        rows.append(row)
        print(json.dumps(row), flush=True)
    write_results(a.name, {"rows": rows})


if __name__ == "__main__":
    main()
