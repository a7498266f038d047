"""Selection of view regions: the parts of a view that the other views contradict.

Not in the paper, whose selection keeps or drops whole views. The usual failure of views painted
by diffusion is a view that is right but for one region (a repainted patch, a wrong detail): the
view-level selection then either keeps the wrong region or loses the whole view. Here a kept view
loses only the region the others contradict (``SelectConfig.regions``).

The test, on the colour-adjusted views (so that a view lit differently is not "inconsistent"):

1. every view is blurred inside its mask by a Gaussian of ``region_blur_px`` (normalized
   convolution: the background does not bleed in), so a drift of a few pixels changes little;
2. for every object pixel ``p`` of view ``i`` and every other view ``j`` that sees its surface
   point ``q`` (the geometric correspondence :func:`consistentex.correspond.correspondence`), the
   two views *disagree* at ``p`` when view i's blurred colour there is more than
   ``region_threshold`` (Euclidean RGB, sRGB in [0, 1]) from every colour view j has within
   ``region_tolerance_px`` pixels of ``q`` (per channel, the distance to the range
   ``[min, max]`` of those colours): the views may drift by that much against each other;
3. ``p`` is *contradicted* when at least ``region_min_others`` other views see it and a strict
   majority of them disagree with view ``i`` (two views alone cannot tell which one is wrong, and
   a point where the others are split stays);
4. the contradicted pixels of a view are cleaned: a morphological opening by a disk of radius
   ``2 sigma`` drops thin residues (a drift at an edge, a misregistered silhouette), connected
   components under ``region_min_fraction`` of the view's object pixels are dropped, and what is
   left is dilated by ``sigma + 1`` pixels (the blur softened the region's border) within the
   pixels that were judged.

The result is the views' *usable* masks: object pixels minus their regions. Stages III and IV see
a view only there (:func:`consistentex.render.restrict_gbuffers`: a cut-out pixel is background).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
from numba import njit

from ..cameras import Camera
from ..correspond import correspondence
from ..errors import InputError
from ..mesh import Mesh
from ..render import GBuffers, restrict_gbuffers
from .config import SelectConfig


@dataclass(frozen=True, eq=False)
class RegionResult:
    """Result of :func:`inconsistent_regions`.

    Attributes
    ----------
    usable : (k, H, W) bool
        Object pixels of each view outside its regions (what Stages III and IV may use).
    regions : (k, H, W) bool
        The cut-out regions.
    contradicted : (k, H, W) bool
        The pixels a majority of the other views contradicted, before cleaning.
    judged : (k, H, W) bool
        The pixels at least ``region_min_others`` other views see.
    """

    usable: np.ndarray
    regions: np.ndarray
    contradicted: np.ndarray
    judged: np.ndarray

    def fraction(self) -> np.ndarray:
        """(k,) float: the cut-out fraction of each view's usable-or-cut object pixels."""
        obj = (self.usable | self.regions).reshape(len(self.usable), -1).sum(1)
        return self.regions.reshape(len(self.regions), -1).sum(1) / np.maximum(obj, 1)


def _blur_inside(image: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W, 3) float32: a Gaussian blur of ``image`` (float, [0, 1]) over ``mask`` only."""
    if sigma <= 0:
        return image.astype(np.float32)
    m = mask.astype(np.float32)
    num = cv2.GaussianBlur(image.astype(np.float32) * m[..., None], (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
    den = cv2.GaussianBlur(m, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
    return num / np.maximum(den, 1e-6)[..., None]


def _local_range(blurred: np.ndarray, mask: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Per channel, the least and largest colour of the object within ``radius`` pixels of every
    pixel: ``(lo, hi)``, each (H, W, 3) float32 (where nothing of the object is near, lo > hi)."""
    if radius <= 0:
        return blurred, blurred
    big = np.float32(1e3)
    m = mask[..., None]
    lo = cv2.erode(np.where(m, blurred, big).astype(np.float32), _disk(radius))
    hi = cv2.dilate(np.where(m, blurred, -big).astype(np.float32), _disk(radius))
    return lo, hi


def _disk(radius: int) -> np.ndarray:
    r = max(int(radius), 0)
    return (np.hypot(*np.mgrid[-r:r + 1, -r:r + 1]) <= r).astype(np.uint8)


