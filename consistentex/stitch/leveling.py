"""MVS-Texturing's global seam leveling (Waechter, Moehrle, Goesele, ECCV 2014, Sec. 4.1).

Every vertex gets one additive colour offset per label (view) of the faces around it, so a
vertex on a seam between labels has one offset for each side. The offsets ``g`` minimize, per
colour channel::

    sum_{seam vertex v, labels a < b meeting at v} (f_va + g_va - (f_vb + g_vb))^2
      + lambda^2 * sum_{mesh edge (i, j), label l at both} (g_il - g_jl)^2  +  eps * |g|^2

where ``f_vl`` is the colour of vertex ``v`` in view ``l``. As in the authors' code
(``global_seam_leveling.cpp``) ``f_va`` and ``f_vb`` are averages along the seam edges at ``v``
between exactly labels ``a`` and ``b``: each edge is sampled in the view at two samples per pixel
of its projected length (at least two), weighted ``1 - t`` from the vertex (t = 0) to the edge's
other end (t = 1), and the edges' averages are weighted by their 3D length. Their constants:
``lambda = 0.1`` (the Tikhonov matrix's entries, so the regularizer's weight is ``lambda^2 = 0.01``;
the paper's text writes ``1/lambda``), ``eps = 1e-4``, and the mean of all offsets is subtracted
afterwards (the system is under-constrained; the smallest adjustment is wanted). They solve with
conjugate gradients; here a sparse LU (``scipy.sparse.linalg.splu``) solves the same normal
equations exactly, once for the three channels.

Colours are sRGB in ``[0, 1]`` (the authors' code levels the 8-bit image colours directly).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..cameras import Camera
from ..errors import InputError, SolverError
from ..mesh import Mesh
from ..render import GBuffers
from ..sampling import bilinear
from .graph import face_adjacency


class LevelingConfig(BaseModel):
    """Global seam leveling. Defaults are the authors' values."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    regularization: float = Field(
        0.1, gt=0.0, le=100.0, description="lambda: coefficient of the smoothness rows (g_i - g_j) of same-label neighbours; their weight in the energy is lambda^2.")
    ridge: float = Field(1e-4, ge=0.0, description="eps * |g|^2 added to make the system definite (pulls offsets far from any seam toward 0).")
    samples_per_pixel: float = Field(2.0, gt=0.0, le=16.0, description="Samples along a seam edge per pixel of its projected length (at least 2 per edge).")
    visibility_test: bool = Field(
        True, description="Drop edge samples that fail the depth test in the view they are read from (the authors sample without a test).")
    subtract_mean: bool = Field(True, description="Subtract the mean offset per channel after solving, as the authors do.")


@dataclass(frozen=True, eq=False)
class LevelingResult:
    """Result of :func:`seam_leveling`.

    Attributes
    ----------
    corner_offsets : (F, 3, 3) float32 sRGB in [0, 1] units
        Additive colour offset at each corner of each face (its vertex's offset for the face's
        label); 0 for faces with label -1. Interpolate with barycentrics across the face and add
        to the colour sampled from the face's view (then clip to [0, 1]).
    offsets : (K, 3) float32
        One offset per vertex-label copy.
    copy_vertex, copy_label : (K,) int64
        The vertex and label of each copy.
    seam_jump_before, seam_jump_after : float
        Mean over seam constraints (vertex, label pair) of the mean absolute colour difference
        ``|f_va + g_va - f_vb - g_vb|`` over channels, without and with the offsets.
    n_seam_constraints : int
    seconds : float
    """

    corner_offsets: np.ndarray
    offsets: np.ndarray
    copy_vertex: np.ndarray
    copy_label: np.ndarray
    seam_jump_before: float
    seam_jump_after: float
    n_seam_constraints: int
    seconds: float


def _mesh_edges(faces: np.ndarray) -> np.ndarray:
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0)


