"""Stage IV: per-face view labels by an MRF solved with TRW-S (paper Sec. 3.4, Eq. Labeling),
and the focused overlaps O_ij it hands to the next alternation.

Every face f gets a label z_f among the k (adjusted, warped) selected views by minimizing::

    E(z) = sum_f phi_f(z_f) + mu * sum_{(f, f') adjacent} w_ff' phi_ff'(z_f, z_f')

* ``phi_f`` (the paper's "variant of Eq. GMM:Model", details in its supplement, which we do not
  have): the face's mean colour in every view that sees it is clustered by the same mean shift as
  Stage II's vertex colour model (:func:`consistentex.select.scores.vertex_color_modes`, run on
  faces instead of vertices); with ``(c_f, sigma_f)`` the largest cluster's centre and spread,
  label ``k`` costs ``w_c * (1 - exp(-|c(f, I_k) - c_f|^2 / (2 sigma_f^2)))``: one minus the
  Gaussian of Eq. GMM:Model relative to its peak, in [0, 1), ~0 for a view that agrees with the
  majority. Plus ``w_q * (1 - min(1, a_fk / a_99.5))`` with ``a_fk`` the face's projected area
  in view k times the cosine of the viewing angle (resolution and obliqueness: MVS-Texturing's
  'area' term, normalized the same way), so that among consistent views the sharpest wins. A view
  that does not see the face, or sees it at a cosine below ``min_cos``, is infeasible for it.
* ``phi_ff'(a, b)`` = 0 for ``a == b``; otherwise ``seam_cost`` + the mean L1 colour difference
  (per channel, sRGB [0, 1]) of views a and b at ``edge_samples`` points along the shared edge, where
  both views see it (the seam the label change would show); where they do not, the difference of
  the two faces' mean colours in a and b. ``w_ff'`` is the shared edge's length over the mean edge
  length, so a seam costs in proportion to how long it is.
* Solver: TRW-S (:func:`consistentex.stitch.trws.trws`), energy and lower bound per iteration.

Weights were chosen on the project's own synthetic fixtures only (see ``StitchConfig``).

Focused overlaps (Sec. 3.4, last paragraph): for a pair of views (a, b), the cut is the set of
faces labelled a that touch a face labelled b, and vice versa; rendered in view a (its face ids)
and dilated by ``l = 20`` pixels it is O_ab, in view b O_ba. Pairs without a cut get empty masks:
the next alternation aligns only where seams are.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..cameras import Camera
from ..correspond import visible_in
from ..errors import InputError
from ..mesh import Mesh
from ..render import GBuffers
from ..sampling import bilinear
from .graph import face_adjacency
from .mvs import face_view_stats, normalize_quality
from .config import StitchConfig  # noqa: F401  (defined in the light config module)


@dataclass(frozen=True, eq=False)
class StitchResult:
    """Result of :func:`stitch_labels`.

    Attributes
    ----------
    labels : (F,) int32 index into the k views, -1 where no view may texture the face.
    energy, lower_bound : float, of TRW-S (E of Eq. Labeling, and its dual bound).
    energies, lower_bounds : per TRW-S iteration.
    iterations : int; converged : bool
    data_cost : (F, k) float64, inf = infeasible.
    seconds : dict of wall times ('data', 'pairwise', 'solve', 'total').
    """

    labels: np.ndarray
    energy: float
    lower_bound: float
    energies: list
    lower_bounds: list
    iterations: int
    converged: bool
    data_cost: np.ndarray
    seconds: dict = field(default_factory=dict)


def _check(mesh: Mesh, gb: GBuffers, cameras, images) -> np.ndarray:
    images = np.asarray(images)
    n, H, W = gb.face_id.shape
    if images.dtype != np.uint8 or images.shape != (n, H, W, 3):
        raise InputError(f"images must be ({n}, {H}, {W}, 3) uint8 sRGB, one per G-buffer view; got {images.shape} {images.dtype}")
    if len(cameras) != n:
        raise InputError(f"need one camera per view: {n} G-buffer views, {len(cameras)} cameras")
    if n < 1:
        raise InputError("stitching needs at least one view")
    return images


def view_sharpness(mesh: Mesh, gb: GBuffers, cameras: list[Camera], images: np.ndarray, n_points: int = 20000,
                   scale_px: float = 2.0, seed: int = 0) -> np.ndarray:
    """Relative sharpness of every view, ``rho (k,)`` in (0, 1]: 1 for the sharpest views.

    Pairs of surface points ``scale_px`` pixels apart (``n_points`` points drawn by area, each
    with a partner offset along the surface; the distance is ``scale_px`` times the median
    footprint of a pixel over the views that see the point) are sampled in every view that sees
    both. A view's contrast energy is the summed squared colour difference of its pairs (squared:
    the plain sum of differences across an edge is the same however blurred the edge is). For two
    views, the log ratio of their energies over the pairs both see is ``a_i - a_j``; the ``a`` of
    all views follow by weighted least squares (weights: the square root of the shared pairs),
    and ``rho = exp(min(0, a - a_90) / 2)``, an amplitude ratio against the 90th percentile of
    ``a``. A blurred view, or one that sees the surface at a lower
    resolution than the others, has less contrast at this scale; views that do not overlap any
    other on textured pairs get 1. Same inputs give the same result (``seed``).
    """
    images = _check(mesh, gb, cameras, images)
    k = len(cameras)
    rho = np.ones(k)
    if k < 2 or mesh.n_faces == 0:
        return rho
    rng = np.random.default_rng(seed)
    V = mesh.unit_vertices
    tri = V[mesh.faces]
    area = mesh.face_areas()
    if area.sum() <= 0:
        return rho
    f = rng.choice(mesh.n_faces, size=int(n_points), p=area / area.sum())
    b = rng.random((len(f), 2))
    b = np.where(b.sum(1, keepdims=True) > 1, 1 - b, b)
    p = tri[f, 0] + b[:, :1] * (tri[f, 1] - tri[f, 0]) + b[:, 1:] * (tri[f, 2] - tri[f, 0])
    nrm = mesh.face_normals()[f]
    e = tri[f, 1] - tri[f, 0]
    e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-30)
    t = np.where((np.arange(len(f)) % 2 == 0)[:, None], e, np.cross(nrm, e))  # two directions in the plane
    H, W = gb.mask.shape[1:]
    foot = np.full((k, len(f)), np.nan)
    seen_in = []  # (uv, visible) of the points p in every view, for the contrast below
    for v, cam in enumerate(cameras):
        uv0, ok = visible_in(p, nrm, cam, gb.depth[v], gb.mask[v])
        seen_in.append((uv0, ok))
        foot[v, ok] = cam.project(p[ok])[1] / float(cam.K[0, 0])  # depth / focal: world size of a pixel
    seen = np.isfinite(foot).any(0)
    delta = scale_px * np.nanmedian(np.where(seen[None], foot, 1.0), axis=0)
    q = p + delta[:, None] * t
    diff = np.zeros((k, len(f)))
    both = np.zeros((k, len(f)), dtype=bool)
    for v, cam in enumerate(cameras):
        uv0, ok0 = seen_in[v]
        uv1, ok1 = visible_in(q, nrm, cam, gb.depth[v], gb.mask[v])
        ok = ok0 & ok1 & seen
        if not ok.any():
            continue
        img = images[v].astype(np.float32) / 255.0
        c0 = bilinear(img, np.clip(uv0[ok, 0], 0, W - 1), np.clip(uv0[ok, 1], 0, H - 1))
        c1 = bilinear(img, np.clip(uv1[ok, 0], 0, W - 1), np.clip(uv1[ok, 1], 0, H - 1))
        diff[v, ok] = ((c0 - c1) ** 2).mean(-1)  # squared: the L1 sum across an edge does not change with blur
        both[v] = ok
    rows, rhs, wts = [], [], []
    for i in range(k):
        for j in range(i + 1, k):
            c = both[i] & both[j]
            n = int(c.sum())
            si, sj = float(diff[i, c].sum()), float(diff[j, c].sum())
            if n < 50 or min(si, sj) <= 1e-6 * n:  # too few shared pairs, or flat colour there
                continue
            row = np.zeros(k)
            row[i], row[j] = 1.0, -1.0
            rows.append(row)
            rhs.append(np.log(si / sj))
            wts.append(np.sqrt(n))
    if not rows:
        return rho
    A = np.asarray(rows) * np.asarray(wts)[:, None]
    y = np.asarray(rhs) * np.asarray(wts)
    linked = np.abs(np.asarray(rows)).sum(0) > 0
    A = np.vstack([A, 1e-6 * np.eye(k)])  # gauge: views without pairs stay at 0
    a = np.linalg.lstsq(A, np.concatenate([y, np.zeros(k)]), rcond=None)[0]
    ref = np.quantile(a[linked], 0.9)
    rho[linked] = np.exp(0.5 * np.minimum(0.0, a[linked] - ref))  # a is a log energy: rho an amplitude ratio
    return rho


def face_data_costs(mesh: Mesh, gb: GBuffers, cameras: list[Camera], images: np.ndarray,
                    config: StitchConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """phi_f of every face and view (module doc): ``(cost (F, k) float64 with inf where
    infeasible, mean_color (F, k, 3) float32 sRGB [0, 1])``."""
    from ..select.scores import vertex_color_modes

    cfg = config or StitchConfig()
    images = _check(mesh, gb, cameras, images)
    st = face_view_stats(mesh, gb, images, mode="area", cameras=cameras)
    F = mesh.n_faces
    centroid = mesh.unit_vertices[mesh.faces].mean(axis=1)
    fn = mesh.face_normals()
    cos = np.zeros((F, len(cameras)))
    for k, cam in enumerate(cameras):
        d = cam.center[None] - centroid
        cos[:, k] = np.einsum("ij,ij->i", fn, d) / np.maximum(np.linalg.norm(d, axis=1), 1e-30)
    feasible = st.seen & (cos >= cfg.min_cos)
    # Faces every view sees only obliquely keep their best-facing views rather than none.
    lost = st.seen.any(1) & ~feasible.any(1)
    if lost.any():
        best = np.where(st.seen[lost], cos[lost], -np.inf).argmax(1)
        feasible[np.flatnonzero(lost), best] = True
    # Stage II's mean shift, on faces: colors (views, faces, 3)
    modes = vertex_color_modes(np.transpose(st.mean_color, (1, 0, 2)), feasible.T, cfg.bandwidth,
                               sigma_min=cfg.sigma_min)
    c = np.nan_to_num(modes.centers)[:, None, :]
    s2 = np.nan_to_num(modes.sigma, nan=1.0)[:, None] ** 2
    d2 = ((st.mean_color.astype(np.float64) - c) ** 2).sum(-1)
    consistency = 1.0 - np.exp(-d2 / (2.0 * s2))
    area = st.quality * np.clip(cos, 0.0, None)
    quality = np.where(feasible, normalize_quality(area, feasible), 0.0)
    cost = cfg.consistency_weight * consistency + cfg.quality_weight * quality
    if cfg.sharpness_weight > 0:
        rho = view_sharpness(mesh, gb, cameras, images, scale_px=cfg.sharpness_scale_px)
        cost = cost + cfg.sharpness_weight * (1.0 - rho)[None, :]
    return np.where(feasible, cost, np.inf), st.mean_color


def seam_costs(mesh: Mesh, gb: GBuffers, cameras: list[Camera], images: np.ndarray, pairs: np.ndarray,
               edges: np.ndarray, mean_color: np.ndarray, config: StitchConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """phi_ff' and w_ff' of every adjacent face pair (module doc).

    Parameters
    ----------
    pairs, edges : (E, 2) from :func:`face_adjacency` (``return_edges=True``).
    mean_color : (F, k, 3) from :func:`face_data_costs`.

    Returns
    -------
    phi : (E, k, k) float64, 0 on the diagonal; weight : (E,) float64.
    """
    cfg = config or StitchConfig()
    k = len(cameras)
    E = len(pairs)
    H, W = gb.mask.shape[1:]
    V = mesh.unit_vertices
    S = int(cfg.edge_samples)
    ts = (np.arange(S) + 1.0) / (S + 1.0)
    a, b = V[edges[:, 0]], V[edges[:, 1]]
    pts = (a[:, None, :] * (1 - ts)[None, :, None] + b[:, None, :] * ts[None, :, None]).reshape(-1, 3)
    fn = mesh.face_normals()
    nrm = fn[pairs[:, 0]] + fn[pairs[:, 1]]
    nrm = np.repeat(nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30), S, axis=0)
    col = np.zeros((k, E * S, 3), dtype=np.float32)
    vis = np.zeros((k, E * S), dtype=bool)
    for v, cam in enumerate(cameras):
        uv, ok = visible_in(pts, nrm, cam, gb.depth[v], gb.mask[v])
        vis[v] = ok
        if ok.any():
            img = images[v].astype(np.float32) / 255.0
            col[v, ok] = bilinear(img, np.clip(uv[ok, 0], 0, W - 1), np.clip(uv[ok, 1], 0, H - 1))
    col = col.reshape(k, E, S, 3)
    vis = vis.reshape(k, E, S)
    mc = mean_color.astype(np.float64)
    phi = np.zeros((E, k, k))
    for p in range(k):
        for q in range(p + 1, k):
            both = vis[p] & vis[q]  # (E, S)
            nb = both.sum(1)
            diff = (np.abs(col[p] - col[q]).mean(-1) * both).sum(1) / np.maximum(nb, 1)
            # no shared sample: how differently the two views colour the two faces
            fb = 0.5 * (np.abs(mc[pairs[:, 0], p] - mc[pairs[:, 0], q]).mean(-1)
                        + np.abs(mc[pairs[:, 1], p] - mc[pairs[:, 1], q]).mean(-1))
            val = cfg.seam_cost + np.where(nb > 0, diff, fb)
            phi[:, p, q] = val
            phi[:, q, p] = val
    length = np.linalg.norm(a - b, axis=1)
    weight = length / max(float(length.mean()), 1e-30) if E else length
    return phi, weight


def stitch_labels(mesh: Mesh, gb: GBuffers, cameras: list[Camera], images: np.ndarray,
                  config: StitchConfig | None = None, init: np.ndarray | None = None) -> StitchResult:
    """Stage IV: per-face labels of ``k`` views by TRW-S on Eq. Labeling (module doc).

    Parameters
    ----------
    mesh : the mesh; gb : G-buffers of the k views; cameras : their k cameras.
    images : (k, H, W, 3) uint8 sRGB, the adjusted and warped views (pixel-aligned with ``gb``).
    config : StitchConfig or None (defaults).
    init : (F,) int or None, a start labeling (e.g. the previous alternation's).

    Returns
    -------
    StitchResult (labels index the k views; -1 where no view may texture the face)
    """
    from .trws import trws

    cfg = config or StitchConfig()
    t0 = time.perf_counter()
    images = _check(mesh, gb, cameras, images)
    cost, mean_color = face_data_costs(mesh, gb, cameras, images, cfg)
    t1 = time.perf_counter()
    pairs, edges = face_adjacency(mesh.faces, return_edges=True)
    phi, weight = seam_costs(mesh, gb, cameras, images, pairs, edges, mean_color, cfg)
    t2 = time.perf_counter()
    res = trws(cost, pairs, phi, edge_weight=cfg.smoothness * weight, max_iterations=cfg.max_iterations,
               tol=cfg.tol, init=init)
    t3 = time.perf_counter()
    return StitchResult(np.asarray(res.labels, dtype=np.int32), float(res.energy), float(res.lower_bound),
                        [float(e) for e in res.energies], [float(b) for b in res.lower_bounds],
                        int(res.iterations), bool(res.converged), cost,
                        {"data": round(t1 - t0, 4), "pairwise": round(t2 - t1, 4), "solve": round(t3 - t2, 4),
                         "total": round(t3 - t0, 4)})


def cut_faces(pairs: np.ndarray, labels: np.ndarray, a: int, b: int) -> np.ndarray:
    """(F,) bool: faces on the cut between labels a and b (labelled a or b, adjacent to the other)."""
    la, lb = labels[pairs[:, 0]], labels[pairs[:, 1]]
    hit = ((la == a) & (lb == b)) | ((la == b) & (lb == a))
    out = np.zeros(len(labels), dtype=bool)
    out[pairs[hit].ravel()] = True
    return out


def focus_masks(gb: GBuffers, faces: np.ndarray, labels: np.ndarray, view_pairs, dilation_px: int = 20
                ) -> tuple[np.ndarray, np.ndarray]:
    """The focused overlaps of the next alternation (Sec. 3.4): the cut between views a and b,
    rendered in each of them and dilated by ``dilation_px``.

    Parameters
    ----------
    gb : G-buffers of the k labelled views; faces : (F, 3) mesh faces; labels : (F,) int, indices
    into the k views (-1 = none); view_pairs : (P, 2) int pairs (a, b) of those views.

    Returns
    -------
    focus_a : (P, H, W) bool, O_ab in view a; focus_b : (P, H, W) bool, O_ba in view b.
    """
    labels = np.asarray(labels)
    view_pairs = np.asarray(view_pairs, dtype=np.int64).reshape(-1, 2)
    n, H, W = gb.face_id.shape
    if labels.shape != (len(faces),):
        raise InputError(f"labels must have one entry per face ({len(faces)}), got shape {labels.shape}")
    if view_pairs.size and (view_pairs.min() < 0 or view_pairs.max() >= n):
        raise InputError(f"view pairs must index the {n} views, got {view_pairs.tolist()}")
    adj = face_adjacency(faces)
    d = int(dilation_px)
    # a Euclidean disk of radius d (pixels within distance d of the cut)
    kernel = (np.hypot(*np.mgrid[-d:d + 1, -d:d + 1]) <= d).astype(np.uint8) if d > 0 else None
    fa = np.zeros((len(view_pairs), H, W), dtype=bool)
    fb = np.zeros_like(fa)
    for p, (a, b) in enumerate(view_pairs):
        cut = cut_faces(adj, labels, int(a), int(b))
        if not cut.any():
            continue
        for out, v in ((fa, a), (fb, b)):
            ids = gb.face_id[v]
            m = (ids >= 0) & cut[np.clip(ids, 0, None)]
            if kernel is not None:
                m = cv2.dilate(m.astype(np.uint8), kernel) > 0
            out[p] = m
    return fa, fb
