"""Stage III b: pairwise dense alignment f_ij / f_ji of overlapping selected views.

The paper (Sec. 3.3, "Image warping") computes, for every pair of selected views that overlap,
dense alignments between the focused overlap regions O_ij (in view i) and O_ji (in view j),
after the ground-truth map g_ij has brought view j into view i's frame; initially O_ij = I_ij,
the whole overlap, later the dilated regions along the cuts of Stage IV. What SIFT Flow then
finds is only the residual local drift of details (a few to a few tens of pixels) between two
images of the same surface under different illumination.

Conventions (the one of :func:`consistentex.correspond.correspondence` and of
:func:`consistentex.align.sift_flow.sift_flow`):

* ``g = correspondence(mesh, gb, cams, i, j)[0]`` gives, for every pixel ``p`` of view ``i``,
  the sub-pixel position ``g(p)`` in view ``j`` that sees the same surface point;
* ``warped_j(p) = images[j](g(p))`` (bilinear) is view ``j`` brought into view ``i``'s frame
  (where the overlap samples j's foreground; elsewhere on view i's object the nearest such
  pixel, on view i's background view i's own pixels: see :func:`warp_to_view`);
* ``f_ij = sift_flow(images[i], warped_j, mask=mask_i)``, so **view i's pixel p matches
  warped_j at p + f_ij(p)**, that is view ``j``'s pixel ``g(p + f_ij(p))``. ``f_ij(p) = 0``
  means the geometry alone aligns the pair at ``p``;
* symmetrically ``f_ji`` lives in view ``j``'s frame: view j's pixel q matches ``warped_i`` (view
  ``i`` resampled through ``correspondence(..., j, i)``) at ``q + f_ji(q)``.

Both flows are ``(H, W, 2) float32`` ``(dx, dy)`` in pixels and exactly 0 outside their masks.
The masks are the overlap, intersected with an optional focus mask, minus a band of
``erode_px`` pixels along either view's silhouette: there the bilinear warp mixes in background
colour and the descriptors see the background edge, so the flow would be unreliable.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from consistentex.align.sift_flow import SiftFlowConfig, fill_outside, sift_flow
from consistentex.cameras import Camera
from consistentex.correspond import correspondence, overlap_fractions
from consistentex.errors import InputError
from consistentex.mesh import Mesh
from consistentex.render import GBuffers, subset_gbuffers
from consistentex.sampling import remap
from consistentex.tolerances import ERODE_PX

__all__ = ["PairFlow", "overlapping_pairs", "pair_overlaps", "pair_flow", "warped_into", "drift_residual", "pair_mask", "warp_to_view", "subset_gbuffers", "flow_window",
           "flow_reduction", "reduced_sift_flow"]


@dataclass(frozen=True, eq=False)
class PairFlow:
    """Dense residual alignment of one pair of views (i, j).

    Attributes
    ----------
    f_ij : (H, W, 2) float32
        In view i's frame: view i's pixel ``p`` matches ``warped_j`` (view j resampled into view
        i through the ground-truth correspondence) at ``p + f_ij(p)``; 0 outside ``mask_i``.
    f_ji : (H, W, 2) float32
        The same in view j's frame; 0 outside ``mask_j``.
    mask_i : (H, W) bool
        O_ij in view i: overlap with j, times the focus mask, minus the silhouette bands.
    mask_j : (H, W) bool
        O_ji in view j.
    seconds : float
        Wall time of the whole pair (both warps and both SIFT Flows).
    """

    f_ij: np.ndarray
    f_ji: np.ndarray
    mask_i: np.ndarray
    mask_j: np.ndarray
    seconds: float


def overlapping_pairs(mesh: Mesh, gb: GBuffers, cams: list[Camera], views_idx=None,
                      min_fraction: float = 0.05, stride: int | None = None,
                      max_neighbours: int | None = None) -> list[tuple[int, int]]:
    """The pairs of ``views_idx`` that overlap enough to be aligned.

    Parameters
    ----------
    gb, cams : G-buffers and cameras of all candidate views (indexed like ``views_idx``).
    views_idx : sequence of int or None
        Selected views (indices into ``gb`` / ``cams``); None: all views.
    min_fraction : float
        A pair is kept when, in at least one of its two views, at least this fraction of the
        foreground is seen by the other view (the larger of the two ``overlap_fractions``).
    stride : int or None
        Pixel grid step of the fraction estimate (``overlap_fractions``). None: the largest step
        that keeps a 128 x 128 grid, ``min(H, W) // 128`` (mug, 8 views at 512 x 512: stride 4,
        0.03 s against 1.09 s at stride 1, fractions within 0.006 of the full ones).
    max_neighbours : int or None
        Keep a pair only when it is among the ``max_neighbours`` largest overlaps (estimated
        area) of at least one of its two views; None keeps every pair above ``min_fraction``.
        The pairs grow with the square of the views (26 views: ~130 overlapping pairs) while
        each view's alignment rests mostly on its largest overlaps.

    Returns
    -------
    list of (i, j) with ``i < j``, indices into ``gb`` / ``cams``, sorted.
    """
    return pair_overlaps(mesh, gb, cams, views_idx, min_fraction, stride, max_neighbours)[0]


def pair_overlaps(mesh: Mesh, gb: GBuffers, cams: list[Camera], views_idx=None, min_fraction: float = 0.05,
                  stride: int | None = None, max_neighbours: int | None = None
                  ) -> tuple[list[tuple[int, int]], np.ndarray]:
    """:func:`overlapping_pairs`, and for each pair the estimated overlap area in pixels, both
    directions together (``frac_ij * foreground_i + frac_ji * foreground_j``): what its two SIFT
    Flows cost, roughly (mug, 16 pairs: correlation 0.79 with their seconds)."""
    if not 0.0 <= min_fraction <= 1.0:
        raise InputError(f"min_fraction must be in [0, 1], got {min_fraction}")
    if max_neighbours is not None and int(max_neighbours) < 1:
        raise InputError(f"max_neighbours must be None or >= 1, got {max_neighbours}")
    idx = np.arange(gb.n_views) if views_idx is None else np.unique(np.asarray(views_idx, dtype=np.int64).reshape(-1))
    if idx.size and (idx.min() < 0 or idx.max() >= gb.n_views or gb.n_views != len(cams)):
        raise InputError(f"views_idx must index the {gb.n_views} views (and {len(cams)} cameras), got {idx.tolist()}")
    if stride is None:
        stride = max(1, min(gb.mask.shape[1:3]) // 128)
    frac = overlap_fractions(mesh, subset_gbuffers(gb, idx), [cams[k] for k in idx], stride=stride)
    fg = gb.mask[idx].reshape(len(idx), -1).sum(axis=1).astype(np.float64)
    out, area = [], []
    for a in range(len(idx)):
        for b in range(a + 1, len(idx)):
            if max(frac[a, b], frac[b, a]) >= min_fraction and (frac[a, b] > 0 or frac[b, a] > 0):
                out.append((int(idx[a]), int(idx[b])))
                area.append(frac[a, b] * fg[a] + frac[b, a] * fg[b])
    area = np.asarray(area, dtype=np.float64)
    if max_neighbours is not None and out:
        k = int(max_neighbours)
        keep = np.zeros(len(out), dtype=bool)
        for v in {x for p in out for x in p}:
            mine = np.array([q for q, p in enumerate(out) if v in p])
            keep[mine[np.argsort(-area[mine], kind="stable")[:k]]] = True
        out = [p for p, kp in zip(out, keep) if kp]
        area = area[keep]
    return out, area


def drift_residual(mesh: Mesh, gb: GBuffers, cams: list[Camera], i: int, j: int,
                   drift_i: np.ndarray | None = None, drift_j: np.ndarray | None = None,
                   iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The f_ij that :func:`pair_flow` should find when views i and j were drifted.

    A drifted view shows ``output(x) = clean(x + drift(x))`` (``perturb.apply_drift``). View i's
    pixel p then shows the content of its clean pixel ``p* = p + drift_i(p)``, which view j's
    clean image has at ``q = g(p*)``; in the drifted view j that content sits at ``s`` with
    ``s + drift_j(s) = q`` (solved by ``iterations`` fixed-point steps, a contraction for
    smooth drift), and ``warped_j`` has view j's pixel s at ``g_ji(s)``. So the residual is
    ``f_ij(p) = g_ji(s) - p``. ``drift_*`` are ``(H, W, 2)`` or None (not drifted).

    Returns ``(f (H, W, 2) float32, valid (H, W) bool)``: valid where p is in the overlap, p*
    lands well inside it, s lands well inside the j -> i overlap, and ``g_ji(g(p))`` returns to
    within half a pixel of p (no depth discontinuity in the lookups).
    """
    g, ov = correspondence(mesh, gb, cams, i, j)
    g_ji, ov_ji = correspondence(mesh, gb, cams, j, i)
    H, W = ov.shape
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    grid = np.stack([xx, yy], -1)

    def at(a, pos):
        return remap(np.asarray(a, dtype=np.float32), pos[..., 0], pos[..., 1], cv2.BORDER_REPLICATE)

    def nearest(mask, pos):
        xi = np.clip(np.rint(pos[..., 0]).astype(int), 0, W - 1)
        yi = np.clip(np.rint(pos[..., 1]).astype(int), 0, H - 1)
        return mask[yi, xi]

    # forward-backward check of the undrifted maps: bilinear lookups of g_ji blend the two sides
    # of a depth discontinuity inside the overlap (tens of pixels off); leave those pixels out
    round_trip = at(g_ji, g) - grid
    valid = ov & (np.hypot(round_trip[..., 0], round_trip[..., 1]) < 0.5)
    q = g
    if drift_i is not None:
        p_star = grid + drift_i.astype(np.float32)
        q = at(g, p_star)
        valid &= nearest(_erode(ov, 1), p_star)  # bilinear lookups of g at p* must not mix in g = -1
    s = q.copy()
    if drift_j is not None:
        for _ in range(int(iterations)):
            s = q - at(drift_j, s)
    valid &= nearest(_erode(ov_ji, 2), s)
    return (at(g_ji, s) - grid).astype(np.float32), valid