def _sample_seam_edges(mesh: Mesh, cam: Camera, view: np.ndarray, gb: GBuffers | None, k: int,
                       v0: np.ndarray, v1: np.ndarray, cfg: LevelingConfig) -> tuple[np.ndarray, np.ndarray]:
    """Linearly weighted mean colour ``(m, 3)`` along edges from vertex ``v0`` to ``v1`` in one view,
    and ``(m,) bool`` whether any sample was usable."""
    from ..correspond import visible_in

    V = mesh.unit_vertices
    H, W = view.shape[:2]
    p0, p1 = V[v0], V[v1]
    uv0, _ = cam.project(p0)
    uv1, _ = cam.project(p1)
    len_px = np.linalg.norm(uv1 - uv0, axis=1)
    len_px = np.where(np.isfinite(len_px), len_px, 1.0)
    ns = np.maximum((np.maximum(len_px, 1.0) * cfg.samples_per_pixel).astype(np.int64), 2)
    row = np.repeat(np.arange(len(v0)), ns)
    start = np.cumsum(ns) - ns
    s = np.arange(len(row)) - start[row]
    t = s / (ns[row] - 1)
    X = p0[row] + t[:, None] * (p1[row] - p0[row])
    if cfg.visibility_test and gb is not None:
        uv, ok = visible_in(X, None, cam, gb.depth[k], gb.mask[k])
    else:
        uv, z = cam.project(X)
        ok = (z > 0) & np.isfinite(uv).all(axis=1)
    x = np.clip(np.nan_to_num(uv[:, 0]), 0, W - 1)
    y = np.clip(np.nan_to_num(uv[:, 1]), 0, H - 1)
    col = bilinear(view.astype(np.float32) / 255.0, x, y).astype(np.float64)
    w = (1.0 - t) * ok
    wsum = np.bincount(row, weights=w, minlength=len(v0))
    out = np.zeros((len(v0), 3))
    for c in range(3):
        out[:, c] = np.bincount(row, weights=w * col[:, c], minlength=len(v0))
    good = wsum > 1e-12
    out[good] /= wsum[good, None]
    return out, good


def seam_leveling(mesh: Mesh, labels: np.ndarray, cameras: list[Camera], views: np.ndarray,
                  gbuffers: GBuffers | None = None, config: LevelingConfig | None = None) -> LevelingResult:
    """Global seam leveling of a per-face labeling (see the module docstring).

    Parameters
    ----------
    mesh : Mesh
    labels : (F,) int
        View index per face, ``-1`` = no view (left out; gets zero offsets).
    cameras : list of n Camera
        The views' cameras (unit frame), the ones ``labels`` index.
    views : (n, H, W, 3) uint8 sRGB
    gbuffers : GBuffers, optional
        Depth maps for the samples' visibility test (``config.visibility_test``).
    config : LevelingConfig

    Returns
    -------
    LevelingResult, whose ``corner_offsets (F, 3, 3) float32`` the texture baker interpolates.
    """
    cfg = config or LevelingConfig()
    t0 = time.perf_counter()
    views = np.asarray(views)
    lab = np.asarray(labels).astype(np.int64).reshape(-1)
    F = mesh.n_faces
    n = len(cameras)
    _check_inputs(labels, lab, F, n, views, gbuffers)
    faces = mesh.faces.astype(np.int64)

    # Vertex-label copies: one unknown per (vertex, label of a face around it).
    on = lab >= 0
    ckeys = np.unique((faces[on] * n + lab[on, None]).ravel())
    K = len(ckeys)
    copy_vertex, copy_label = ckeys // n, ckeys % n
    corner = np.zeros((F, 3, 3), dtype=np.float32)
    if K == 0:
        return LevelingResult(corner, np.zeros((0, 3), np.float32), copy_vertex, copy_label, 0.0, 0.0, 0, time.perf_counter() - t0)

    # Seam constraints: (vertex, label a < label b) over the seam edges at that vertex.
    dv, do, dl1, dl2, dlen = _directed_seam_edges(mesh, faces, lab)
    col, good = _seam_colours(mesh, cameras, views, gbuffers, cfg, dv, do, dl1, dl2)
    f1, f2, ca, cb = _seam_constraints(dv, dl1, dl2, dlen, col, good, ckeys, n)
    R = len(ca)

    g = _solve_offsets(faces, ckeys, n, copy_vertex, copy_label, f1, f2, ca, cb, cfg)
    if cfg.subtract_mean:
        g = g - g.mean(axis=0, keepdims=True)
    jump0 = f1 - f2
    jump1 = jump0 + (g[ca] - g[cb]) if R else jump0
    before = float(np.abs(jump0).mean()) if R else 0.0
    after = float(np.abs(jump1).mean()) if R else 0.0
    ci_face = _copy_of(ckeys, n, faces[on], lab[on, None])
    corner[on] = g[ci_face].astype(np.float32)
    return LevelingResult(corner, g.astype(np.float32), copy_vertex, copy_label, before, after, R, time.perf_counter() - t0)


