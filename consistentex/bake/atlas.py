"""UV atlases for baking: keep the mesh's own UVs when they are usable, else unwrap with xatlas.

An :class:`Atlas` is the mesh re-indexed so that every vertex carries one UV (a UV seam splits a
vertex in two), with faces in the same order as ``mesh.faces`` so per-face data (labels,
normals, areas) carries over unchanged. UVs use the OpenGL convention of :mod:`consistentex.mesh`
(``v = 0`` at the bottom row of the image) and lie in ``[0, 1]``.

The mesh's UVs are kept (``source="existing"``) when all of these hold:

* the mesh has UVs and exactly one material (several materials index several images, so their
  UVs overlap across images; such meshes are re-unwrapped rather than packed);
* every UV is finite and inside ``[0, 1]`` (no repeat wrap; a small tolerance is clamped);
* faces do not overlap heavily in UV space (mirrored or tiled UVs): face ids are rasterized into
  a small UV grid and the fraction of covered cells hit by more than one face's interior must be
  at most ``max_overlap``.

Otherwise xatlas unwraps the mesh (``source="xatlas"``); its charts are packed at a resolution
matching the texture size with ``padding`` texels between charts, so islands have room for a
bake gutter.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..mesh import Mesh
from ..tolerances import UV_TOLERANCE

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Atlas:
    """A mesh re-indexed by UV seams.

    Attributes
    ----------
    vertices : (V', 3) float64
        Vertex positions in the input mesh's coordinates.
    faces : (F, 3) int64
        Indices into ``vertices``; face ``f`` is ``mesh.faces[f]`` (same order).
    uv : (V', 2) float64
        Texture coordinates in ``[0, 1]``, OpenGL convention (``v = 0`` at the image bottom).
    vmap : (V',) int64
        Index of each atlas vertex's source vertex in ``mesh.vertices``.
    source : str
        ``"existing"`` (the mesh's own UVs) or ``"xatlas"``.
    overlap : float
        Fraction of covered UV-grid cells covered by more than one face (measured on the
        existing UVs when they were considered, else 0).
    seconds : float
        Time spent building the atlas.
    reason : str
        Why the existing UVs were not kept (empty when they were, or were not asked for).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    vmap: np.ndarray
    source: str
    overlap: float = 0.0
    seconds: float = 0.0
    reason: str = ""

    @property
    def n_faces(self) -> int:
        return int(len(self.faces))


def uv_atlas(
    mesh: Mesh,
    use_existing_uv: bool = True,
    size: int = 1024,
    padding: int = 4,
    max_overlap: float = 0.02,
    overlap_grid: int = 256,
    max_chart_iterations: int = 1,
) -> Atlas:
    """The UV atlas to bake ``mesh`` into.

    Parameters
    ----------
    mesh
        The mesh; its face order is kept.
    use_existing_uv
        Keep the mesh's own UVs when they are valid (see the module docstring).
    size
        Texture size in texels the atlas is packed for (xatlas resolution).
    padding
        Texels between xatlas charts (room for the bake gutter).
    max_overlap
        Largest fraction of overlapping UV-grid cells tolerated in the existing UVs.
    overlap_grid
        Side of the UV grid the overlap is measured on.
    max_chart_iterations
        xatlas chart-growing iterations (1 is fast; more gives fewer, rounder charts).

    Raises
    ------
    InputError
        Bad ``size``, ``padding`` or ``max_overlap``; xatlas producing more than one atlas page.
    """
    if not isinstance(size, (int, np.integer)) or size < 8:
        raise InputError(f"atlas size must be an integer >= 8 texels, got {size!r}")
    if not isinstance(padding, (int, np.integer)) or padding < 0:
        raise InputError(f"atlas padding must be an integer >= 0 texels, got {padding!r}")
    if not (0.0 <= max_overlap <= 1.0):
        raise InputError(f"max_overlap must be in [0, 1], got {max_overlap!r}")
    t0 = time.perf_counter()
    overlap = 0.0
    reason = ""
    if use_existing_uv:
        reason, uv, overlap = _existing_uv_problem(mesh, max_overlap, overlap_grid)
        if reason is None:
            n = len(mesh.vertices)
            return Atlas(mesh.vertices.copy(), mesh.faces.copy(), uv, np.arange(n, dtype=np.int64), "existing",
                         overlap, time.perf_counter() - t0)
        log.info("%s: re-unwrapping with xatlas: %s", mesh.source or "mesh", reason)
    vmap, faces, uv = _xatlas_unwrap(mesh, size, padding, max_chart_iterations)
    return Atlas(mesh.vertices[vmap], faces, uv, vmap, "xatlas", overlap, time.perf_counter() - t0, reason or "")


def existing_uv_problem(mesh: Mesh, max_overlap: float = 0.02, overlap_grid: int = 256) -> str | None:
    """Why the mesh's own UVs cannot be baked into (one line), or None when they can."""
    return _existing_uv_problem(mesh, max_overlap, overlap_grid)[0]


def _existing_uv_problem(mesh: Mesh, max_overlap: float, grid: int) -> tuple[str | None, np.ndarray | None, float]:
    if mesh.uv is None:
        return "the mesh has no UVs", None, 0.0
    if mesh.face_material is not None and len(np.unique(mesh.face_material)) > 1:
        return f"{len(np.unique(mesh.face_material))} materials share the UV square", None, 0.0
    uv = np.asarray(mesh.uv, dtype=np.float64)
    used = np.unique(mesh.faces)
    uvu = uv[used]
    if not np.isfinite(uvu).all():
        return "UVs are not finite", None, 0.0
    lo, hi = uvu.min(0), uvu.max(0)
    if (lo < -UV_TOLERANCE).any() or (hi > 1 + UV_TOLERANCE).any():
        return f"UVs span [{lo[0]:.4g}, {hi[0]:.4g}] x [{lo[1]:.4g}, {hi[1]:.4g}], outside [0, 1] (wrapped)", None, 0.0
    uv = np.clip(uv, 0.0, 1.0)
    overlap = uv_overlap(uv, mesh.faces, grid)
    if overlap > max_overlap:
        return f"{overlap:.1%} of UV cells are covered by several faces (limit {max_overlap:.1%})", None, overlap
    return None, uv, overlap


def uv_overlap(uv: np.ndarray, faces: np.ndarray, grid: int = 256) -> float:
    """Fraction of covered cells of a ``grid x grid`` UV raster whose centre lies strictly
    inside more than one face (centres on shared edges do not count)."""
    tri = np.asarray(uv, dtype=np.float64)[faces]
    _, _, rows, cols = rasterize_uv(tri, grid, grid, eps=-1e-7, return_bary=False)
    if len(rows) == 0:
        return 0.0
    counts = np.bincount(rows * grid + cols, minlength=grid * grid)
    return float((counts > 1).sum() / max((counts > 0).sum(), 1))


def rasterize_uv(tri_uv: np.ndarray, width: int, height: int, eps: float = 1e-9, return_bary: bool = True,
                 max_candidates: int = 2_000_000):
    """Texel centres inside UV triangles (vectorized over each triangle's bounding box).

    Texel ``(row r, col c)`` of a ``height x width`` image has its centre at
    ``u = (c + 0.5) / width``, ``v = 1 - (r + 0.5) / height`` (OpenGL UVs, row 0 at the top).

    Parameters
    ----------
    tri_uv : (F, 3, 2) float64
        UVs of each triangle's corners.
    eps
        Inside tolerance on barycentrics (positive includes centres on edges; negative keeps
        only the strict interior).
    return_bary
        Compute barycentrics (else ``bary`` is None).

    Returns
    -------
    face : (N,) int64
        Triangle of each hit; a texel inside several triangles appears once per triangle.
    bary : (N, 3) float64 or None
        Barycentrics of the texel centre in its triangle (UV space, which is affine to the
        triangle's 3D plane, so they are exact on the surface too).
    rows, cols : (N,) int64
        Texel of each hit.
    """
    tri = np.asarray(tri_uv, dtype=np.float64)
    # texel-space coordinates with texel centres at integers: x = u W - 0.5, y = (1 - v) H - 0.5
    X = tri[..., 0] * width - 0.5
    Y = (1.0 - tri[..., 1]) * height - 0.5
    x0 = np.clip(np.ceil(X.min(1) - 1e-9), 0, width - 1).astype(np.int64)
    x1 = np.clip(np.floor(X.max(1) + 1e-9), 0, width - 1).astype(np.int64)
    y0 = np.clip(np.ceil(Y.min(1) - 1e-9), 0, height - 1).astype(np.int64)
    y1 = np.clip(np.floor(Y.max(1) + 1e-9), 0, height - 1).astype(np.int64)
    w = np.maximum(x1 - x0 + 1, 0)
    h = np.maximum(y1 - y0 + 1, 0)
    ax, ay = X[:, 0], Y[:, 0]
    e1x, e1y = X[:, 1] - ax, Y[:, 1] - ay
    e2x, e2y = X[:, 2] - ax, Y[:, 2] - ay
    det = e1x * e2y - e2x * e1y
    n = np.where(np.abs(det) < 1e-12, 0, w * h)  # degenerate UV triangles cover nothing

    faces_out, b_out, r_out, c_out = [], [], [], []
    order = np.flatnonzero(n > 0)
    csum = np.cumsum(n[order])
    start = 0
    while start < len(order):
        base = csum[start - 1] if start > 0 else 0
        stop = max(int(np.searchsorted(csum, base + max_candidates, side="right")), start + 1)
        fs = order[start:stop]
        cnt = n[fs]
        fid = np.repeat(fs, cnt)
        local = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        ww = w[fid]
        cx = x0[fid] + local % ww
        cy = y0[fid] + local // ww
        px = cx - ax[fid]
        py = cy - ay[fid]
        d = det[fid]
        b1 = (px * e2y[fid] - e2x[fid] * py) / d
        b2 = (e1x[fid] * py - px * e1y[fid]) / d
        b0 = 1.0 - b1 - b2
        inside = (b0 >= -eps) & (b1 >= -eps) & (b2 >= -eps)
        faces_out.append(fid[inside])
        r_out.append(cy[inside])
        c_out.append(cx[inside])
        if return_bary:
            b_out.append(np.stack([b0[inside], b1[inside], b2[inside]], axis=1))
        start = stop
    empty = np.zeros(0, np.int64)
    face = np.concatenate(faces_out) if faces_out else empty
    rows = np.concatenate(r_out) if r_out else empty
    cols = np.concatenate(c_out) if c_out else empty
    bary = None
    if return_bary:
        bary = np.concatenate(b_out) if b_out else np.zeros((0, 3))
    return face, bary, rows, cols


def _xatlas_unwrap(mesh: Mesh, size: int, padding: int, iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
    co = xatlas.ChartOptions()
    # One growing iteration: charts a little less round, but seconds instead of minutes on
    # noisy meshes (DESIGN.md measured 218 s on a noisy torus with the defaults).
    co.max_iterations = int(max(1, iterations))
    po = xatlas.PackOptions()
    po.resolution = int(size)
    po.padding = int(padding)
    po.bilinear = True
    po.bruteForce = False
    po.create_image = False
    atlas.generate(co, po)
    if atlas.atlas_count != 1:
        raise InputError(f"xatlas packed {mesh.source or 'the mesh'} into {atlas.atlas_count} atlas pages; expected 1 (raise size)")
    vmap, idx, uv = atlas[0]
    vmap = np.asarray(vmap, dtype=np.int64)
    faces = np.asarray(idx, dtype=np.int64)
    if faces.shape != mesh.faces.shape or not np.array_equal(vmap[faces], mesh.faces):
        raise InputError(f"xatlas changed the face order of {mesh.source or 'the mesh'} ({faces.shape} vs {mesh.faces.shape})")
    uv = np.clip(np.asarray(uv, dtype=np.float64), 0.0, 1.0)
    return vmap, faces, uv
