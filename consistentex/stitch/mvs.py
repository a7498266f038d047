"""The MVS-Texturing baseline's view selection (Waechter, Moehrle, Goesele, ECCV 2014,
"Let there be color! Large-scale texturing of 3D reconstructions"), Sec. 3 of the paper.

Every face gets one view (a label) by minimizing the MRF energy (paper Eq. 1)::

    E(l) = sum_f E_data(f, l_f) + w * sum_{(f, g) adjacent} [l_f != l_g]

* Data term (Sec. 3.1): the quality of view ``i`` for face ``f`` is the integral of the
  gradient magnitude of the (grayscale) image over the face's projection ("gmi"), or its
  projected area in pixels ("area"). As in the authors' code (``postprocess_face_infos``) the
  qualities are clamped to their 99.5th percentile over all (face, view) pairs and turned into
  costs ``E_data = 1 - min(1, q / q_99.5)`` in ``[0, 1]``; a view that does not see the face, or
  that photo-consistency check rejects, is an infeasible label (infinite cost).
* Photo-consistency check (Sec. 3.1): for each face, the mean colours of its projection in
  every view that sees it (YCbCr, in ``[0, 1]``) are fitted by a multivariate Gaussian whose
  inlier set shrinks iteratively (mean and covariance of the inliers, then the views whose
  unnormalized Gaussian ``exp(-d^2 / 2)`` of the Mahalanobis distance ``d`` is at least
  ``6e-3``, i.e. ``d <= 3.2``, are the new inliers; 10 iterations; it gives up, removing nothing,
  when fewer than 4 inliers are left or the covariance is singular, and stops early, removing the
  current outliers, when every covariance entry is below ``5e-4``). The constants are those of
  ``photometric_outlier_detection`` in the authors' code ("gauss_clamping"; "gauss_damping"
  multiplies the quality by the Gaussian of a covariance 5x wider instead).
* Smoothness term: Potts, ``w = 1`` by default, the authors' relative weight (their code scales
  both the [0, 1] data cost and the Potts cost of 1 by ``MRF_MAX_ENERGYTERM``).
* Solver: alpha-expansion (Boykov, Veksler, Zabih) of the GCO library through the ``gco-wrapper``
  package, on integer-quantized costs; ICM as a reference. (The authors' code uses loopy BP.)

Faces seen by no view get label ``-1`` and are left out of the MRF (edges to them cost nothing).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..cameras import Camera
from ..errors import InputError, SolverError
from ..mesh import Mesh
from ..render import GBuffers
from ..sampling import bilinear
from .graph import face_adjacency, seam_edges
from .config import MvsConfig  # noqa: F401  (defined in the light config module)

# The largest data or pairwise term GCO accepts without risking integer overflow.
_GCO_MAX_TERM = 10_000_000


@dataclass(frozen=True, eq=False)
class FaceViewStats:
    """Per face and view: what the data term and the photo-consistency check are made of.

    Attributes
    ----------
    quality : (F, n) float64
        Gradient-magnitude integral ('gmi') or area in pixels ('area'); 0 where not seen.
    mean_color : (F, n, 3) float32 sRGB in [0, 1]
        Mean colour of the face's projection; 0 where not seen.
    seen : (F, n) bool
        The view sees the face (owns a pixel, or passes the sub-pixel centroid test).
    """

    quality: np.ndarray
    mean_color: np.ndarray
    seen: np.ndarray


@dataclass(frozen=True, eq=False)
class MvsResult:
    """Result of :func:`mvs_labels`.

    Attributes
    ----------
    labels : (F,) int32
        View index per face, ``-1`` where no (feasible) view sees the face.
    energy : float
        MRF energy of ``labels`` (data + smoothness), in cost units.
    data_cost : (F, n) float32
        The normalized data cost in [0, 1]; ``inf`` for infeasible labels.
    n_outliers_removed : int
        (face, view) pairs the photo-consistency check made infeasible.
    seconds : dict
        Wall time of each step: 'data', 'outliers', 'solve', 'total'.
    """

    labels: np.ndarray
    energy: float
    data_cost: np.ndarray
    n_outliers_removed: int
    seconds: dict


def _check_inputs(mesh: Mesh, gb: GBuffers, views: np.ndarray) -> np.ndarray:
    views = np.asarray(views)
    n, H, W = gb.face_id.shape
    if views.shape != (n, H, W, 3):
        raise InputError(f"views must have shape {(n, H, W, 3)} (n, H, W, 3) to match the G-buffers, got {views.shape}")
    if views.dtype != np.uint8:
        raise InputError(f"views must be uint8 sRGB, got dtype {views.dtype}")
    if gb.face_id.max(initial=-1) >= mesh.n_faces:
        raise InputError(f"G-buffers hold face ids up to {gb.face_id.max()} but the mesh has {mesh.n_faces} faces")
    return views


def gradient_magnitude(view: np.ndarray, mask: np.ndarray | None = None, erode: bool = True) -> np.ndarray:
    """Sobel gradient magnitude ``(H, W) float32`` of the grayscale of ``view (H, W, 3) uint8 sRGB``
    (gray in [0, 1], 3x3 Sobel). With ``mask`` and ``erode``, pixels outside the mask eroded by
    one pixel are set to 0."""
    import cv2

    gray = cv2.cvtColor(view, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    gm = np.sqrt(gx * gx + gy * gy)
    if mask is not None and erode:
        inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0).astype(bool)
        gm[~inner] = 0.0
    return gm


def _rgb_to_ycbcr(c: np.ndarray) -> np.ndarray:
    """BT.601 full-range YCbCr of ``(..., 3)`` RGB in [0, 1]."""
    M = np.array([[0.299, 0.587, 0.114], [-0.168736, -0.331264, 0.5], [0.5, -0.418688, -0.081312]])
    return c @ M.T + np.array([0.0, 0.5, 0.5])


def face_view_stats(mesh: Mesh, gbuffers: GBuffers, views: np.ndarray, mode: str = "area",
                    cameras: list[Camera] | None = None, subpixel_faces: bool = True,
                    erode_silhouette: bool = True) -> FaceViewStats:
    """Quality, mean colour and visibility of every face in every view (see :class:`FaceViewStats`).

    ``views`` is ``(n, H, W, 3) uint8 sRGB``, pixel-aligned with ``gbuffers``. Faces are seen where
    they own pixels in ``gbuffers.face_id``; with ``cameras`` and ``subpixel_faces`` also where a
    face owns no pixel but its centroid passes the depth test (see :class:`MvsConfig`).
    """
    from ..correspond import visible_in

    if mode not in ("gmi", "area"):
        raise InputError(f"data term mode must be 'gmi' or 'area', got {mode!r}")
    views = _check_inputs(mesh, gbuffers, views)
    n, H, W = gbuffers.face_id.shape
    F = mesh.n_faces
    if cameras is not None and len(cameras) != n:
        raise InputError(f"got {len(cameras)} cameras for {n} views")
    quality = np.zeros((F, n))
    color = np.zeros((F, n, 3), dtype=np.float32)
    seen = np.zeros((F, n), dtype=bool)
    use_sub = subpixel_faces and cameras is not None
    if use_sub:
        Vu = mesh.unit_vertices
        tri = Vu[mesh.faces]
        centroid = tri.mean(axis=1)
        fn = mesh.face_normals()
    for k in range(n):
        ids = gbuffers.face_id[k]
        m = ids >= 0
        fid = ids[m]
        img = views[k].astype(np.float32) / 255.0
        cnt = np.bincount(fid, minlength=F)[:F].astype(np.float64)
        has = cnt > 0
        if mode == "gmi":
            gm = gradient_magnitude(views[k], m, erode_silhouette)
            quality[:, k] = np.bincount(fid, weights=gm[m], minlength=F)[:F]
        else:
            quality[:, k] = cnt
        px = img[m]
        for c in range(3):
            color[has, k, c] = (np.bincount(fid, weights=px[:, c], minlength=F)[:F][has] / cnt[has]).astype(np.float32)
        seen[:, k] = has
        if use_sub:
            cand = np.flatnonzero(~has)
            if len(cand):
                cam = cameras[k]
                uv, vis = visible_in(centroid[cand], fn[cand], cam, gbuffers.depth[k], gbuffers.mask[k])
                sel = cand[vis]
                if len(sel):
                    x = np.clip(uv[vis, 0], 0, W - 1)
                    y = np.clip(uv[vis, 1], 0, H - 1)
                    puv, _ = cam.project(tri[sel])  # (s, 3, 2)
                    d1 = puv[:, 1] - puv[:, 0]
                    d2 = puv[:, 2] - puv[:, 0]
                    area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
                    if mode == "gmi":
                        quality[sel, k] = bilinear(gm, x, y) * area
                    else:
                        quality[sel, k] = area
                    color[sel, k] = bilinear(img, x, y).astype(np.float32)
                    seen[sel, k] = True
    return FaceViewStats(quality, color, seen)


def photometric_outliers(mean_color: np.ndarray, seen: np.ndarray, threshold: float = 6e-3,
                         min_covariance: float = 5e-4, iterations: int = 10, min_inliers: int = 4,
                         damping_factor: float | None = None, init: str = "all") -> tuple[np.ndarray, np.ndarray]:
    """MVS-Texturing's photo-consistency check, vectorized over faces (paper Sec. 3.1).

    Parameters
    ----------
    mean_color : (F, n, 3) float
        Mean colour of each face in each view (any colour space; the paper's is YCbCr in [0, 1]).
    seen : (F, n) bool
        Which views see each face.
    damping_factor : float or None
        ``None``: clamping. Else the final Gaussian is evaluated with the inverse covariance
        scaled by this (0.2 in the authors' "gauss_damping").
    init : "all" or "median"
        First inlier set: every view that sees the face (the authors' code), or the views within
        3.2 robust standard deviations of the per-channel median (see :class:`MvsConfig`); a
        face left with fewer than ``min_inliers`` that way starts from all its views.

    Notes
    -----
    With ``init="all"`` the first estimate contains the outliers themselves, and a sample's
    squared Mahalanobis distance is bounded by ``(N - 1)^2 / N``; with the authors' threshold
    (``d^2 > 10.2``) nothing is ever rejected for faces seen by fewer than 12 views, and ``k``
    tight outliers among ``N`` views need ``(N - k)(N - 1) / (k N) > 10.2``.

    Returns
    -------
    removed : (F, n) bool
        Views rejected as outliers (only where ``seen``).
    gauss : (F, n) float64
        Final unnormalized Gaussian value ``exp(-d^2/2)`` per view (1 where the face was left
        alone, 0 where removed); the damping weight.
    """
    C = np.asarray(mean_color, dtype=np.float64)
    S = np.asarray(seen, dtype=bool)
    F, n = S.shape
    removed = np.zeros((F, n), dtype=bool)
    gauss = np.ones((F, n))
    inl = S.copy()
    if init == "median":
        Cm = np.where(S[..., None], C, np.nan)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows of unseen faces
            med = np.nanmedian(Cm, axis=1)  # (F, 3)
            mad = np.nanmedian(np.abs(Cm - med[:, None]), axis=1)
        sigma = np.maximum(1.4826 * np.nan_to_num(mad), 0.02)
        z = np.abs(C - np.nan_to_num(med)[:, None]) / sigma[:, None]
        cand = S & (z.max(axis=2) <= 3.2)
        ok = cand.sum(axis=1) >= min_inliers
        inl[ok] = cand[ok]
    elif init != "all":
        raise InputError(f"outlier init must be 'all' or 'median', got {init!r}")
    active = np.ones(F, dtype=bool)
    mean = np.zeros((F, 3))
    cinv = np.zeros((F, 3, 3))

    def gauss_of(idx, mu, ci):
        d = C[idx] - mu[:, None]
        return np.exp(-0.5 * np.einsum("fni,fij,fnj->fn", d, ci, d))

    for _ in range(iterations):
        idx = np.flatnonzero(active)
        if len(idx) == 0:
            break
        w = inl[idx].astype(np.float64)
        cnt = w.sum(axis=1)
        few = cnt < min_inliers
        active[idx[few]] = False  # the authors return without touching the face
        idx, w, cnt = idx[~few], w[~few], cnt[~few]
        if len(idx) == 0:
            break
        mu = np.einsum("fn,fnc->fc", w, C[idx]) / cnt[:, None]
        d = (C[idx] - mu[:, None]) * w[..., None]
        cov = np.einsum("fni,fnj->fij", d, d) / (cnt - 1)[:, None, None]
        small = np.abs(cov).reshape(len(idx), -1).max(axis=1) < min_covariance
        s_idx = idx[small]
        removed[s_idx] = S[s_idx] & ~inl[s_idx]
        active[s_idx] = False
        idx, mu, cov = idx[~small], mu[~small], cov[~small]
        if len(idx) == 0:
            break
        # Eigen's FullPivLU.isInvertible() in the authors' code: treat near-singular as singular.
        sv = np.linalg.svd(cov, compute_uv=False)
        sing = sv[:, -1] <= sv[:, 0] * 1e-12
        active[idx[sing]] = False
        idx, mu, cov = idx[~sing], mu[~sing], cov[~sing]
        if len(idx) == 0:
            break
        ci = np.linalg.inv(cov)
        mean[idx], cinv[idx] = mu, ci
        inl[idx] = S[idx] & (gauss_of(idx, mu, ci) >= threshold)
    idx = np.flatnonzero(active)
    if len(idx):
        factor = 1.0 if damping_factor is None else float(damping_factor)
        g = np.where(S[idx], gauss_of(idx, mean[idx], cinv[idx] * factor), 0.0)
        gauss[idx] = g
        if damping_factor is None:
            removed[idx] = S[idx] & (g < threshold)
    gauss[removed] = 0.0
    return removed, gauss


def normalize_quality(quality: np.ndarray, feasible: np.ndarray, percentile: float = 0.995) -> np.ndarray:
    """Data cost ``(F, n) float32``: ``1 - min(1, q / q_p)`` where feasible, ``inf`` elsewhere;
    ``q_p`` is the ``percentile`` quantile of the feasible qualities."""
    q = np.asarray(quality, dtype=np.float64)
    cost = np.full(q.shape, np.inf, dtype=np.float32)
    if feasible.any():
        qp = float(np.quantile(q[feasible], percentile))
        if not qp > 0:
            qp = float(q[feasible].max()) or 1.0
        cost[feasible] = (1.0 - np.minimum(1.0, q[feasible] / qp)).astype(np.float32)
    return cost


def mvs_data_terms(mesh: Mesh, gbuffers: GBuffers, views: np.ndarray, mode: str = "area", *,
                   cameras: list[Camera] | None = None, infeasible: np.ndarray | None = None,
                   percentile: float = 0.995, subpixel_faces: bool = True,
                   erode_silhouette: bool = True) -> np.ndarray:
    """MVS-Texturing's normalized data cost, ``(F, n) float32`` in [0, 1], ``inf`` where the view
    does not see the face or where ``infeasible (F, n) bool`` is set.

    ``mode``: 'gmi' (gradient-magnitude integral) or 'area' (pixel count). ``views`` is
    ``(n, H, W, 3) uint8 sRGB``. Sub-pixel faces need ``cameras`` (see :class:`MvsConfig`).
    """
    st = face_view_stats(mesh, gbuffers, views, mode, cameras, subpixel_faces, erode_silhouette)
    feas = st.seen if infeasible is None else st.seen & ~np.asarray(infeasible, dtype=bool)
    return normalize_quality(st.quality, feas, percentile)


def best_view_labels(data_cost: np.ndarray) -> np.ndarray:
    """The 'best-view' baseline: per face the view of least data cost, no smoothness.

    ``data_cost (F, n)`` with ``inf`` for infeasible labels -> ``(F,) int32``, ``-1`` where no
    view is feasible. Ties go to the lowest view index.
    """
    D = np.asarray(data_cost, dtype=np.float64)
    if D.ndim != 2:
        raise InputError(f"data cost must have shape (F, n), got {D.shape}")
    if D.shape[1] == 0:
        return np.full(D.shape[0], -1, dtype=np.int32)
    lab = np.argmin(np.where(np.isfinite(D), D, np.inf), axis=1).astype(np.int32)
    lab[~np.isfinite(D).any(axis=1)] = -1
    return lab


def potts_energy(data_cost: np.ndarray, pairs: np.ndarray, labels: np.ndarray, weight: float) -> float:
    """Energy of ``labels (F,)`` (``-1`` = left out) under data cost ``(F, n)`` and Potts weight over
    adjacent face ``pairs (E, 2)``; ``inf`` when a face has an infeasible label."""
    lab = np.asarray(labels)
    on = lab >= 0
    e_data = float(np.asarray(data_cost, dtype=np.float64)[np.flatnonzero(on), lab[on]].sum())
    n_seams = int(seam_edges(pairs, lab).sum()) if len(pairs) else 0
    return e_data + weight * n_seams


def _csr_neighbors(pairs: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    order = np.argsort(a, kind="stable")
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.add.at(ptr, a + 1, 1)
    return np.cumsum(ptr), b[order]


def icm_potts(data_cost: np.ndarray, pairs: np.ndarray, weight: float, init: np.ndarray | None = None,
              sweeps: int = 50) -> np.ndarray:
    """Iterated conditional modes on a Potts MRF (a weak reference solver).

    ``data_cost (F, n)`` (``inf`` = infeasible), ``pairs (E, 2)`` adjacent faces; starts from
    ``init`` (default: :func:`best_view_labels`) and sweeps faces in index order until no face
    changes. Returns ``(F,) int32`` labels, ``-1`` where no label is feasible.
    """
    D = np.asarray(data_cost, dtype=np.float64)
    F, n = D.shape
    lab = best_view_labels(D) if init is None else np.asarray(init, dtype=np.int32).copy()
    ptr, nbr = _csr_neighbors(np.asarray(pairs, dtype=np.int64), F)
    Dl = D.tolist()
    for _ in range(sweeps):
        changed = 0
        for f in range(F):
            if lab[f] < 0:
                continue
            nl = lab[nbr[ptr[f]:ptr[f + 1]]]
            nl = nl[nl >= 0]
            cost = np.asarray(Dl[f]) + weight * (len(nl) - np.bincount(nl, minlength=n))
            best = int(np.argmin(cost))
            if cost[best] < cost[lab[f]] - 1e-12:
                lab[f] = best
                changed += 1
        if changed == 0:
            break
    return lab


def alpha_expansion_potts(data_cost: np.ndarray, pairs: np.ndarray, weight: float,
                          init: np.ndarray | None = None, max_cycles: int = -1,
                          cost_scale: int = 10_000) -> np.ndarray:
    """Alpha-expansion (GCO via ``gco-wrapper``) on a Potts MRF over faces.

    Parameters
    ----------
    data_cost : (F, n) float
        Data cost, ``inf`` for infeasible labels (never chosen: they get a cost beyond any
        possible saving). Faces with no feasible label get ``-1`` and are left out.
    pairs : (E, 2) int
        Adjacent faces.
    weight : float
        Potts weight per pair with different labels.
    init : (F,) int, optional
        Start labeling (default: :func:`best_view_labels`, which is feasible).
    max_cycles : int
        Expansion cycles over all labels; -1 until convergence.
    cost_scale : int
        Integer units per cost unit (GCO works on int32 terms).

    Returns
    -------
    (F,) int32 labels.
    """
    try:
        import gco  # noqa: F401  (gco-wrapper; patches numpy aliases it still uses)
        from gco.pygco import GCO
    except Exception as exc:  # pragma: no cover - depends on the environment
        raise SolverError(f"alpha-expansion needs the gco-wrapper package (pip install gco-wrapper): {exc}") from None
    D = np.asarray(data_cost, dtype=np.float64)
    F, n = D.shape
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    feas = np.isfinite(D)
    if np.any(D[feas] < 0):
        raise InputError("data cost must be non-negative where feasible")
    out = np.full(F, -1, dtype=np.int32)
    sites = np.flatnonzero(feas.any(axis=1))
    if len(sites) == 0:
        return out
    used = np.flatnonzero(feas[sites].any(axis=0))  # labels feasible somewhere
    Ds = D[np.ix_(sites, used)]
    fs = feas[np.ix_(sites, used)]
    remap = np.full(F, -1, dtype=np.int64)
    remap[sites] = np.arange(len(sites))
    e = remap[pairs] if len(pairs) else np.zeros((0, 2), dtype=np.int64)
    e = e[(e >= 0).all(axis=1)]
    e = np.sort(e, axis=1)
    L = len(used)
    if init is None:
        start = np.argmin(np.where(fs, Ds, np.inf), axis=1)
    else:
        lut = np.full(n, -1, dtype=np.int64)
        lut[used] = np.arange(L)
        start = lut[np.asarray(init, dtype=np.int64)[sites].clip(0, n - 1)]
        bad = (np.asarray(init)[sites] < 0) | (start < 0)
        bad |= ~fs[np.arange(len(sites)), np.maximum(start, 0)]
        start = np.where(bad, np.argmin(np.where(fs, Ds, np.inf), axis=1), start)
    if L == 1 or weight == 0:
        out[sites] = used[np.argmin(np.where(fs, Ds, np.inf), axis=1)]
        return out
    deg = np.bincount(e.ravel(), minlength=len(sites)).max(initial=0)
    fmax = float(Ds[fs].max(initial=0.0))
    span = max(fmax, 1e-12) + weight * deg
    # Scale so that the infeasible cost (the largest term) exceeds 10x any feasible change.
    scale = float(min(cost_scale, (_GCO_MAX_TERM // 10) / span))
    if scale < 1.0:
        raise SolverError(f"costs too large for GCO's integer terms: max data cost {fmax:g}, weight {weight:g}, degree {deg}")
    U = np.where(fs, np.rint(Ds * scale), _GCO_MAX_TERM).astype(np.intc)
    gc = GCO()
    gc.create_general_graph(len(sites), L, False)
    try:
        gc.set_data_cost(np.ascontiguousarray(U))
        if len(e):
            w = np.full(len(e), int(round(weight * scale)), dtype=np.intc)
            gc.set_all_neighbors(e[:, 0], e[:, 1], w)
            gc.set_smooth_cost((1 - np.eye(L)).astype(np.intc))
        for s, l0 in enumerate(start):
            gc.init_label_at_site(s, int(l0))
        gc.expansion(int(max_cycles))
        lab = gc.get_labels().astype(np.int64)
    except Exception as exc:  # gco reports C++ errors as Python exceptions
        raise SolverError(f"GCO alpha-expansion failed: {exc}") from None
    finally:
        gc.destroy_graph()
    if (lab < 0).any() or (lab >= L).any() or not fs[np.arange(len(sites)), lab].all():
        raise SolverError("GCO alpha-expansion returned an infeasible labeling")
    out[sites] = used[lab]
    return out


def mvs_labels(mesh: Mesh, gbuffers: GBuffers, views: np.ndarray, config: MvsConfig | None = None,
               cameras: list[Camera] | None = None) -> MvsResult:
    """MVS-Texturing's per-face view labels (paper Sec. 3): data terms, photo-consistency check,
    Potts MRF by alpha-expansion.

    Parameters
    ----------
    mesh : Mesh
    gbuffers : GBuffers
        G-buffers of the ``n`` views (face ids define visibility).
    views : (n, H, W, 3) uint8 sRGB
        The images to texture from, pixel-aligned with ``gbuffers``.
    config : MvsConfig
    cameras : list of n Camera, optional
        Needed for faces smaller than a pixel (``config.subpixel_faces``); without them such
        faces are seen only where they own a pixel.
    """
    cfg = config or MvsConfig()
    t0 = time.perf_counter()
    st = face_view_stats(mesh, gbuffers, views, cfg.data_term, cameras, cfg.subpixel_faces, cfg.erode_silhouette)
    t1 = time.perf_counter()
    quality = st.quality
    removed = np.zeros_like(st.seen)
    if cfg.outlier_removal != "none":
        col = st.mean_color.astype(np.float64)
        if cfg.outlier_color_space == "ycbcr":
            col = _rgb_to_ycbcr(col)
        damp = 0.2 if cfg.outlier_removal == "gauss_damping" else None
        removed, gauss = photometric_outliers(col, st.seen, cfg.outlier_threshold, cfg.outlier_min_covariance,
                                              cfg.outlier_iterations, cfg.outlier_min_inliers, damp,
                                              cfg.outlier_init)
        # Never leave a face without any view: then the check is void for that face.
        void = st.seen.any(axis=1) & ~(st.seen & ~removed).any(axis=1)
        removed[void] = False
        gauss[void] = 1.0
        if damp is not None:
            quality = quality * gauss
    t2 = time.perf_counter()
    feas = st.seen & ~removed
    cost = normalize_quality(quality, feas, cfg.quality_percentile)
    pairs = face_adjacency(mesh.faces)
    init = best_view_labels(cost)
    if cfg.solver == "alpha_expansion":
        labels = alpha_expansion_potts(cost, pairs, cfg.smoothness, init, cfg.max_iterations, cfg.cost_scale)
    else:
        labels = icm_potts(cost, pairs, cfg.smoothness, init, cfg.max_iterations if cfg.max_iterations > 0 else 50)
    t3 = time.perf_counter()
    energy = potts_energy(cost, pairs, labels, cfg.smoothness)
    return MvsResult(labels.astype(np.int32), energy, cost, int(removed.sum()),
                     {"data": t1 - t0, "outliers": t2 - t1, "solve": t3 - t2, "total": t3 - t0})