def _check_inputs(labels, lab: np.ndarray, F: int, n: int, views: np.ndarray, gbuffers) -> None:
    """``InputError`` unless ``lab`` ((F,) int64) lies in [-1, n), ``views`` is ``(n, H, W, 3)
    uint8`` and the G-buffers (if any) match the views."""
    if lab.shape != (F,):
        raise InputError(f"labels must have shape ({F},), got {np.asarray(labels).shape}")
    if views.ndim != 4 or views.shape[0] != n or views.shape[3] != 3 or views.dtype != np.uint8:
        raise InputError(f"views must be (n={n}, H, W, 3) uint8 sRGB, got {views.shape} {views.dtype}")
    if lab.max(initial=-1) >= n or lab.min(initial=0) < -1:
        raise InputError(f"labels must lie in [-1, {n - 1}], got [{lab.min()}, {lab.max()}]")
    if gbuffers is not None and gbuffers.face_id.shape != views.shape[:3]:
        raise InputError(f"G-buffers {gbuffers.face_id.shape} do not match views {views.shape[:3]}")


def _copy_of(ckeys: np.ndarray, n: int, v, l):
    """Index of the copy of vertex ``v`` for label ``l`` in the sorted keys ``ckeys`` ((K,)
    int64, ``vertex * n + label``), -1 where there is none; int64 of the broadcast shape."""
    K = len(ckeys)
    key = v * n + l
    i = np.clip(np.searchsorted(ckeys, key), 0, K - 1)
    return np.where(ckeys[i] == key, i, -1)


def _directed_seam_edges(mesh: Mesh, faces: np.ndarray, lab: np.ndarray):
    """Mesh edges between two faces of different (valid) labels, of nonzero length, each twice:
    once from each end vertex.

    ``faces`` (F, 3) int64, ``lab`` (F,) int64. Returns ``dv, do`` (m,) int64 (the vertex and
    the edge's other end), ``dl1 < dl2`` (m,) int64 (the two labels) and ``dlen`` (m,) float64
    (3D length).
    """
    pairs, edges = face_adjacency(faces, return_edges=True)
    la, lb = lab[pairs[:, 0]], lab[pairs[:, 1]]
    seam = (la >= 0) & (lb >= 0) & (la != lb)
    e, l1, l2 = edges[seam], np.minimum(la, lb)[seam], np.maximum(la, lb)[seam]
    Vu = mesh.unit_vertices
    length = np.linalg.norm(Vu[e[:, 1]] - Vu[e[:, 0]], axis=1)
    keep = length > 0
    e, l1, l2, length = e[keep], l1[keep], l2[keep], length[keep]
    # Directed: each seam edge serves both of its end vertices.
    dv = np.concatenate([e[:, 0], e[:, 1]])
    do = np.concatenate([e[:, 1], e[:, 0]])
    dl1, dl2, dlen = np.tile(l1, 2), np.tile(l2, 2), np.tile(length, 2)
    return dv, do, dl1, dl2, dlen


def _seam_colours(mesh, cameras, views, gbuffers, cfg: LevelingConfig, dv, do, dl1, dl2):
    """Mean colour along each directed seam edge in the view of each of its two labels.

    Returns ``col`` (2, m, 3) float64 (side 0: label ``dl1``, side 1: ``dl2``) and ``good``
    (2, m) bool (some sample was usable).
    """
    m = len(dv)
    col = np.zeros((2, m, 3))
    good = np.zeros((2, m), dtype=bool)
    for k in range(len(cameras)):
        for side, ll in enumerate((dl1, dl2)):
            sel = np.flatnonzero(ll == k)
            if len(sel):
                c, g = _sample_seam_edges(mesh, cameras[k], views[k], gbuffers, k, dv[sel], do[sel], cfg)
                col[side, sel], good[side, sel] = c, g
    return col, good


