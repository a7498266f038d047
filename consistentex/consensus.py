"""What a consistency-only method can reach on synthetic views: the views' common fields.

Stage III makes the views agree with *one another*: the colour adjustment removes the
differences between their illumination fields, the joint warp the differences between their
drifts. What all the views that see a point share is invisible to every consistency term and
stays in the texture: under the fidelity terms' gauge (each view corrected as little as it can
be) that is

* the mean gain and offset of those views at the point (:func:`consensus_at`'s ``gain``,
  ``offset``; ``perturb.apply_illumination`` is ``clip(gain * I + offset)``);
* the tangent displacement of the surface that fits their drifts best *in their own pixels*,
  ``argmin_delta sum_i w_i |J_i delta - d_i(pi_i(P))|^2`` with ``J_i`` the Jacobian of view i's
  projection on the tangent plane (the joint warp moves each view's pixels as little as it
  can; a grazing view, whose pixels span much surface, pulls little). ``perturb.apply_drift``
  shows at pixel ``u`` the clean content of ``u + d(u)``, so the views agree on the content of
  ``P + delta`` at ``P``.

:func:`common_part` evaluates both at the pixels of evaluation cameras and
:func:`consensus_psnr` applies them to an image (the truth, or a clean-view result) and scores
it: the PSNR a method would reach whose only error were the common part. It is an estimate under
that gauge, not a strict bound: the colour lattice's smoothness averages the common gain over a
wider area than one point's views, and the warp's regularizer is not a per-point least squares.
Measured with ``benchmarks/bench_oracle.py`` (benchmarks/README.md, "What consistency can reach"): with all three
kinds at their defaults ``full`` lands between 1.7 dB below and 0.4 dB above a clean-view run's
renders with the common part applied, on four meshes at 192 px and spot at 512 px.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .cameras import Camera
from .correspond import visible_in
from .errors import InputError
from .mesh import Mesh
from .metrics import masked_psnr
from .perturb import PerturbConfig, drift_fields, extend_beyond_mask, illumination_fields
from .render import GBuffers, surface_points
from .sampling import remap, remap_points

__all__ = ["CommonPart", "common_part", "consensus_at", "consensus_psnr"]


def _sample(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, C) bilinear samples of a ``(H, W, C)`` field at ``uv (N, 2)``, edges replicated."""
    import cv2

    return remap_points(img, uv[:, 0], uv[:, 1], cv2.BORDER_REPLICATE).astype(np.float64)


def tangent_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents ``(N, 3)`` orthogonal to unit ``normals (N, 3)`` and to each other."""
    a = np.where(np.abs(normals[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(normals, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(normals, t1)


def _tangent_jacobian(cam: Camera, P: np.ndarray, t1: np.ndarray, t2: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """(N, 2, 2) Jacobian of ``cam``'s projection on the tangent planes spanned by (t1, t2) at P."""
    u0, _ = cam.project(P)
    u1, _ = cam.project(P + eps * t1)
    u2, _ = cam.project(P + eps * t2)
    return np.stack([(u1 - u0) / eps, (u2 - u0) / eps], axis=-1)