_SQUARE = np.ones((3, 3), np.uint8)


def _erode(mask: np.ndarray, px: int) -> np.ndarray:
    """``mask (H, W) bool`` eroded ``px`` times by the 3 x 3 square, outside the image counting as
    False: ``scipy.ndimage.binary_erosion(mask, ones((3, 3)), iterations=px, border_value=0)``
    (tests/align/test_pairs.py checks the two agree), by OpenCV, ~90x faster at 512 px."""
    if px <= 0:
        return mask
    m = np.ascontiguousarray(mask, dtype=bool).view(np.uint8)
    return cv2.erode(m, _SQUARE, iterations=int(px), borderType=cv2.BORDER_CONSTANT, borderValue=0).view(bool)


def _sample_mask(mask: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """``mask`` at the nearest pixel of every ``coords (H, W, 2)`` position (False outside)."""
    H, W = mask.shape
    x = np.rint(coords[..., 0]).astype(np.int64)
    y = np.rint(coords[..., 1]).astype(np.int64)
    inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    out = np.zeros(coords.shape[:2], dtype=bool)
    out[inside] = mask[y[inside], x[inside]]
    return out


def pair_mask(overlap: np.ndarray, coords: np.ndarray, mask_i: np.ndarray, mask_j: np.ndarray,
              focus: np.ndarray | None = None, erode_px: int = ERODE_PX) -> np.ndarray:
    """O_ij in view i: ``overlap`` & ``focus``, away from both silhouettes.

    A pixel stays when it is at least ``erode_px`` pixels inside view i's foreground and its
    correspondence ``coords`` lands at least ``erode_px`` pixels inside view j's foreground
    (so the bilinear warp never reads view j's background there).

    Parameters
    ----------
    overlap : (H, W) bool, I_ij in view i; coords : (H, W, 2) float32 positions in view j;
    mask_i, mask_j : (H, W) bool foregrounds; focus : (H, W) bool or None.

    Returns
    -------
    (H, W) bool
    """
    m = overlap & _erode(mask_i, erode_px) & _sample_mask(_erode(mask_j, erode_px), coords)
    if focus is not None:
        m &= focus
    return m


def warp_to_view(image_j: np.ndarray, coords: np.ndarray, valid: np.ndarray, fill: np.ndarray,
                 extend: np.ndarray | None = None) -> np.ndarray:
    """View j resampled into view i's frame: ``out(p) = image_j(coords(p))`` where ``valid``.

    Parameters
    ----------
    image_j : (H', W', 3) uint8 sRGB; coords : (H, W, 2) float32 (x, y) in view j;
    valid : (H, W) bool, where the warp is used;
    fill : (H, W, 3) uint8 sRGB, the other pixels (view i's own: its background, so that both
        images show the same silhouette edge to descriptors straddling it);
    extend : (H, W) bool or None. Pixels outside ``valid`` (view i's object outside the
        overlap) that take the nearest valid warped pixel instead of ``fill``: descriptors near
        the overlap border then see warped-j-like context rather than view i's own content,
        which would pull the flow there towards 0.

    Returns
    -------
    (H, W, 3) uint8 sRGB
    """
    mx = np.ascontiguousarray(coords[..., 0], dtype=np.float32)
    my = np.ascontiguousarray(coords[..., 1], dtype=np.float32)
    w = remap(image_j, mx, my, cv2.BORDER_REPLICATE)
    w = w.reshape(fill.shape)
    out = np.where(valid[..., None], w, fill)
    if extend is not None and valid.any():
        grow = extend & ~valid
        if grow.any():
            _, (iy, ix) = ndimage.distance_transform_edt(~valid, return_indices=True)
            out[grow] = w[iy[grow], ix[grow]]
    return out


def _check(gb: GBuffers, cams: list[Camera], images: np.ndarray, i: int, j: int, focus_i, focus_j) -> np.ndarray:
    images = np.asarray(images)
    n = gb.n_views
    H, W = gb.mask.shape[1:]
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[1:] != (H, W, 3) or len(images) != n:
        raise InputError(f"images must be ({n}, {H}, {W}, 3) uint8 sRGB (one per G-buffer view), got {images.shape} {images.dtype}")
    if len(cams) != n:
        raise InputError(f"need one camera per view: {n} G-buffer views, {len(cams)} cameras")
    for name, v in (("i", i), ("j", j)):
        if not (0 <= int(v) < n):
            raise InputError(f"view {name}={v} is out of range for {n} views")
    if int(i) == int(j):
        raise InputError(f"a pair needs two different views, got i = j = {i}")
    for name, f in (("focus_i", focus_i), ("focus_j", focus_j)):
        if f is not None and (not isinstance(f, np.ndarray) or f.dtype != np.bool_ or f.shape != (H, W)):
            raise InputError(f"{name} must be a ({H}, {W}) bool array or None, got {getattr(f, 'shape', type(f))} {getattr(f, 'dtype', '')}")
    return images


def warped_into(mesh: Mesh, gb: GBuffers, cams: list[Camera], images: np.ndarray, a: int, b: int,
                coords=None, overlap=None, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """View ``b`` brought into view ``a``'s frame through the ground-truth map (the image SIFT
    Flow aligns view ``a`` to: see :func:`warp_to_view`); ``coords, overlap`` of
    ``correspondence(mesh, gb, cams, a, b)`` when already computed. ``window (y0, y1, x0, x1)``:
    only those pixels are needed: they are the same, the warp is computed on the smallest box
    holding the window and every pixel it resamples (so each pixel's nearest resampled one is
    inside too), and outside that box the image is view ``a``'s own."""
    if coords is None or overlap is None:
        coords, overlap = correspondence(mesh, gb, cams, a, b)
    use = overlap & _sample_mask(_erode(gb.mask[b], 1), coords)
    if window is None or not use.any():
        return warp_to_view(images[b], coords, use, images[a], extend=gb.mask[a])
    u0, u1, v0, v1 = flow_window(use, 0)
    y0, y1, x0, x1 = min(window[0], u0), max(window[1], u1), min(window[2], v0), max(window[3], v1)
    box = (slice(y0, y1), slice(x0, x1))
    out = np.array(images[a], copy=True)
    out[box] = warp_to_view(images[b], coords[box], use[box], images[a][box], extend=gb.mask[a][box])
    return out


def _one_way(mesh, gb, cams, images, a, b, focus, config, erode_px, reduce) -> tuple[np.ndarray, np.ndarray]:
    coords, overlap = correspondence(mesh, gb, cams, a, b)
    m = pair_mask(overlap, coords, gb.mask[a], gb.mask[b], focus, erode_px)
    H, W = m.shape
    if not m.any():  # sift_flow refuses an empty mask; no overlap left means no flow
        return np.zeros((H, W, 2), np.float32), m
    y0, y1, x0, x1 = flow_window(m, FLOW_MARGIN_PX * reduce)
    warped = warped_into(mesh, gb, cams, images, a, b, coords, overlap, window=(y0, y1, x0, x1))
    flow = np.zeros((H, W, 2), np.float32)
    flow[y0:y1, x0:x1] = reduced_sift_flow(images[a][y0:y1, x0:x1], warped[y0:y1, x0:x1], m[y0:y1, x0:x1],
                                           config, reduce)
    return flow, m


def flow_reduction(height: int, width: int, max_side: int | None) -> int:
    """The power of two by which views of ``height x width`` are reduced before SIFT Flow so that
    their longer side is at most ``max_side`` (1: none; ``max_side`` None: never reduce)."""
    r = 1
    if max_side is not None:
        while max(height, width) > int(max_side) * r:
            r *= 2
    return r


def reduced_sift_flow(source: np.ndarray, target: np.ndarray, mask: np.ndarray,
                      config: SiftFlowConfig | None, reduce: int) -> np.ndarray:
    """``sift_flow(source, target, mask)`` computed on both images reduced ``reduce`` times
    (area averaging), the flow brought back to full size (bilinear, vectors times ``reduce``,
    pixel centres kept in place) and set to 0 outside ``mask``. ``reduce = 1`` is plain
    ``sift_flow``. A mask too thin to survive the reduction gives the zero flow."""
    if reduce <= 1:
        return sift_flow(source, target, mask=mask, config=config)
    h, w = mask.shape
    size = (max(1, -(-w // reduce)), max(1, -(-h // reduce)))  # cv2 sizes are (width, height)
    small = [cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in (source, target)]
    m_small = cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_AREA) >= 0.5
    if not m_small.any():
        return np.zeros((h, w, 2), np.float32)
    f = sift_flow(small[0], small[1], mask=m_small, config=config)
    # outside its mask the reduced flow is 0: extend the inside outwards before interpolating,
    # so that the full-size flow along the mask's border is not pulled towards 0
    f = fill_outside(f, m_small)
    # full-size pixel x sits at reduced coordinate (x + 0.5) / reduce - 0.5
    ys = (np.arange(h, dtype=np.float32) + 0.5) / reduce - 0.5
    xs = (np.arange(w, dtype=np.float32) + 0.5) / reduce - 0.5
    mx, my = np.meshgrid(xs, ys)
    up = remap(f, mx, my, cv2.BORDER_REPLICATE) * float(reduce)
    up[~mask] = 0.0
    return up.astype(np.float32)


#: Pixels of context kept around a flow mask's bounding box: the descriptor support (4 cells of
#: the finest level) and the few-pixel residuals the flow looks for, with room to spare.
FLOW_MARGIN_PX = 24


def flow_window(mask: np.ndarray, margin: int = FLOW_MARGIN_PX) -> tuple[int, int, int, int]:
    """``(y0, y1, x0, x1)``: the bounding box of ``mask (H, W) bool`` grown by ``margin`` pixels
    and clipped to the image. SIFT Flow runs on that window only (its cost grows with the pixels it
    covers): the flow is zero outside the mask anyway, and the window keeps every descriptor and
    search window of a mask pixel that lies inside the image (measured in tests/align/test_pairs.py:
    the same flow on the mask within a small tolerance)."""
    H, W = mask.shape
    ys, xs = np.nonzero(mask)
    if not len(ys):
        return 0, H, 0, W
    return (max(0, int(ys.min()) - margin), min(H, int(ys.max()) + 1 + margin),
            max(0, int(xs.min()) - margin), min(W, int(xs.max()) + 1 + margin))


def pair_flow(mesh: Mesh, gb: GBuffers, cams: list[Camera], images: np.ndarray, i: int, j: int,
              focus_i: np.ndarray | None = None, focus_j: np.ndarray | None = None,
              config: SiftFlowConfig | None = None, erode_px: int = ERODE_PX, reduce: int = 1) -> PairFlow:
    """Residual dense alignments f_ij and f_ji of views ``i`` and ``j`` (see the module doc).

    Parameters
    ----------
    mesh : the mesh the G-buffers were rendered from.
    gb : G-buffers of the views (``n`` views); cams : their ``n`` cameras.
    images : (n, H, W, 3) uint8 sRGB, the views' colours (indexed like ``gb``).
    i, j : the two views (indices into ``gb`` / ``cams`` / ``images``), different.
    focus_i, focus_j : (H, W) bool or None
        Focus masks in view i / view j (later alternations: the dilated cut regions); None is
        the whole overlap (the first alternation, O_ij = I_ij).
    config : SiftFlowConfig or None (the released code's defaults).
    erode_px : band, pixels, along both silhouettes left out of the masks.
    reduce : int >= 1
        SIFT Flow runs on the (warped) images reduced this many times (:func:`reduced_sift_flow`,
        :func:`flow_reduction` of ``AlignConfig.flow_max_side``); the flows and masks keep full size.

    Returns
    -------
    PairFlow
        ``f_ij`` in view i's frame (view i's pixel ``p`` matches the warped view j at
        ``p + f_ij(p)``), ``f_ji`` in view j's frame, their masks and the wall time.
    """
    images = _check(gb, cams, images, i, j, focus_i, focus_j)
    if erode_px < 0:
        raise InputError(f"erode_px must be >= 0, got {erode_px}")
    if int(reduce) != reduce or reduce < 1:
        raise InputError(f"reduce must be an integer >= 1, got {reduce}")
    t0 = time.perf_counter()
    f_ij, m_i = _one_way(mesh, gb, cams, images, int(i), int(j), focus_i, config, erode_px, int(reduce))
    f_ji, m_j = _one_way(mesh, gb, cams, images, int(j), int(i), focus_j, config, erode_px, int(reduce))
    return PairFlow(f_ij, f_ji, m_i, m_j, time.perf_counter() - t0)
