"""Correspondences between views from geometry: the paper's ground-truth maps g_ij, overlap
masks I_ij, per-vertex visibility and the face-by-view coverage data of Stage II.

Direction convention (used everywhere in consistentex): ``correspondence(gb, cams, i, j)``
returns, for every pixel ``p`` of view ``i``, the sub-pixel position ``g(p)`` in view ``j`` that
sees the same surface point, and the mask of pixels of ``i`` whose point is visible in ``j``
(the overlap ``I_ij`` in view ``i``'s frame). The paper's g_ij (which maps view-j pixels into
view i) is ``correspondence(gb, cams, j, i)`` under this naming.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .cameras import Camera
from .errors import InputError
from .mesh import Mesh
from .render import GBuffers, surface_points
from .sampling import bilinear
from .tolerances import DEPTH_TOLERANCE


def visible_in(points: np.ndarray, normals: np.ndarray | None, cam: Camera, gb_depth: np.ndarray, gb_mask: np.ndarray,
               tol: float = DEPTH_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """Which unit-frame ``points (N, 3)`` a camera sees, by a depth test against its depth map.

    Returns ``uv (N, 2) float64`` pixel positions in ``cam`` and ``visible (N,) bool``. A point is
    visible when it projects inside the image onto a foreground pixel, its depth matches the
    nearest depth sample within ``tol``, and (when ``normals`` are given) it faces the camera.
    """
    uv, z = cam.project(points)
    H, W = gb_depth.shape
    x, y = uv[:, 0], uv[:, 1]
    inside = (z > 1e-6) & (x >= -0.5) & (x <= W - 0.5) & (y >= -0.5) & (y <= H - 0.5)
    xi = np.clip(np.round(x), 0, W - 1).astype(np.int64)
    yi = np.clip(np.round(y), 0, H - 1).astype(np.int64)
    fg = gb_mask[yi, xi]
    dz = np.abs(gb_depth[yi, xi] - z)
    vis = inside & fg & (dz < tol)
    if normals is not None:
        to_cam = cam.center[None] - points
        vis &= np.einsum("ij,ij->i", normals, to_cam) > 0
    return uv, vis


def correspondence(mesh: Mesh, gb: GBuffers, cameras: list[Camera], i: int, j: int,
                   tol: float = DEPTH_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth correspondence from view ``i`` to view ``j``.

    The surface point of each foreground pixel of view ``i`` (:func:`surface_points`) tested for
    visibility in view ``j`` (:func:`visible_in`), fused into one numba pass over the pixels
    (about 3.4 ms instead of 30 at 512 x 512; the alignment stages call it for every ordered pair
    of every iteration). ``tests/test_render.py`` checks it against that composition.

    Returns
    -------
    coords : (H, W, 2) float32
        ``(x, y)`` position in view ``j`` of the surface point seen at each pixel of view ``i``;
        ``-1`` where the point is not visible in ``j``.
    overlap : (H, W) bool
        Pixels of view ``i`` whose point view ``j`` sees (the overlap I_ij, in view i).
    """
    H, W = gb.face_id.shape[1:]
    coords = np.full((H, W, 2), -1.0, dtype=np.float32)
    overlap = np.zeros((H, W), dtype=bool)
    if not gb.mask[i].any():
        return coords, overlap
    cam = cameras[j]
    _correspondence_kernel(
        np.ascontiguousarray(gb.face_id[i]), np.ascontiguousarray(gb.bary[i]), np.ascontiguousarray(gb.normal[i]),
        np.ascontiguousarray(gb.mask[i]), np.ascontiguousarray(mesh.unit_vertices, dtype=np.float64),
        np.ascontiguousarray(mesh.faces, dtype=np.int64), np.asarray(cam.R, dtype=np.float64),
        np.asarray(cam.t, dtype=np.float64), np.asarray(cam.K, dtype=np.float64),
        np.asarray(cam.center, dtype=np.float64), np.ascontiguousarray(gb.depth[j]),
        np.ascontiguousarray(gb.mask[j]), float(tol), coords, overlap)
    return coords, overlap