def consensus_at(points: np.ndarray, normals: np.ndarray, cameras: Sequence[Camera], depth: np.ndarray,
                 masks: np.ndarray, gain: np.ndarray, offset: np.ndarray, drift: np.ndarray,
                 views: Sequence[int], weighting: str = "equal") -> tuple[np.ndarray, ...]:
    """The common part of the views' fields at unit-frame ``points (N, 3)`` with unit ``normals``.

    Parameters
    ----------
    cameras, depth (n, H, W), masks (n, H, W) : the candidates and their G-buffers' depth and masks.
    gain, offset : (n, H, W, 3) ; drift : (n, H, W, 2)
        The views' fields (``perturb.illumination_fields``, ``perturb.drift_fields``).
    views : the views whose common part is wanted (typically the selected ones).
    weighting : ``"equal"`` (every view that sees a point counts the same) or ``"cos2"`` (cos^2
        of its viewing angle, as the bake's blend weighs views).

    Returns
    -------
    gain, offset : (N, 3) float64
        Weighted means over the views of ``views`` that see each point (1 and 0 where none does).
    delta : (N, 3) float64
        The tangent displacement of the module doc, unit-frame units (0 where none sees it).
    seen : (N,) bool
    """
    if weighting not in ("equal", "cos2"):
        raise InputError(f"weighting must be 'equal' or 'cos2', got {weighting!r}")
    n_pts = len(points)
    acc_g, acc_o = np.zeros((n_pts, 3)), np.zeros((n_pts, 3))
    t1, t2 = tangent_basis(normals)
    A, rhs, wsum = np.zeros((n_pts, 2, 2)), np.zeros((n_pts, 2)), np.zeros(n_pts)
    for v in views:
        uv, vis = visible_in(points, None, cameras[v], depth[v], masks[v])
        if not vis.any():
            continue
        P, uvv = points[vis], uv[vis]
        if weighting == "cos2":
            to_cam = cameras[v].center[None] - P
            w = (np.abs(np.einsum("ij,ij->i", normals[vis], to_cam)) / np.linalg.norm(to_cam, axis=1)) ** 2
        else:
            w = np.ones(len(P))
        acc_g[vis] += w[:, None] * _sample(gain[v], uvv)
        acc_o[vis] += w[:, None] * _sample(offset[v], uvv)
        J = _tangent_jacobian(cameras[v], P, t1[vis], t2[vis])
        A[vis] += w[:, None, None] * np.einsum("nki,nkj->nij", J, J)
        rhs[vis] += w[:, None] * np.einsum("nki,nk->ni", J, _sample(drift[v], uvv))
        wsum[vis] += w
    seen = wsum > 0
    g, o, delta = np.ones((n_pts, 3)), np.zeros((n_pts, 3)), np.zeros((n_pts, 3))
    g[seen] = acc_g[seen] / wsum[seen, None]
    o[seen] = acc_o[seen] / wsum[seen, None]
    if seen.any():  # a point one view sees at grazing incidence: a tiny ridge keeps its 2x2 system solvable
        A_s = A[seen] + 1e-9 * np.eye(2)[None] * np.trace(A[seen], axis1=1, axis2=2)[:, None, None]
        d2 = np.linalg.solve(A_s, rhs[seen][..., None])[..., 0]
        delta[seen] = d2[:, :1] * t1[seen] + d2[:, 1:] * t2[seen]
    return g, o, delta, seen


@dataclass(frozen=True)
class CommonPart:
    """The common fields at the pixels of evaluation cameras (1 / 0 outside the surface).

    gain, offset : (m, h, w, 3) float32; shift : (m, h, w, 2) float32, pixels: the common drift
    seen from the evaluation camera (a pixel ``x`` shows the truth at ``x + shift(x)``); on the
    pixels ``[::stride, ::stride]`` of the evaluation images (``h = ceil(H / stride)``); ``seen``
    (m, h, w) bool: surface pixels that some of the views sees (the others keep gain 1, offset 0,
    no shift, so they score as perfect).
    """

    gain: np.ndarray
    offset: np.ndarray
    shift: np.ndarray
    stride: int = 1
    seen: np.ndarray | None = None

    def seen_fraction(self, mask: np.ndarray | None = None) -> float:
        """Share of the (strided) surface pixels, or of ``mask``'s, that some view sees."""
        if self.seen is None:
            return float("nan")
        m = self.seen.shape
        sub = np.ones(m, bool) if mask is None else mask[:, ::self.stride, ::self.stride]
        return float(self.seen[sub].mean()) if sub.any() else float("nan")