def _clean(contradicted: np.ndarray, judged: np.ndarray, n_object: int, sigma: float, min_fraction: float) -> np.ndarray:
    """Step 4 of the module doc on one view: (H, W) bool regions."""
    if not contradicted.any():
        return contradicted
    r = max(1, int(np.ceil(2.0 * sigma)))
    m = cv2.morphologyEx(contradicted.astype(np.uint8), cv2.MORPH_OPEN, _disk(r))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    keep = np.zeros(n, dtype=bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_fraction * max(n_object, 1)
    m = keep[lab].astype(np.uint8)
    if not m.any():
        return m.astype(bool)
    m = cv2.dilate(m, _disk(int(np.ceil(sigma)) + 1)) > 0
    return m & judged


@njit(cache=True, nogil=True)
def _count_disagreements(coords, overlap, lo, hi, mine, thr2, seen, disagree):  # pragma: no cover (numba)
    """Step 2 of the module doc for one pair (i, j), added into ``seen`` / ``disagree (H, W)
    int32``: at every ``overlap`` pixel of view i, view j's range ``lo, hi (h, w, 3)`` looked up
    bilinearly at ``coords`` (border replicated, as ``sampling.bilinear(border="replicate")``)
    and the squared distance of ``mine (H, W, 3)`` to it compared with ``thr2``, in float64. One
    pass; the numpy version it replaced (gather, two lookups, temporaries; float32) cost 3.4 s of
    a 512-px run's 6.7, and gave the same regions on that run (a count can differ only where
    the distance is within float32 rounding of the threshold)."""
    H, W = overlap.shape
    h, w = lo.shape[0], lo.shape[1]
    for y in range(H):
        for x in range(W):
            if not overlap[y, x]:
                continue
            cx = np.float64(coords[y, x, 0])
            cy = np.float64(coords[y, x, 1])
            x0 = min(max(int(np.floor(cx)), 0), w - 2)
            y0 = min(max(int(np.floor(cy)), 0), h - 2)
            fx = min(max(cx - x0, 0.0), 1.0)
            fy = min(max(cy - y0, 0.0), 1.0)
            d2 = 0.0
            for c in range(3):
                a = (lo[y0, x0, c] * (1 - fx) + lo[y0, x0 + 1, c] * fx) * (1 - fy) \
                    + (lo[y0 + 1, x0, c] * (1 - fx) + lo[y0 + 1, x0 + 1, c] * fx) * fy
                b = (hi[y0, x0, c] * (1 - fx) + hi[y0, x0 + 1, c] * fx) * (1 - fy) \
                    + (hi[y0 + 1, x0, c] * (1 - fx) + hi[y0 + 1, x0 + 1, c] * fx) * fy
                v = mine[y, x, c]
                if a > v:
                    d2 += (a - v) ** 2
                if v > b:
                    d2 += (v - b) ** 2
            seen[y, x] += 1
            if d2 > thr2:
                disagree[y, x] += 1


def inconsistent_regions(mesh: Mesh, gb: GBuffers, cameras: list[Camera], images: np.ndarray,
                         masks: np.ndarray | None = None, config: SelectConfig | None = None,
                         map_fn: Callable = map) -> RegionResult:
    """The regions of each view that the other views contradict (module doc).

    Parameters
    ----------
    mesh, gb, cameras : the mesh, the G-buffers of the k views, their cameras.
    images : (k, H, W, 3) uint8 sRGB, the views (colour-adjusted: the test compares colours).
    masks : (k, H, W) bool or None, the views' own masks (intersected with ``gb.mask``).
    config : SelectConfig (its ``region_*`` fields) or None (the defaults).
    map_fn : ``map`` (default) or a thread pool's ``map``: the views are judged one per call (the
        kernels release the GIL), with the same result.

    Returns
    -------
    RegionResult
    """
    cfg = config or SelectConfig()
    images = np.asarray(images)
    k, H, W = gb.face_id.shape
    if images.shape != (k, H, W, 3) or images.dtype != np.uint8:
        raise InputError(f"images must be ({k}, {H}, {W}, 3) uint8 sRGB, one per G-buffer view; got {images.shape} {images.dtype}")
    if len(cameras) != k:
        raise InputError(f"need one camera per view: {k} G-buffer views, {len(cameras)} cameras")
    obj = gb.mask if masks is None else (np.asarray(masks, dtype=bool) & gb.mask)
    view_gb = restrict_gbuffers(gb, obj)  # a view's own mask limits what it sees
    sigma = float(cfg.region_blur_px)
    blurred = [_blur_inside(images[v].astype(np.float32) / 255.0, obj[v], sigma) for v in range(k)]
    ranges = [_local_range(blurred[v], obj[v], int(cfg.region_tolerance_px)) for v in range(k)]
    thr2 = float(cfg.region_threshold) ** 2
    min_others, min_fraction = int(cfg.region_min_others), float(cfg.region_min_fraction)

    def judge(i: int):
        """(judged, contradicted, regions) of view i, each (H, W) bool."""
        if not obj[i].any():
            none = np.zeros((H, W), dtype=bool)
            return none, none, none
        seen = np.zeros((H, W), dtype=np.int32)
        disagree = np.zeros((H, W), dtype=np.int32)
        for j in range(k):
            if j == i:
                continue
            coords, overlap = correspondence(mesh, view_gb, cameras, i, j)
            if overlap.any():
                _count_disagreements(coords, overlap, ranges[j][0], ranges[j][1], blurred[i], thr2, seen, disagree)
        judged = seen >= min_others
        contradicted = judged & (2 * disagree > seen)
        return judged, contradicted, _clean(contradicted, judged, int(obj[i].sum()), sigma, min_fraction)

    per_view = list(map_fn(judge, range(k)))
    judged, contradicted, regions = (np.array([v[n] for v in per_view], dtype=bool).reshape(k, H, W) for n in range(3))
    return RegionResult(obj & ~regions, regions, contradicted, judged)
