"""Stage II as one call: from rendered candidates to the selected views."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from ..cameras import Camera
from ..correspond import face_visibility, vertex_observations
from ..errors import InputError
from ..mesh import Mesh
from ..render import GBuffers
from .scores import SelectConfig, best_view_area, outlier_views, selection_inputs
from ..tolerances import DEPTH_EDGE
from .sdp import SelectionResult, select_views_redundant


@dataclass(frozen=True, eq=False)
class StageIIResult:
    """Selected views and what the selection saw: ``scores (n,)``, ``consistency (n, n)``,
    ``coverage (F, n) bool``, ``reliable (n, V) bool`` (the vertex samples that were scored),
    ``outliers (n,) bool`` (candidates left out of the selection: ``SelectConfig.outlier_z``)."""

    selection: SelectionResult
    scores: np.ndarray
    consistency: np.ndarray
    seconds: dict
    coverage: np.ndarray | None = None
    reliable: np.ndarray | None = None
    outliers: np.ndarray | None = None


def reliable_samples(mesh: Mesh, gbuffers: GBuffers, cameras: list[Camera], min_cos: float = 0.5,
                     margin_px: int = 1, depth_edge: float = DEPTH_EDGE) -> np.ndarray:
    """(n, V) bool: the vertex color samples worth scoring.

    A vertex's sample in view k is reliable when its normal faces camera k with cosine >=
    ``min_cos`` and its pixel is at least ``margin_px`` pixels from the background and from any
    depth discontinuity (neighbouring depths differing by more than ``depth_edge``): grazing
    and boundary samples mix colors of different surfaces, which would read as inconsistency.
    Combine with the visibility of :func:`consistentex.correspond.vertex_observations`.
    """
    from scipy.ndimage import maximum_filter, minimum_filter

    n = len(cameras)
    if gbuffers.n_views != n:
        raise InputError(f"reliable_samples: {gbuffers.n_views} G-buffer views for {n} cameras")
    V = mesh.unit_vertices
    vn = mesh.vertex_normals()
    H, W = gbuffers.mask.shape[1:]
    out = np.zeros((n, len(V)), dtype=bool)
    size = 2 * int(margin_px) + 1
    for k, cam in enumerate(cameras):
        uv, _ = cam.project(V)
        ray = cam.center[None] - V
        cos = np.einsum("ij,ij->i", vn, ray) / np.maximum(np.linalg.norm(ray, axis=1), 1e-30)
        ok = cos >= min_cos
        if margin_px > 0:
            m = gbuffers.mask[k]
            d = np.where(m, gbuffers.depth[k], np.nan).astype(np.float64)
            hi = maximum_filter(np.where(m, d, np.inf), size=size, mode="nearest")
            lo = minimum_filter(np.where(m, d, -np.inf), size=size, mode="nearest")
            interior = np.isfinite(hi) & np.isfinite(lo) & ((hi - lo) <= depth_edge)
            xi = np.clip(np.round(uv[:, 0]), 0, W - 1).astype(np.int64)
            yi = np.clip(np.round(uv[:, 1]), 0, H - 1).astype(np.int64)
            ok &= interior[yi, xi]
        out[k] = ok
    return out


def select_candidates(mesh: Mesh, gbuffers: GBuffers, cameras: list[Camera], images: np.ndarray,
                      config: SelectConfig | None = None) -> StageIIResult:
    """Image scores, consistency, coverage and the sequential SDP on candidate ``images``
    ``(n, H, W, 3) uint8 sRGB`` seen through ``gbuffers`` of ``cameras``.

    ``seconds``: ``vertex_observations``, ``face_visibility``, ``reliable_samples``,
    ``observations`` (their sum), ``scores`` (mean shift, s, S, C), ``sdp`` (all rounds), ``total``.
    """
    cfg = config or SelectConfig()
    t = [time.perf_counter()]
    colors, visible = vertex_observations(mesh, gbuffers, cameras, images)
    t.append(time.perf_counter())
    fv = face_visibility(mesh, gbuffers, cameras)
    t.append(time.perf_counter())
    rel = reliable_samples(mesh, gbuffers, cameras, cfg.score_min_cos, cfg.silhouette_margin_px)
    t.append(time.perf_counter())
    n = len(cameras)
    outliers = np.zeros(n, dtype=bool)
    if cfg.outlier_z is not None:
        outliers, _ = outlier_views(colors, visible & rel, cfg.outlier_z, min_overlap=cfg.min_overlap,
                                    metric=cfg.consistency_metric)
    # Outliers leave the candidate set before anything is scored or normalized: the colour modes,
    # s and S (min-max normalized over the candidates) and the SDP see the other views only.
    keep = np.flatnonzero(~outliers)
    s, S, C = selection_inputs(colors[keep], visible[keep], fv.area_px[:, keep], fv.cos_angle[:, keep], cfg,
                               reliable=rel[keep])
    t.append(time.perf_counter())
    res = select_views_redundant(s, S, C, cfg.redundancy, face_weight=best_view_area(fv.area_px[:, keep]),
                                 slack=cfg.coverage_slack, **cfg.sdp_kwargs())
    if outliers.any():  # back to candidate indices; outliers score as the worst view (1) against every view
        z = np.zeros((res.z_rounds.shape[0], n))
        z[:, keep] = res.z_rounds
        res = replace(res, indices=tuple(int(keep[i]) for i in res.indices), z_rounds=z, n_views=n)
        s_all, S_all, C_all = np.ones(n), np.ones((n, n)), np.zeros((C.shape[0], n), dtype=bool)
        s_all[keep], S_all[np.ix_(keep, keep)], C_all[:, keep] = s, S, C
        np.fill_diagonal(S_all, 0.0)
        s, S, C = s_all, S_all, C_all
    t.append(time.perf_counter())
    seconds = {"vertex_observations": t[1] - t[0], "face_visibility": t[2] - t[1], "reliable_samples": t[3] - t[2],
               "observations": t[3] - t[0], "scores": t[4] - t[3], "sdp": t[5] - t[4], "total": t[5] - t[0]}
    return StageIIResult(res, s, S, seconds,
                         coverage=C, reliable=visible & rel, outliers=outliers)