def common_part(mesh: Mesh, cameras: Sequence[Camera], gbuffers: GBuffers, perturb: PerturbConfig,
                views: Sequence[int], eval_cameras: Sequence[Camera], eval_gbuffers: GBuffers,
                weighting: str = "equal", stride: int = 1) -> CommonPart:
    """:func:`consensus_at` at the surface pixels ``[::stride, ::stride]`` of ``eval_cameras``
    (their G-buffers ``eval_gbuffers`` of ``mesh``), for the fields ``perturb`` gives the
    candidates ``cameras`` (``perturb`` exactly as the views were made with, seed included).
    ``stride`` > 1 scores a regular subsample of the pixels (the fields are smooth; the cost is
    that of the pixels scored). The common shift is clamped to twice ``perturb.drift_px`` (in
    evaluation pixels, scaled by the focal lengths): a point that only grazing views see gets an
    ill-conditioned least squares (shifts of hundreds of pixels on 0.5-1 % of the pixels otherwise)."""
    if int(stride) != stride or stride < 1:
        raise InputError(f"common_part: stride must be an integer >= 1, got {stride!r}")
    masks, depth = gbuffers.mask, gbuffers.depth
    if len(cameras) != len(masks):
        raise InputError(f"common_part: {len(cameras)} cameras but G-buffers of {len(masks)} views")
    gain, offset, _ = illumination_fields(masks, perturb)
    drift, _ = drift_fields(masks, perturb)
    normals = mesh.face_normals()
    sl = (slice(None, None, stride), slice(None, None, stride))
    emask = eval_gbuffers.mask[(slice(None),) + sl]
    m_, H, W = emask.shape
    G = np.ones((m_, H, W, 3), np.float32)
    O = np.zeros((m_, H, W, 3), np.float32)
    S = np.zeros((m_, H, W, 2), np.float32)
    seen_all = np.zeros((m_, H, W), bool)
    f_cand = float(np.median([c.K[0, 0] for c in cameras]))
    for k, cam in enumerate(eval_cameras):
        m = emask[k]
        if not m.any():
            continue
        fid = eval_gbuffers.face_id[k][sl][m]
        pts = surface_points(mesh, eval_gbuffers.face_id[k][sl], eval_gbuffers.bary[k][sl])[m]
        g, o, delta, seen = consensus_at(pts, normals[fid], cameras, depth, masks, gain, offset, drift, views, weighting)
        q = np.zeros((len(pts), 2))
        if seen.any():
            q[seen] = cam.project(pts[seen] + delta[seen])[0] - cam.project(pts[seen])[0]
            cap = 2.0 * perturb.drift_px * cam.K[0, 0] / f_cand
            norm = np.linalg.norm(q, axis=1)
            big = norm > cap
            q[big] *= (cap / norm[big])[:, None]
        G[k][m], O[k][m], S[k][m] = g, o, q
        seen_all[k][m] = seen
    return CommonPart(G, O, S, int(stride), seen_all)


def _shifted(images: np.ndarray, shift: np.ndarray, stride: int = 1, mask: np.ndarray | None = None) -> np.ndarray:
    """Each image, float32 in [0, 255], sampled at ``x + shift(x)`` for the pixels ``x`` of
    ``[::stride, ::stride]`` (bilinear, replicated borders). With ``mask (m, H, W)``, samples
    that land off the object read its nearest object pixel, as ``perturb.apply_drift`` does, not
    the background."""
    import cv2

    h, w = shift.shape[1:3]
    ys, xs = (np.mgrid[0:h, 0:w] * stride).astype(np.float32)
    out = []
    for k in range(len(images)):
        src = images[k].astype(np.float32)
        if mask is not None and mask[k].any():
            src = extend_beyond_mask(src, mask[k])
        out.append(remap(src, xs + shift[k, ..., 0], ys + shift[k, ..., 1], cv2.BORDER_REPLICATE))
    return np.stack(out)


def _relit(images: np.ndarray, gain: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """``clip(gain * I + offset)`` on ``images`` in [0, 255] (any dtype), rounded once to uint8."""
    return np.clip(np.round((gain * (np.asarray(images, np.float32) / 255.0) + offset) * 255.0), 0, 255).astype(np.uint8)


def consensus_psnr(images: np.ndarray, truth: np.ndarray, mask: np.ndarray, common: CommonPart) -> dict:
    """PSNR against ``truth`` of ``images (m, H, W, 3) uint8`` with the common illumination, the
    common drift and both applied (keys ``illumination``, ``drift``, ``both``; ``inf`` where a
    kind is absent and ``images`` is the truth), over the pixels of ``mask`` that ``common``
    was computed at. Shifted samples that leave ``mask`` read its nearest pixel inside."""
    if images.shape != truth.shape or mask.shape != truth.shape[:3]:
        raise InputError(f"consensus_psnr: images {images.shape}, truth {truth.shape} and mask {mask.shape} disagree")
    sl = (slice(None), slice(None, None, common.stride), slice(None, None, common.stride))
    if truth[sl].shape[:3] != common.shift.shape[:3]:
        raise InputError(f"consensus_psnr: common part of shape {common.shift.shape[:3]} (stride {common.stride}) "
                         f"for images {images.shape}")
    img, tru, msk = images[sl], truth[sl], mask[sl]
    shifted = _shifted(images, common.shift, common.stride, mask)
    return {"illumination": float(masked_psnr(_relit(img, common.gain, common.offset), tru, msk)),
            "drift": float(masked_psnr(np.clip(np.round(shifted), 0, 255).astype(np.uint8), tru, msk)),
            "both": float(masked_psnr(_relit(shifted, common.gain, common.offset), tru, msk))}