@njit(cache=True, nogil=True)
def _correspondence_kernel(fid, bary, normal, mask_i, V, F, R, t, K, center, depth_j, mask_j, tol,
                           coords, overlap):  # pragma: no cover (numba)
    """Per foreground pixel of view i: its surface point, projected into view j, kept where
    :func:`visible_in` would keep it (same arithmetic, same rounding)."""
    H, W = fid.shape
    Hj, Wj = depth_j.shape
    for y in range(H):
        for x in range(W):
            if not mask_i[y, x]:
                continue
            f = fid[y, x]
            P0 = 0.0
            P1 = 0.0
            P2 = 0.0
            if f >= 0:
                for k in range(3):
                    b = np.float64(bary[y, x, k])
                    v = F[f, k]
                    P0 += b * V[v, 0]
                    P1 += b * V[v, 1]
                    P2 += b * V[v, 2]
            X0 = R[0, 0] * P0 + R[0, 1] * P1 + R[0, 2] * P2 + t[0]
            X1 = R[1, 0] * P0 + R[1, 1] * P1 + R[1, 2] * P2 + t[1]
            X2 = R[2, 0] * P0 + R[2, 1] * P1 + R[2, 2] * P2 + t[2]
            if not X2 > 1e-6:
                continue
            w = K[2, 0] * X0 + K[2, 1] * X1 + K[2, 2] * X2
            u = (K[0, 0] * X0 + K[0, 1] * X1 + K[0, 2] * X2) / w
            v_ = (K[1, 0] * X0 + K[1, 1] * X1 + K[1, 2] * X2) / w
            if not (u >= -0.5 and u <= Wj - 0.5 and v_ >= -0.5 and v_ <= Hj - 0.5):
                continue
            xi = min(max(int(np.rint(u)), 0), Wj - 1)
            yi = min(max(int(np.rint(v_)), 0), Hj - 1)
            if not mask_j[yi, xi] or not abs(depth_j[yi, xi] - X2) < tol:
                continue
            d = (normal[y, x, 0] * (center[0] - P0) + normal[y, x, 1] * (center[1] - P1)
                 + normal[y, x, 2] * (center[2] - P2))
            if not d > 0:
                continue
            coords[y, x, 0] = u
            coords[y, x, 1] = v_
            overlap[y, x] = True


def overlap_fractions(mesh: Mesh, gb: GBuffers, cameras: list[Camera], tol: float = DEPTH_TOLERANCE,
                      stride: int = 1) -> np.ndarray:
    """(n, n) float64: fraction of view i's foreground that view j also sees (diagonal 1).

    ``stride`` > 1 estimates each fraction from view i's pixels on a ``stride`` x ``stride`` grid
    (1/stride^2 of them; at 512 x 512 and stride 4 still ~10^4 samples of a typical object, a
    standard error under 0.005); visibility in view j is always tested at full resolution.
    """
    if int(stride) < 1:
        raise InputError(f"stride must be >= 1, got {stride}")
    s = int(stride)
    n = gb.n_views
    out = np.eye(n)
    for i in range(n):
        m = gb.mask[i][::s, ::s]
        if not m.any():
            continue
        pts = surface_points(mesh, gb.face_id[i][::s, ::s], gb.bary[i][::s, ::s])[m]
        nrm = gb.normal[i][::s, ::s][m].astype(np.float64)
        for j in range(n):
            if j != i:
                out[i, j] = visible_in(pts, nrm, cameras[j], gb.depth[j], gb.mask[j], tol)[1].mean()
    return out


@dataclass(frozen=True, eq=False)
class FaceVisibility:
    """Face-by-view visibility, the raw data of Stage II's coverage matrix C.

    Attributes
    ----------
    area_px : (F, n) float32
        Visible projected area of each face in each view, in pixels (pixel count of its id).
    cos_angle : (F, n) float32
        Cosine between the face normal and the direction to the camera (negative: back-facing).
    """

    area_px: np.ndarray
    cos_angle: np.ndarray

    def covered(self, min_area_px: float = 1.0, min_cos: float = 0.1) -> np.ndarray:
        """(F, n) bool: face visible enough in the view."""
        return (self.area_px >= min_area_px) & (self.cos_angle >= min_cos)


def face_visibility(mesh: Mesh, gb: GBuffers, cameras: list[Camera]) -> FaceVisibility:
    """Projected visible area and viewing angle of every face in every view."""
    F = mesh.n_faces
    n = gb.n_views
    area = np.zeros((F, n), dtype=np.float32)
    cos = np.zeros((F, n), dtype=np.float32)
    V = mesh.unit_vertices
    centroid = V[mesh.faces].mean(axis=1)
    fn = mesh.face_normals()
    for k, cam in enumerate(cameras):
        ids = gb.face_id[k][gb.mask[k]]
        area[:, k] = np.bincount(ids, minlength=F)[:F]
        to_cam = cam.center[None] - centroid
        to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
        cos[:, k] = np.einsum("ij,ij->i", fn, to_cam)
    return FaceVisibility(area, cos)


def vertex_observations(mesh: Mesh, gb: GBuffers, cameras: list[Camera], images: np.ndarray,
                        tol: float = DEPTH_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """Colour of every mesh vertex in every view, for Stage II's image scores.

    Parameters
    ----------
    images : (n, H, W, 3) uint8 sRGB

    Returns
    -------
    colors : (n, V, 3) float32 sRGB in [0, 1] (0 where not visible)
    visible : (n, V) bool
    """
    V = mesh.unit_vertices
    vn = mesh.vertex_normals()
    n = len(cameras)
    colors = np.zeros((n, len(V), 3), dtype=np.float32)
    visible = np.zeros((n, len(V)), dtype=bool)
    H, W = gb.mask.shape[1:]
    for k, cam in enumerate(cameras):
        uv, vis = visible_in(V, vn, cam, gb.depth[k], gb.mask[k], tol)
        x = np.clip(uv[vis, 0], 0, W - 1)
        y = np.clip(uv[vis, 1], 0, H - 1)
        colors[k, vis] = bilinear(images[k].astype(np.float32) / 255.0, x, y)
        visible[k] = vis
    return colors, visible