def _seam_constraints(dv, dl1, dl2, dlen, col, good, ckeys, n: int):
    """One constraint per (vertex, label a, label b): the length-weighted means ``f1, f2``
    ((R, 3) float64) of the colours of its seam edges in views a and b, and the copies ``ca,
    cb`` ((R,) int64) of the vertex for a and b. Edges unusable on either side are left out."""
    ok = good.all(axis=0)
    rows_key = np.stack([dv, dl1, dl2], axis=1)[ok]
    if len(rows_key):
        ukey, inv = np.unique(rows_key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        w = dlen[ok]
        wsum = np.bincount(inv, weights=w, minlength=len(ukey))
        f1 = np.stack([np.bincount(inv, weights=w * col[0, ok, c], minlength=len(ukey)) for c in range(3)], 1) / wsum[:, None]
        f2 = np.stack([np.bincount(inv, weights=w * col[1, ok, c], minlength=len(ukey)) for c in range(3)], 1) / wsum[:, None]
        ca, cb = _copy_of(ckeys, n, ukey[:, 0], ukey[:, 1]), _copy_of(ckeys, n, ukey[:, 0], ukey[:, 2])
    else:
        f1 = f2 = np.zeros((0, 3))
        ca = cb = np.zeros(0, dtype=np.int64)
    return f1, f2, ca, cb


def _smoothness_rows(faces, ckeys, n: int, copy_vertex, copy_label):
    """Copy pairs ``(ci, cj)`` ((G,) int64) for the mesh edges (i, j) with a copy of the same
    label at both ends."""
    me = _mesh_edges(faces)
    starts = np.searchsorted(copy_vertex, me[:, 0], side="left")
    counts = np.searchsorted(copy_vertex, me[:, 0], side="right") - starts
    er = np.repeat(np.arange(len(me)), counts)
    ci = np.repeat(starts, counts) + (np.arange(len(er)) - np.repeat(np.cumsum(counts) - counts, counts))
    cj = _copy_of(ckeys, n, me[er, 1], copy_label[ci])
    has = cj >= 0
    return ci[has], cj[has]


def _solve_offsets(faces, ckeys, n: int, copy_vertex, copy_label, f1, f2, ca, cb, cfg: LevelingConfig):
    """The offsets ``g`` ((K, 3) float64) minimizing the energy of the module docstring, from
    its normal equations (sparse LU; lsqr without a ridge). ``SolverError`` if the solve fails
    or is not finite."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    K = len(ckeys)
    R = len(ca)
    A = sp.csr_matrix((np.r_[np.ones(R), -np.ones(R)], (np.r_[np.arange(R), np.arange(R)], np.r_[ca, cb])), shape=(R, K))
    b = f2 - f1  # the authors' order: row (+1 a, -1 b) = color_b - color_a
    # Smoothness: mesh edges (i, j) with a copy of the same label at both ends.
    ci, cj = _smoothness_rows(faces, ckeys, n, copy_vertex, copy_label)
    G = len(ci)
    Gm = sp.csr_matrix((np.r_[np.ones(G), -np.ones(G)], (np.r_[np.arange(G), np.arange(G)], np.r_[ci, cj])), shape=(G, K))
    lam2 = cfg.regularization ** 2
    M = (A.T @ A + lam2 * (Gm.T @ Gm) + cfg.ridge * sp.identity(K)).tocsc()
    rhs = A.T @ b
    try:
        if cfg.ridge > 0:
            g = splu(M).solve(np.ascontiguousarray(rhs))
        else:
            g = np.stack([sp.linalg.lsqr(M, rhs[:, c])[0] for c in range(3)], axis=1)
    except RuntimeError as exc:
        raise SolverError(f"seam leveling: sparse solve of {K} unknowns failed: {exc}") from None
    if not np.isfinite(g).all():
        raise SolverError(f"seam leveling: the solve of {K} unknowns returned non-finite offsets")
    return g
