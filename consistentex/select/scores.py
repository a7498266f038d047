"""Stage II inputs: image scores s(I), consistency scores s(I_i, I_j) and the coverage matrix C.

Everything here is a pure function of per-vertex / per-face arrays, so it does not depend on how
the views were rendered:

- ``colors`` ``(n_views, V, 3) float32 sRGB in [0, 1]``: the color of vertex ``v`` in view ``i``
  (``c(v, I_i)`` in the paper); entries where the vertex is not visible are ignored (may be NaN).
- ``visible`` ``(n_views, V) bool``: whether vertex ``v`` is visible in view ``i``.
- ``face_area_px``, ``face_cos`` ``(F, n_views) float``: projected area in pixels and cosine
  between face normal and viewing ray, per face and view (NaN or <= 0 where not visible).

Paper: Section "Stage II: View Selection", Eq. (GMM model) for ``p(v, c)``; the image score is
the t-th percentile (t = 20) of ``p(v, c(v, I))`` over the vertices visible in ``I``, normalized
as ``s(I) = (s_max - s'(I)) / (s_max - s_min)`` so that good views have small scores.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..errors import InputError
from .config import LAM_DEFAULT, SelectConfig  # noqa: F401  (defined in the light config module)

__all__ = [
    "SelectConfig",
    "ColorModes",
    "CoverageRows",
    "vertex_color_modes",
    "log_vertex_likelihoods",
    "image_scores",
    "outlier_views",
    "pair_color_differences",
    "consistency_matrix",
    "coverage_matrix",
    "compress_coverage",
    "relax_coverage",
    "selection_inputs",
]



@dataclass(frozen=True, eq=False)
class ColorModes:
    """The dominant color mode of every vertex (largest mean-shift cluster).

    Attributes
    ----------
    centers : (V, 3) float64 sRGB in [0, 1]
        ``c_v``, the mode of the largest cluster; NaN for vertices no view sees.
    sigma : (V,) float64
        ``sigma_v``, RMS per-channel distance of the cluster's members to ``c_v``
        (``sqrt(mean ||c - c_v||^2 / 3)``), floored by ``sigma_min``; NaN where unseen.
    cluster_size : (V,) int32
        Members of the largest cluster (0 where unseen).
    n_visible : (V,) int32
        Number of views that see the vertex.
    """

    centers: np.ndarray
    sigma: np.ndarray
    cluster_size: np.ndarray
    n_visible: np.ndarray


@dataclass(frozen=True, eq=False)
class CoverageRows:
    """A coverage matrix with identical rows merged.

    Attributes
    ----------
    rows : (K, n) bool
        The distinct non-empty rows of ``C``.
    face_counts : (K,) int64
        How many faces share each row.
    face_to_row : (F,) int64
        Row index of every face, -1 for faces no candidate sees.
    uncovered_faces : (U,) int64
        Faces whose row is all False: no candidate sees them, left out of the constraint.
    minimal : (K,) bool
        Rows not implied by another row (row a is implied by row b when b's views are a strict
        subset of a's: covering b covers a). ``rows[minimal]`` is an equivalent constraint set.
    """

    rows: np.ndarray
    face_counts: np.ndarray
    face_to_row: np.ndarray
    uncovered_faces: np.ndarray
    minimal: np.ndarray

    @property
    def n_faces(self) -> int:
        return int(self.face_to_row.shape[0])


# --------------------------------------------------------------------------------------------
# mean shift


@numba.njit(cache=True, nogil=True)
def _nearest_mode(pts, q, modes, order, uniq, n_ord):
    """Slot ``a`` of the surviving mode nearest to point ``q`` (first in order on ties), and its
    squared distance; ``(-1, inf)`` when no mode survives."""
    bd = np.inf
    ba = -1
    for a in range(n_ord):
        if not uniq[a]:
            continue
        ka = order[a]
        dx = pts[q, 0] - modes[ka, 0]
        dy = pts[q, 1] - modes[ka, 1]
        dz = pts[q, 2] - modes[ka, 2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < bd:
            bd = d2
            ba = a
    return ba, bd


@numba.njit(cache=True, nogil=True)
def _mean_shift_one(pts, m, h, kernel_gauss, max_iter, modes, intens, order, uniq):
    """Mean shift of the ``m`` points ``pts[:m]`` (m, 3) seeded at every point.

    Follows sklearn.cluster.MeanShift (bin_seeding=False, cluster_all=True) step by step:
    climb from every seed until the shift is <= 1e-3 h or max_iter, record each end point with
    the number of points within h of the last mean, sort by (intensity, center) descending,
    suppress centers within h of a stronger one, assign every point to the nearest survivor.
    Returns (center index k, cluster size, sum of squared distances of members).
    """
    h2 = h * h
    stop2 = (1e-3 * h) ** 2
    for k in range(m):
        mx = pts[k, 0]
        my = pts[k, 1]
        mz = pts[k, 2]
        cnt = 0
        it = 0
        while True:
            sx = 0.0
            sy = 0.0
            sz = 0.0
            c = 0
            wsum = 0.0
            for q in range(m):
                dx = pts[q, 0] - mx
                dy = pts[q, 1] - my
                dz = pts[q, 2] - mz
                d2 = dx * dx + dy * dy + dz * dz
                if d2 <= h2:
                    c += 1
                if kernel_gauss:
                    w = np.exp(-0.5 * d2 / h2)
                    wsum += w
                    sx += w * pts[q, 0]
                    sy += w * pts[q, 1]
                    sz += w * pts[q, 2]
                elif d2 <= h2:
                    sx += pts[q, 0]
                    sy += pts[q, 1]
                    sz += pts[q, 2]
            if c == 0 and not kernel_gauss:
                cnt = 0
                break
            if kernel_gauss:
                nx = sx / wsum
                ny = sy / wsum
                nz = sz / wsum
            else:
                nx = sx / c
                ny = sy / c
                nz = sz / c
            cnt = c
            dx = nx - mx
            dy = ny - my
            dz = nz - mz
            mx = nx
            my = ny
            mz = nz
            if dx * dx + dy * dy + dz * dz <= stop2 or it == max_iter:
                break
            it += 1
        modes[k, 0] = mx
        modes[k, 1] = my
        modes[k, 2] = mz
        intens[k] = cnt
    # order: seeds with intensity > 0, by (intensity, x, y, z) descending (insertion sort, m small)
    n_ord = 0
    for k in range(m):
        if intens[k] <= 0:
            continue
        j = n_ord
        while j > 0:
            p = order[j - 1]
            better = False
            if intens[k] != intens[p]:
                better = intens[k] > intens[p]
            elif modes[k, 0] != modes[p, 0]:
                better = modes[k, 0] > modes[p, 0]
            elif modes[k, 1] != modes[p, 1]:
                better = modes[k, 1] > modes[p, 1]
            else:
                better = modes[k, 2] > modes[p, 2]
            if not better:
                break
            order[j] = p
            j -= 1
        order[j] = k
        n_ord += 1
    for a in range(n_ord):
        uniq[a] = True
    for a in range(n_ord):
        if not uniq[a]:
            continue
        ka = order[a]
        for b in range(n_ord):
            kb = order[b]
            dx = modes[ka, 0] - modes[kb, 0]
            dy = modes[ka, 1] - modes[kb, 1]
            dz = modes[ka, 2] - modes[kb, 2]
            if dx * dx + dy * dy + dz * dz <= h2:
                uniq[b] = False
        uniq[a] = True
    # assign each point to its nearest surviving center (first in order on ties)
    # intens is reused as the member count per ordered slot
    for a in range(n_ord):
        intens[order[a]] = 0
    best_a = -1
    for q in range(m):
        ba, bd = _nearest_mode(pts, q, modes, order, uniq, n_ord)
        if ba >= 0:
            intens[order[ba]] += 1
    best_cnt = 0
    for a in range(n_ord):
        if uniq[a] and intens[order[a]] > best_cnt:
            best_cnt = intens[order[a]]
            best_a = a
    if best_a < 0:
        return -1, 0, 0.0
    kb = order[best_a]
    ss = 0.0
    size = 0
    for q in range(m):
        ba, bd = _nearest_mode(pts, q, modes, order, uniq, n_ord)
        if ba == best_a:
            size += 1
            ss += bd
    return kb, size, ss


@numba.njit(cache=True, nogil=True)
def _modes_all(colors, visible, h, kernel_gauss, max_iter, sigma_min, centers, sigma, size, nvis):
    n, V = visible.shape
    pts = np.empty((n, 3))
    modes = np.empty((n, 3))
    intens = np.empty(n, dtype=np.int64)
    order = np.empty(n, dtype=np.int64)
    uniq = np.empty(n, dtype=np.bool_)
    for v in range(V):
        m = 0
        for i in range(n):
            if visible[i, v]:
                pts[m, 0] = colors[i, v, 0]
                pts[m, 1] = colors[i, v, 1]
                pts[m, 2] = colors[i, v, 2]
                m += 1
        nvis[v] = m
        if m == 0:
            centers[v, 0] = np.nan
            centers[v, 1] = np.nan
            centers[v, 2] = np.nan
            sigma[v] = np.nan
            size[v] = 0
            continue
        k, sz, ss = _mean_shift_one(pts, m, h, kernel_gauss, max_iter, modes, intens, order, uniq)
        centers[v, 0] = modes[k, 0]
        centers[v, 1] = modes[k, 1]
        centers[v, 2] = modes[k, 2]
        size[v] = sz
        s = np.sqrt(ss / (3.0 * sz))
        sigma[v] = s if s > sigma_min else sigma_min


def _check_colors_visible(colors, visible, fn: str):
    colors = np.asarray(colors)
    visible = np.asarray(visible)
    if colors.ndim != 3 or colors.shape[2] != 3:
        raise InputError(f"{fn}: colors must be (n_views, V, 3) sRGB, got shape {colors.shape}")
    if visible.shape != colors.shape[:2]:
        raise InputError(
            f"{fn}: visible must be (n_views, V) = {colors.shape[:2]} bool, got shape "
            f"{visible.shape}"
        )
    if visible.dtype != np.bool_:
        raise InputError(f"{fn}: visible must be a bool array, got dtype {visible.dtype}")
    if colors.shape[0] == 0:
        raise InputError(f"{fn}: empty candidate set: colors has shape {colors.shape}")
    colors = np.ascontiguousarray(colors, dtype=np.float64)
    bad = visible & ~np.isfinite(colors).all(axis=2)
    if bad.any():
        views = np.unique(np.nonzero(bad)[0])
        raise InputError(
            f"{fn}: {int(bad.sum())} visible (view, vertex) colors are NaN/inf (views "
            f"{views[:10].tolist()}); expected finite colors wherever visible is True"
        )
    return colors, np.ascontiguousarray(visible)


def vertex_color_modes(
    colors: np.ndarray,
    visible: np.ndarray,
    bandwidth: float = 0.1,
    *,
    kernel: Literal["flat", "gaussian"] = "flat",
    sigma_min: float = 0.02,
    max_iter: int = 300,
) -> ColorModes:
    """The dominant color mode ``(c_v, sigma_v)`` of every vertex over the views that see it.

    For every vertex, mean shift (Comaniciu & Meer 2002) of its colors ``{c(v, I) : I in I_v}``
    seeded at every sample; the largest cluster (most members after nearest-mode assignment)
    gives ``c_v`` (its mode) and ``sigma_v`` (RMS per-channel distance of its members to
    ``c_v``, floored by ``sigma_min``). With ``kernel='flat'`` this is the procedure of
    ``sklearn.cluster.MeanShift(bandwidth, bin_seeding=False, cluster_all=True)``.

    Parameters
    ----------
    colors : (n_views, V, 3) float sRGB in [0, 1]
        Vertex colors per view; ignored (may be NaN) where ``visible`` is False.
    visible : (n_views, V) bool
    bandwidth : float
        Kernel radius (flat) or standard deviation (gaussian), sRGB units.
    kernel : 'flat' | 'gaussian'
    sigma_min : float
        Floor of ``sigma_v``.
    max_iter : int
        Maximum iterations per seed.

    Returns
    -------
    ColorModes
        NaN center and sigma for vertices no view sees.
    """
    colors, visible = _check_colors_visible(colors, visible, "vertex_color_modes")
    if not (np.isfinite(bandwidth) and bandwidth > 0):
        raise InputError(f"vertex_color_modes: bandwidth must be > 0, got {bandwidth}")
    if not (np.isfinite(sigma_min) and sigma_min > 0):
        raise InputError(f"vertex_color_modes: sigma_min must be > 0, got {sigma_min}")
    if kernel not in ("flat", "gaussian"):
        raise InputError(f"vertex_color_modes: kernel must be 'flat' or 'gaussian', got {kernel!r}")
    if int(max_iter) < 1:
        raise InputError(f"vertex_color_modes: max_iter must be >= 1, got {max_iter}")
    n, V = visible.shape
    centers = np.empty((V, 3))
    sigma = np.empty(V)
    size = np.empty(V, dtype=np.int32)
    nvis = np.empty(V, dtype=np.int32)
    _modes_all(
        colors, visible, float(bandwidth), kernel == "gaussian", int(max_iter), float(sigma_min),
        centers, sigma, size, nvis,
    )
    return ColorModes(centers=centers, sigma=sigma, cluster_size=size, n_visible=nvis)


# --------------------------------------------------------------------------------------------
# image scores


def vertex_likelihoods(colors: np.ndarray, visible: np.ndarray, modes: ColorModes) -> np.ndarray:
    """``p(v, c(v, I))`` of Eq. (GMM model) for every view and vertex; NaN where not visible.

    Returns ``(n_views, V) float64``.
    """
    colors, visible = _check_colors_visible(colors, visible, "vertex_likelihoods")
    V = visible.shape[1]
    if modes.centers.shape != (V, 3) or modes.sigma.shape != (V,):
        raise InputError(
            f"vertex_likelihoods: modes must describe V = {V} vertices, got centers "
            f"{modes.centers.shape} and sigma {modes.sigma.shape}"
        )
    sig = modes.sigma[None, :]
    d2 = ((colors - modes.centers[None, :, :]) ** 2).sum(axis=2)
    with np.errstate(invalid="ignore", over="ignore"):
        p = (2.0 * np.pi) ** -1.5 * sig**-3 * np.exp(-d2 / (2.0 * sig**2))
    return np.where(visible, p, np.nan)


def log_vertex_likelihoods(colors: np.ndarray, visible: np.ndarray, modes: ColorModes) -> np.ndarray:
    """``log p(v, c(v, I))`` (computed directly, no underflow); NaN where not visible."""
    colors, visible = _check_colors_visible(colors, visible, "log_vertex_likelihoods")
    sig = modes.sigma[None, :]
    d2 = ((colors - modes.centers[None, :, :]) ** 2).sum(axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        lp = -1.5 * np.log(2.0 * np.pi) - 3.0 * np.log(sig) - d2 / (2.0 * sig**2)
    return np.where(visible, lp, np.nan)


def image_scores(
    colors: np.ndarray,
    visible: np.ndarray,
    modes: ColorModes,
    percentile: float = 20.0,
    *,
    domain: Literal["density", "log"] = "log",
) -> np.ndarray:
    """Image scores ``s(I)`` in [0, 1], small for good views.

    ``s'(I)`` is the ``percentile``-th percentile (numpy's linear interpolation) of
    ``p(v, c(v, I))`` over the vertices visible in ``I``;
    ``s(I) = (s_max - s'(I)) / (s_max - s_min)`` over the views that see at least one vertex.

    Conventions: a view that sees no vertex gets score 1 (the worst; it covers nothing either,
    so it is never worth selecting) and does not enter ``s_max`` / ``s_min``. When all ``s'``
    are equal every seeing view scores 0. No view seeing any vertex raises ``InputError``.

    Parameters
    ----------
    colors : (n_views, V, 3) float sRGB in [0, 1]
    visible : (n_views, V) bool
    modes : ColorModes
        From :func:`vertex_color_modes` on the same views.
    percentile : float in (0, 100)
    domain : 'density' | 'log'
        'density' (the paper): percentile of p; 'log': the same percentile of log p, which is
        what gets normalized (see ``SelectConfig.score_domain``).

    Returns
    -------
    (n_views,) float64
    """
    if domain not in ("density", "log"):
        raise InputError(f"image_scores: domain must be 'density' or 'log', got {domain!r}")
    if not (0.0 < percentile < 100.0):
        raise InputError(f"image_scores: percentile must be in (0, 100), got {percentile}")
    p = vertex_likelihoods(colors, visible, modes)
    seeing = np.asarray(visible).any(axis=1)
    if not seeing.any():
        raise InputError(
            f"image_scores: none of the {p.shape[0]} views sees any vertex; expected visible "
            "to have at least one True entry"
        )
    if domain == "log":
        p = log_vertex_likelihoods(colors, visible, modes)
    sp = np.full(p.shape[0], np.nan)
    for i in np.nonzero(seeing)[0]:
        sp[i] = np.percentile(p[i][visible[i]], percentile)
    smax = np.nanmax(sp)
    smin = np.nanmin(sp)
    s = np.ones(p.shape[0])
    if smax > smin:
        s[seeing] = (smax - sp[seeing]) / (smax - smin)
    else:
        s[seeing] = 0.0
    return s


# --------------------------------------------------------------------------------------------
# consistency


@numba.njit(cache=True, nogil=True)
def _pair_sums(colors, visible, l1, sums, counts):
    n, V = visible.shape
    for i in range(n):
        for j in range(i + 1, n):
            acc = 0.0
            c = 0
            for v in range(V):
                if visible[i, v] and visible[j, v]:
                    dx = colors[i, v, 0] - colors[j, v, 0]
                    dy = colors[i, v, 1] - colors[j, v, 1]
                    dz = colors[i, v, 2] - colors[j, v, 2]
                    if l1:
                        acc += (abs(dx) + abs(dy) + abs(dz)) / 3.0
                    else:
                        acc += np.sqrt(dx * dx + dy * dy + dz * dz)
                    c += 1
            sums[i, j] = acc
            sums[j, i] = acc
            counts[i, j] = c
            counts[j, i] = c


def pair_color_differences(
    colors: np.ndarray, visible: np.ndarray, *, metric: Literal["l2", "l1"] = "l2"
) -> tuple[np.ndarray, np.ndarray]:
    """Summed per-vertex color differences and overlap counts of every pair of views.

    Parameters
    ----------
    colors : (n_views, V, 3) float sRGB in [0, 1]
    visible : (n_views, V) bool
    metric : 'l2' (Euclidean RGB distance) | 'l1' (mean absolute channel difference)

    Returns
    -------
    sums : (n, n) float64
        ``sum_{v visible in i and j} d(c(v, I_i), c(v, I_j))``; zero diagonal.
    counts : (n, n) int64
        Number of co-visible vertices; zero diagonal.

    A pixel-based variant (correspondences g_ij from the renderer) only has to produce the same
    two arrays; :func:`consistency_matrix` turns either into S.
    """
    colors, visible = _check_colors_visible(colors, visible, "pair_color_differences")
    if metric not in ("l2", "l1"):
        raise InputError(f"pair_color_differences: metric must be 'l2' or 'l1', got {metric!r}")
    n = visible.shape[0]
    sums = np.zeros((n, n))
    counts = np.zeros((n, n), dtype=np.int64)
    _pair_sums(colors, visible, metric == "l1", sums, counts)
    return sums, counts


def consistency_matrix(
    colors: np.ndarray,
    visible: np.ndarray,
    *,
    min_overlap: int = 20,
    metric: Literal["l2", "l1"] = "l2",
    normalize: Literal["none", "minmax"] = "minmax",
) -> np.ndarray:
    """Consistency scores ``S_ij = s(I_i, I_j)``: the mean color difference over the vertices
    visible in both views, 0 when fewer than ``min_overlap`` are (the views "do not overlap").

    Parameters
    ----------
    colors : (n_views, V, 3) float sRGB in [0, 1]
    visible : (n_views, V) bool
    min_overlap : int >= 1
    metric : 'l2' | 'l1'
        See :func:`pair_color_differences`.
    normalize : 'none' | 'minmax'
        'minmax': overlapping entries mapped to [0, 1] by their min and max (all 0 when they
        are equal); non-overlapping pairs stay 0.

    Returns
    -------
    (n, n) float64, symmetric, non-negative, zero diagonal.
    """
    if normalize not in ("none", "minmax"):
        raise InputError(f"consistency_matrix: normalize must be 'none' or 'minmax', got {normalize!r}")
    if int(min_overlap) < 1:
        raise InputError(f"consistency_matrix: min_overlap must be >= 1, got {min_overlap}")
    sums, counts = pair_color_differences(colors, visible, metric=metric)
    S = np.zeros_like(sums)
    ok = counts >= int(min_overlap)
    S[ok] = sums[ok] / counts[ok]
    off = ok & ~np.eye(S.shape[0], dtype=bool)
    if normalize == "minmax" and off.any():
        lo, hi = S[off].min(), S[off].max()
        S[off] = (S[off] - lo) / (hi - lo) if hi > lo else 0.0
    return S


def outlier_views(
    colors: np.ndarray,
    visible: np.ndarray,
    z: float,
    *,
    min_overlap: int = 20,
    metric: Literal["l2", "l1"] = "l2",
    spread_floor: float = 0.01,
) -> tuple[np.ndarray, np.ndarray]:
    """Views that disagree with almost every view they overlap: ``(flag (n,) bool, score (n,))``.

    ``m_i`` is the median, over the views j that share at least ``min_overlap`` reliably seen
    vertices with view i, of their mean colour difference (raw ``S_ij`` of
    :func:`consistency_matrix`, ``normalize='none'``). A view is flagged when ``m_i`` exceeds the
    median of m by more than ``z`` robust standard deviations (1.4826 MAD, at least
    ``spread_floor`` in the metric's sRGB units); ``score`` is that distance in robust standard
    deviations. The median over a view's neighbours ignores a minority of wrong neighbours, so a
    good view next to a wrong one is not flagged; a view whose content is wrong everywhere
    (another texture, another object) is. Views without any overlap get score 0 and no flag.
    """
    sums, counts = pair_color_differences(colors, visible, metric=metric)
    ok = counts >= int(min_overlap)
    np.fill_diagonal(ok, False)
    pair = np.where(ok, sums / np.maximum(counts, 1), np.nan)
    has = ok.any(axis=1)
    m = np.zeros(pair.shape[0])
    if not has.any():
        return np.zeros(pair.shape[0], dtype=bool), m
    m[has] = np.nanmedian(pair[has], axis=1)
    med = float(np.median(m[has]))
    spread = max(1.4826 * float(np.median(np.abs(m[has] - med))), float(spread_floor))
    score = np.where(has, (m - med) / spread, 0.0)
    return score > float(z), score


# --------------------------------------------------------------------------------------------
# coverage


def coverage_matrix(
    face_area_px: np.ndarray,
    face_cos: np.ndarray,
    min_area_px: float = 1.0,
    min_cos: float = 0.3,
    rel_area: float = 0.25,
) -> np.ndarray:
    """``C_fi = 1`` when face ``f`` is seen well enough by view ``i``.

    Parameters
    ----------
    face_area_px : (F, n) float
        Visible projected area of each face in each view, pixels (0 or NaN when hidden).
    face_cos : (F, n) float
        Cosine between the face normal and the ray towards the camera (NaN when hidden).
    min_area_px, min_cos : float
        Both must hold: ``area >= min_area_px`` and ``cos >= min_cos``; a hidden face (area 0
        or NaN) never counts, whatever the thresholds.
    rel_area : float in [0, 1]
        Also require ``area >= rel_area * max_j area_fj`` over the views j that see f at
        ``cos >= min_cos`` (resolution-relative coverage; 0 = off).

    Returns
    -------
    (F, n) bool
    """
    a = np.asarray(face_area_px, dtype=np.float64)
    c = np.asarray(face_cos, dtype=np.float64)
    if a.ndim != 2:
        raise InputError(f"coverage_matrix: face_area_px must be (F, n), got shape {a.shape}")
    if c.shape != a.shape:
        raise InputError(
            f"coverage_matrix: face_cos must have the shape of face_area_px {a.shape}, got {c.shape}"
        )
    if not (0.0 <= rel_area <= 1.0):
        raise InputError(f"coverage_matrix: rel_area must be in [0, 1], got {rel_area}")
    with np.errstate(invalid="ignore"):
        ok = (a > 0) & (c >= min_cos) & np.isfinite(a) & np.isfinite(c)
        cov = ok & (a >= min_area_px)
        if rel_area > 0 and a.shape[1]:
            best = np.where(ok, a, 0.0).max(axis=1, keepdims=True)
            cov &= a >= rel_area * best
    return cov


def relax_coverage(coverage: np.ndarray, face_weight: np.ndarray, slack: float) -> np.ndarray:
    """Drop up to ``slack`` of the total weight of faces from the coverage constraint.

    Faces are grouped by their covering set (identical rows); groups are exempted (their rows
    set to False) in order of fewest covering views, then smallest total weight, while the
    exempted weight stays within ``slack * total`` of the covered faces' weight.

    Parameters
    ----------
    coverage : (F, n) bool
    face_weight : (F,) float >= 0, e.g. the face's largest projected area in pixels
    slack : float in [0, 1)

    Returns
    -------
    (F, n) bool, a copy with exempted rows all False.
    """
    C = np.array(coverage, dtype=bool, copy=True)
    w = np.nan_to_num(np.asarray(face_weight, dtype=np.float64), nan=0.0)
    if C.ndim != 2 or w.shape != (C.shape[0],):
        raise InputError(
            f"relax_coverage: face_weight must be (F,) = ({C.shape[0]},) for coverage {C.shape}, got {w.shape}"
        )
    if not (0.0 <= slack < 1.0):
        raise InputError(f"relax_coverage: slack must be in [0, 1), got {slack}")
    seen = C.any(axis=1)
    if slack == 0 or not seen.any():
        return C
    idx = np.nonzero(seen)[0]
    _, inv = np.unique(np.packbits(C[idx], axis=1), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    gw = np.bincount(inv, weights=np.maximum(w[idx], 0.0))
    first = np.full(gw.shape[0], -1)
    first[inv[::-1]] = idx[::-1]
    pop = C[first].sum(axis=1)
    budget = slack * gw.sum()
    used = 0.0
    drop = np.zeros(gw.shape[0], dtype=bool)
    for g in np.lexsort((gw, pop)):
        if used + gw[g] > budget:
            break
        used += gw[g]
        drop[g] = True
    C[idx[drop[inv]]] = False
    return C


def _minimal_rows(rows: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """Rows not implied by another: row a is implied by b when set(b) is a strict subset of set(a)."""
    K = rows.shape[0]
    R = rows.astype(np.float32)
    size = R.sum(axis=1)
    minimal = np.ones(K, dtype=bool)
    for a0 in range(0, K, chunk):
        inter = R[a0 : a0 + chunk] @ R.T  # (ka, K): |a & b|
        sub = (inter == size[None, :]) & (size[None, :] < size[a0 : a0 + chunk, None])
        minimal[a0 : a0 + chunk] = ~sub.any(axis=1)
    return minimal


def compress_coverage(coverage: np.ndarray) -> CoverageRows:
    """Merge identical rows of a coverage matrix and set aside faces no candidate sees.

    Parameters
    ----------
    coverage : (F, n) bool

    Returns
    -------
    CoverageRows
    """
    C = np.asarray(coverage)
    if C.ndim != 2:
        raise InputError(f"compress_coverage: coverage must be a 2-D (faces, n) array, got shape {C.shape}")
    if C.dtype != np.bool_:
        if np.issubdtype(C.dtype, np.number) and np.isin(C, (0, 1)).all():
            C = C.astype(bool)
        else:
            raise InputError(
                f"compress_coverage: coverage must be bool (or 0/1), got dtype {C.dtype}"
            )
    F, n = C.shape
    seen = C.any(axis=1)
    uncovered = np.nonzero(~seen)[0]
    face_to_row = np.full(F, -1, dtype=np.int64)
    if seen.any():
        packed = np.packbits(C[seen], axis=1)
        _, first, inv, counts = np.unique(
            packed, axis=0, return_index=True, return_inverse=True, return_counts=True
        )
        rows = C[seen][first]
        face_to_row[seen] = inv.reshape(-1)
        minimal = _minimal_rows(rows)
    else:
        rows = np.zeros((0, n), dtype=bool)
        counts = np.zeros(0, dtype=np.int64)
        minimal = np.zeros(0, dtype=bool)
    return CoverageRows(
        rows=rows,
        face_counts=counts.astype(np.int64),
        face_to_row=face_to_row,
        uncovered_faces=uncovered.astype(np.int64),
        minimal=minimal,
    )


def selection_inputs(
    colors: np.ndarray,
    visible: np.ndarray,
    face_area_px: np.ndarray,
    face_cos: np.ndarray,
    config: SelectConfig | None = None,
    reliable: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(s, S, C)`` for :func:`consistentex.select.sdp.select_views` from per-vertex colors and
    per-face visibility, with ``config``'s thresholds (defaults: :class:`SelectConfig`).

    ``reliable`` ``(n_views, V) bool`` (optional, e.g. from
    :func:`consistentex.select.stage.reliable_samples`) restricts the color samples that enter
    mean shift, s and S to ``visible & reliable``; coverage uses the face data only."""
    cfg = config or SelectConfig()
    if reliable is not None:
        reliable = np.asarray(reliable, dtype=bool)
        if reliable.shape != np.shape(visible):
            raise InputError(
                f"selection_inputs: reliable must have the shape of visible {np.shape(visible)}, "
                f"got {reliable.shape}"
            )
        visible = np.asarray(visible) & reliable
    modes = vertex_color_modes(
        colors, visible, cfg.bandwidth, kernel=cfg.kernel, sigma_min=cfg.sigma_min,
        max_iter=cfg.max_iter,
    )
    s = image_scores(colors, visible, modes, cfg.percentile, domain=cfg.score_domain)
    S = consistency_matrix(colors, visible, min_overlap=cfg.min_overlap, metric=cfg.consistency_metric,
                           normalize=cfg.consistency_normalize)
    C = coverage_matrix(face_area_px, face_cos, cfg.min_area_px, cfg.min_cos, cfg.coverage_rel_area)
    if cfg.coverage_slack > 0:
        C = relax_coverage(C, best_view_area(face_area_px), cfg.coverage_slack)
    return s, S, C


def best_view_area(face_area_px: np.ndarray) -> np.ndarray:
    """(F,) float64: each face's largest projected area in pixels over the views (0 where no view
    sees it), the face weight of the coverage slack."""
    a = np.nan_to_num(np.asarray(face_area_px, dtype=np.float64), nan=0.0)
    return a.max(axis=1) if a.ndim == 2 and a.shape[1] else np.zeros(a.shape[0])
