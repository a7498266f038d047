"""Bake views into a UV atlas texture: one labelled view per face (the stitched texture) or the
angle-weighted mean of all views (the ``average`` baseline).

Every texel whose centre lies inside a face of the atlas (:func:`texel_points`) is mapped to its
3D point on the surface (unit frame), projected into a view and sampled bilinearly there. Pixel
samples are mask-weighted (background pixels do not blend into silhouette texels). Then:

1. texels no view sees (occluded everywhere, or outside every image) are filled from their
   nearest seen neighbours *on the surface*: a k-d tree over the seen texels' 3D points,
   augmented by their normals so the other side of a thin part is not picked; this fills
   across UV seams as well as inside islands;
2. islands are padded with a gutter of ``gutter`` texels by repeated masked dilation (each ring
   takes the mean of its already-coloured 3x3 neighbours), so bilinear and mip-mapped lookups
   at island borders do not fetch background;
3. the rest of the texture (beyond the gutter) is filled by a masked pull-push, a smooth
   extension of the island colours, so coarse mip levels do not darken either.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..cameras import Camera
from ..correspond import DEPTH_TOLERANCE, visible_in
from ..errors import InputError
from ..mesh import Mesh
from ..render import GBuffers, subset_gbuffers
from ..sampling import remap_points
from .atlas import Atlas, rasterize_uv

ColorFn = Callable[[int, np.ndarray, np.ndarray], np.ndarray]
WarpFn = Callable[[int, np.ndarray], np.ndarray]

# Weight of the normal in the 6-D (point, normal) k-d tree that fills unseen texels: an opposite
# normal adds 2 * this to the distance, more than the thickness of thin parts in the unit frame.
_FILL_NORMAL_WEIGHT = 0.1
_FILL_NEIGHBOURS = 4


@dataclass(frozen=True, eq=False)
class TexelPoints:
    """The texels of an atlas texture that lie on the surface.

    Attributes
    ----------
    size : int
        Texture side ``T`` (texels).
    rows, cols : (N,) int64
        Texel of each surface sample (row 0 is the top of the image, ``v = 1``).
    face : (N,) int64
        Atlas (= mesh) face the texel centre lies in.
    bary : (N, 3) float64
        Barycentrics of the texel centre in that face.
    points : (N, 3) float64
        3D point of the texel centre, in the atlas vertices' frame (input coordinates unless
        ``to_unit`` was given).
    """

    size: int
    rows: np.ndarray
    cols: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    points: np.ndarray

    @property
    def n(self) -> int:
        return int(len(self.face))

    def mask(self) -> np.ndarray:
        """(T, T) bool coverage of the texture."""
        m = np.zeros((self.size, self.size), dtype=bool)
        m[self.rows, self.cols] = True
        return m


@dataclass(frozen=True, eq=False)
class BakeResult:
    """A baked texture and what went into it.

    Attributes
    ----------
    texture : (T, T, 3) uint8 sRGB
        The texture, islands padded and the background filled.
    coverage_mask : (T, T) bool
        Texels whose centre lies on the surface (inside a face of the atlas).
    n_unseen_texels : int
        Covered texels no view saw, filled from their neighbours on the surface.
    n_texels : int
        Covered texels (``coverage_mask.sum()``).
    label_texel_counts : (k,) int64
        Texels sampled from each view (for ``bake_texture``, including fallbacks; for
        ``average_texture``, texels each view contributed to).
    n_fallback_texels : int
        Texels whose face's labelled view did not see them (or whose face had no label) and
        that were sampled from another view.
    seconds : float
        Wall time of the bake.
    """

    texture: np.ndarray
    coverage_mask: np.ndarray
    n_unseen_texels: int
    n_texels: int
    label_texel_counts: np.ndarray
    n_fallback_texels: int
    seconds: float


def texel_points(atlas: Atlas, size: int, to_unit: np.ndarray | None = None) -> TexelPoints:
    """Texel -> (face, barycentric, 3D point) for every texel centre on the surface of ``atlas``.

    Texel ``(r, c)`` has its centre at ``u = (c + 0.5) / size``, ``v = 1 - (r + 0.5) / size``.
    Where UV triangles touch or overlap, a texel belongs to the last face containing it.

    Parameters
    ----------
    to_unit : (4, 4) float64, optional
        Similarity applied to the points (``mesh.to_unit`` gives unit-frame points).
    """
    size = _check_size(size)
    tri = atlas.uv[atlas.faces]
    face, bary, rows, cols = rasterize_uv(tri, size, size, eps=1e-9)
    # one sample per texel: keep the last face that covers it (deterministic)
    key = rows * size + cols
    rev = len(key) - 1 - np.unique(key[::-1], return_index=True)[1]
    rev.sort()
    face, bary, rows, cols = face[rev], bary[rev], rows[rev], cols[rev]
    V = atlas.vertices
    if to_unit is not None:
        T = np.asarray(to_unit, dtype=np.float64)
        V = V @ T[:3, :3].T + T[:3, 3]
    pts = np.einsum("nk,nkc->nc", bary, V[atlas.faces[face]])
    return TexelPoints(size, rows, cols, face, bary, pts)


def bake_texture(
    mesh: Mesh,
    atlas: Atlas,
    cameras: list[Camera],
    views: np.ndarray,
    gbuffers: GBuffers,
    labels: np.ndarray,
    size: int = 1024,
    gutter: int = 4,
    color_fn: ColorFn | None = None,
    warp_fn: WarpFn | None = None,
    depth_tol: float = DEPTH_TOLERANCE,
    corner_offsets: np.ndarray | None = None,
    blend_sigma: float | None = None,
    blend_views: np.ndarray | None = None,
) -> BakeResult:
    """Bake one view per face into the atlas texture.

    Parameters
    ----------
    mesh
        The mesh (its ``to_unit`` places the atlas in the cameras' unit frame).
    atlas
        UV atlas of ``mesh`` (same face order).
    cameras
        The ``k`` cameras of ``views`` (unit frame, OpenCV).
    views : (k, H, W, 3) uint8 sRGB
        Images of ``cameras``.
    gbuffers
        G-buffers of ``cameras`` (depth and mask are used for occlusion tests).
    labels : (F,) int
        View index per face, ``-1`` for none.
    size
        Texture side ``T`` in texels.
    gutter
        Texels of island padding.
    color_fn
        ``color_fn(view_index, xy (N, 2) float64, rgb (N, 3) float32 sRGB in [0, 1]) -> rgb``,
        applied to each view's samples (colour correction of Stage III a); identity by default.
    warp_fn
        ``warp_fn(view_index, xy (N, 2) float64) -> xy (N, 2)``: where in the view image to
        sample a point that projects to ``xy`` (the FFD warp of Stage III c); identity by
        default. The occlusion test uses the unwarped projection.
    depth_tol
        Depth-test tolerance in unit-frame units.
    corner_offsets : (F, 3, 3) float32, optional
        Additive colour per face corner (sRGB in [0, 1] units, e.g. seam leveling's
        ``LevelingResult.corner_offsets``), interpolated with barycentrics over each face and
        added to the texels sampled from the face's own labelled view.
    blend_sigma : float or None
        None: every texel is its labelled view's sample. A float: the label anchors a blend,
        see :func:`anchored_blend` (``bake.blend_sigma``).
    blend_views : (m,) int or None
        The views the blend may use (indices into ``views``; None: all): those whose colours
        were adjusted and aligned with the labelled ones.

    Returns
    -------
    BakeResult
        A texel whose labelled view does not see it (depth test, facing, inside the image), or
        whose face has no label, is sampled from the view that sees it with the largest cosine
        between the face normal and the direction to the camera; a texel no view sees is
        filled from its surface neighbours and counted in ``n_unseen_texels``.
    """
    t0 = time.perf_counter()
    k, tp, normals, sampler, gutter = _setup(mesh, atlas, cameras, views, gbuffers, size, gutter, color_fn, warp_fn,
                                             depth_tol)
    labels = _check_labels(labels, atlas.n_faces, k)
    N = tp.n
    lab = labels[tp.face].astype(np.int64)
    colors, done, source = _sample_labelled(sampler, tp, normals, lab)
    # texels their labelled view does not see: the view that sees them best
    n_fallback = _sample_fallback(sampler, cameras, tp, normals, k, colors, done, source)
    if corner_offsets is not None:
        _add_corner_offsets(corner_offsets, atlas.n_faces, tp, source, lab, colors)
    if blend_sigma is not None:
        _blend_own(sampler, cameras, tp, normals, k, source, lab, colors, blend_sigma, blend_views)
    counts = np.bincount(source[source >= 0], minlength=k).astype(np.int64)
    texture, n_unseen = _finish(tp, colors, done, normals, gutter)
    return BakeResult(texture, tp.mask(), n_unseen, N, counts, n_fallback, time.perf_counter() - t0)


def _check_labels(labels, n_faces: int, k: int) -> np.ndarray:
    """``labels`` as an ``(F,)`` integer array with entries in [-1, k); ``InputError`` else."""
    labels = np.asarray(labels)
    if labels.shape != (n_faces,) or labels.dtype.kind not in "iu":
        raise InputError(f"labels must be an integer array of shape ({n_faces},), got {labels.dtype} {labels.shape}")
    if labels.size and (labels.min() < -1 or labels.max() >= k):
        raise InputError(f"labels must be in [-1, {k - 1}] (view indices or -1), got range [{labels.min()}, {labels.max()}]")
    return labels


def _sample_labelled(sampler: "_ViewSampler", tp: TexelPoints, normals: np.ndarray, lab: np.ndarray):
    """Each texel sampled from its face's labelled view ``lab`` ((N,) int64, -1 none) where that
    view sees it: ``colors`` (N, 3) float32 sRGB in [0, 1], ``done`` (N,) bool and ``source``
    (N,) int64 (the view sampled, -1 none)."""
    N = tp.n
    colors = np.zeros((N, 3), dtype=np.float32)
    done = np.zeros(N, dtype=bool)
    source = np.full(N, -1, dtype=np.int64)
    for v in np.unique(lab[lab >= 0]):
        idx = np.flatnonzero(lab == v)
        vis, rgb = sampler.sample(int(v), tp.points[idx], normals[idx])
        colors[idx[vis]] = rgb
        done[idx[vis]] = True
        source[idx[vis]] = v
    return colors, done, source


def _sample_fallback(sampler: "_ViewSampler", cameras, tp: TexelPoints, normals: np.ndarray, k: int,
                     colors: np.ndarray, done: np.ndarray, source: np.ndarray) -> int:
    """Sample each texel not yet ``done`` from the view that sees it with the largest cosine
    between the face normal and the direction to the camera; updates ``colors`` (N, 3)
    float32, ``done`` (N,) bool and ``source`` (N,) int64 in place and returns how many."""
    rest = np.flatnonzero(~done)
    n_fallback = 0
    if len(rest):
        best_cos = np.full(len(rest), -np.inf)
        best_view = np.full(len(rest), -1, dtype=np.int64)
        for v in range(k):
            _, vis = sampler.visible(v, tp.points[rest], normals[rest])
            c = _cos_to_camera(cameras[v], tp.points[rest], normals[rest])
            better = vis & (c > best_cos)
            best_cos[better] = c[better]
            best_view[better] = v
        for v in np.unique(best_view[best_view >= 0]):
            sel = rest[best_view == v]
            vis, rgb = sampler.sample(int(v), tp.points[sel], normals[sel], check=False)
            colors[sel] = rgb
            done[sel] = True
            source[sel] = v
        n_fallback = int((best_view >= 0).sum())
    return n_fallback


def _add_corner_offsets(corner_offsets, n_faces: int, tp: TexelPoints, source: np.ndarray, lab: np.ndarray,
                        colors: np.ndarray) -> None:
    """Add the barycentric interpolation of ``corner_offsets`` ((F, 3, 3) float32) to the texels
    sampled from their own labelled view, clipped to [0, 1] (``colors`` (N, 3) float32, in
    place)."""
    off = np.asarray(corner_offsets, dtype=np.float32)
    if off.shape != (n_faces, 3, 3):
        raise InputError(f"corner_offsets must have shape ({n_faces}, 3, 3), got {off.shape}")
    own = np.flatnonzero(source == lab)
    colors[own] = np.clip(colors[own] + np.einsum("nk,nkc->nc", tp.bary[own], off[tp.face[own]]), 0.0, 1.0)


def _blend_own(sampler: "_ViewSampler", cameras, tp: TexelPoints, normals: np.ndarray, k: int, source: np.ndarray,
               lab: np.ndarray, colors: np.ndarray, blend_sigma, blend_views) -> None:
    """Replace the texels sampled from their own labelled view by :func:`anchored_blend` over
    ``blend_views`` ((m,) int or None: all k views); ``colors`` (N, 3) float32, in place."""
    if not np.isfinite(blend_sigma) or blend_sigma <= 0:
        raise InputError(f"blend_sigma must be a number > 0 or None, got {blend_sigma!r}")
    use = np.arange(k) if blend_views is None else np.asarray(blend_views, dtype=np.int64).reshape(-1)
    if use.size and (use.min() < 0 or use.max() >= k):
        raise InputError(f"blend_views must index the {k} views, got {use.tolist()}")
    own = np.flatnonzero(source == lab)
    colors[own] = anchored_blend(sampler, cameras, tp.points[own], normals[own], lab[own], colors[own], use,
                                 float(blend_sigma))


def anchored_blend(sampler, cameras, points, normals, label, anchor, views_idx, sigma: float,
                   power: float = 2.0) -> np.ndarray:
    """Colours of texels anchored at their labelled view's sample ``anchor (N, 3)``: the weighted
    mean over the labelled view and every view of ``views_idx`` that sees the texel, with weight
    ``cos(theta) ** power * exp(-d^2 / (2 sigma^2))``, ``d`` the RMS over channels of the
    view's difference to the anchor (sRGB in [0, 1]; the labelled view has d = 0).

    Not in the paper, which bakes each face from its label alone. Views that agree with the label
    (after the colour adjustment and the warp) average out what each still carries of its own
    drift, gain and resampling; views that disagree (changed content, a residual misalignment at
    an edge) get weight ~0, so the label's choice still decides, and the seams between labels
    blend the same views on both sides."""
    acc = np.zeros((len(anchor), 3), dtype=np.float64)
    wsum = np.zeros(len(anchor), dtype=np.float64)
    for v in np.unique(label):
        m = label == v
        w = np.clip(_cos_to_camera(cameras[int(v)], points[m], normals[m]), 0.0, 1.0) ** power + 1e-12
        acc[m] = w[:, None] * anchor[m]
        wsum[m] = w
    inv = 1.0 / (2.0 * sigma * sigma)
    for v in views_idx:
        other = np.flatnonzero(label != v)
        if not len(other):
            continue
        vis, rgb = sampler.sample(int(v), points[other], normals[other])
        idx = other[vis]
        if not len(idx):
            continue
        d2 = ((rgb - anchor[idx]) ** 2).mean(axis=1)
        w = np.clip(_cos_to_camera(cameras[int(v)], points[idx], normals[idx]), 0.0, 1.0) ** power * np.exp(-d2 * inv)
        acc[idx] += w[:, None] * rgb
        wsum[idx] += w
    return (acc / wsum[:, None]).astype(np.float32)


def average_texture(
    mesh: Mesh,
    atlas: Atlas,
    cameras: list[Camera],
    views: np.ndarray,
    gbuffers: GBuffers,
    size: int = 1024,
    gutter: int = 4,
    color_fn: ColorFn | None = None,
    warp_fn: WarpFn | None = None,
    depth_tol: float = DEPTH_TOLERANCE,
    power: float = 2.0,
) -> BakeResult:
    """The ``average`` baseline: every texel is the weighted mean over all views that see it.

    The weight of a view is ``cos(theta) ** power`` (``power=2`` by default), with ``theta``
    the angle between the face normal and the direction from the point to the camera, so
    grazing views count little. The mean is taken on sRGB values in ``[0, 1]`` (what the
    paper's baseline blends). Unseen texels, gutter and background are filled as in
    :func:`bake_texture`; ``label_texel_counts`` counts the texels each view contributed to.
    """
    t0 = time.perf_counter()
    if not np.isfinite(power) or power < 0:
        raise InputError(f"power must be a finite number >= 0, got {power!r}")
    k, tp, normals, sampler, gutter = _setup(mesh, atlas, cameras, views, gbuffers, size, gutter, color_fn, warp_fn,
                                             depth_tol)
    N = tp.n
    acc = np.zeros((N, 3), dtype=np.float64)
    wsum = np.zeros(N, dtype=np.float64)
    counts = np.zeros(k, dtype=np.int64)
    for v in range(k):
        vis, rgb = sampler.sample(v, tp.points, normals)
        if not vis.any():
            continue
        c = np.clip(_cos_to_camera(cameras[v], tp.points[vis], normals[vis]), 0.0, 1.0)
        w = c**power + 1e-12
        acc[vis] += w[:, None] * rgb
        wsum[vis] += w
        counts[v] = int(vis.sum())
    done = wsum > 0
    colors = np.zeros((N, 3), dtype=np.float32)
    colors[done] = (acc[done] / wsum[done, None]).astype(np.float32)
    texture, n_unseen = _finish(tp, colors, done, normals, gutter)
    return BakeResult(texture, tp.mask(), n_unseen, N, counts, 0, time.perf_counter() - t0)


class _ViewSampler:
    """Visibility tests and mask-weighted bilinear samples of the views, hooks applied."""

    def __init__(self, cameras, views, gbuffers, color_fn, warp_fn, depth_tol):
        self.cameras = cameras
        self.views = views
        self.gb = gbuffers
        self.color_fn = color_fn
        self.warp_fn = warp_fn
        self.tol = depth_tol
        self._premult: dict[int, np.ndarray] = {}

    def visible(self, v: int, pts: np.ndarray, nrm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return visible_in(pts, nrm, self.cameras[v], self.gb.depth[v], self.gb.mask[v], self.tol)

    def _image(self, v: int) -> np.ndarray:
        img = self._premult.get(v)
        if img is None:
            m = self.gb.mask[v].astype(np.float32)[..., None]
            img = np.concatenate([self.views[v].astype(np.float32) / 255.0 * m, m], axis=2)
            self._premult[v] = img
        return img

    def sample(self, v: int, pts: np.ndarray, nrm: np.ndarray, check: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``visible (N,) bool`` and ``rgb (n_visible, 3) float32`` sRGB in [0, 1]."""
        import cv2

        if check:
            uv, vis = self.visible(v, pts, nrm)
        else:
            uv, _ = self.cameras[v].project(pts)
            vis = np.ones(len(pts), dtype=bool)
        xy = uv[vis]
        if len(xy) == 0:
            return vis, np.zeros((0, 3), dtype=np.float32)
        if self.warp_fn is not None:
            xy = np.asarray(self.warp_fn(v, xy), dtype=np.float64)
            if xy.shape != (int(vis.sum()), 2):
                raise InputError(f"warp_fn must return xy of shape ({int(vis.sum())}, 2), got {xy.shape}")
        s = remap_points(self._image(v), xy[:, 0], xy[:, 1], cv2.BORDER_CONSTANT)
        a = s[:, 3:4]
        # mask-weighted bilinear: background never blends in; a warp that lands fully on
        # background falls back to the nearest pixel's colour
        rgb = np.where(a > 1e-6, s[:, :3] / np.maximum(a, 1e-6), 0.0).astype(np.float32)
        lost = a[:, 0] <= 1e-6
        if lost.any():
            H, W = self.views[v].shape[:2]
            xi = np.clip(np.round(xy[lost, 0]), 0, W - 1).astype(np.int64)
            yi = np.clip(np.round(xy[lost, 1]), 0, H - 1).astype(np.int64)
            rgb[lost] = self.views[v][yi, xi].astype(np.float32) / 255.0
        if self.color_fn is not None:
            out = np.asarray(self.color_fn(v, xy, rgb), dtype=np.float32)
            if out.shape != rgb.shape:
                raise InputError(f"color_fn must return rgb of shape {rgb.shape}, got {out.shape}")
            rgb = out
        return vis, np.clip(rgb, 0.0, 1.0)


def _setup(mesh, atlas, cameras, views, gbuffers, size, gutter, color_fn, warp_fn, depth_tol):
    """Checked inputs of a bake: view count, texel points, their unit-frame normals, the sampler,
    and the gutter."""
    size = _check_size(size)
    gutter = _check_gutter(gutter)
    k = _check_views(mesh, atlas, cameras, views, gbuffers)
    tp = texel_points(atlas, size, mesh.to_unit)
    normals = _face_normals_unit(mesh, atlas)[tp.face]
    return k, tp, normals, _ViewSampler(cameras, views, gbuffers, color_fn, warp_fn, depth_tol), gutter


def _finish(tp: TexelPoints, colors: np.ndarray, done: np.ndarray, normals: np.ndarray, gutter: int) -> tuple[np.ndarray, int]:
    """Fill unseen texels, pad the islands, fill the background; (T, T, 3) uint8 and n unseen."""
    T = tp.size
    unseen = np.flatnonzero(~done)
    n_unseen = int(len(unseen))
    colors = colors.copy()
    if n_unseen:
        seen = np.flatnonzero(done)
        if len(seen) == 0:
            colors[unseen] = 0.5  # nothing seen at all: neutral grey
        else:
            colors[unseen] = _surface_fill(tp.points, normals, colors, seen, unseen)
    img = np.zeros((T, T, 3), dtype=np.float32)
    img[tp.rows, tp.cols] = colors
    known = tp.mask()
    img, known = _dilate(img, known, gutter)
    img = _pull_push(img, known)
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8), n_unseen


def _surface_fill(points, normals, colors, seen, unseen) -> np.ndarray:
    """Colours of ``unseen`` texels as the inverse-distance mean of their nearest seen texels in
    (point, normal) space: neighbours on the surface, across UV seams."""
    from scipy.spatial import cKDTree

    feat = np.concatenate([points, _FILL_NORMAL_WEIGHT * normals], axis=1)
    tree = cKDTree(feat[seen])
    kk = min(_FILL_NEIGHBOURS, len(seen))
    d, j = tree.query(feat[unseen], k=kk)
    if kk == 1:
        d, j = d[:, None], j[:, None]
    w = 1.0 / np.maximum(d, 1e-9)
    w /= w.sum(1, keepdims=True)
    return np.einsum("nk,nkc->nc", w, colors[seen][j]).astype(np.float32)


def _dilate(img: np.ndarray, known: np.ndarray, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """Grow the known region by ``rings`` texels; each new texel is the mean of its known 3x3
    neighbours."""
    import cv2

    img = img.copy()
    known = known.copy()
    kernel = np.ones((3, 3), np.float32)
    for _ in range(rings):
        k = known.astype(np.float32)
        s = cv2.filter2D(img * k[..., None], -1, kernel, borderType=cv2.BORDER_CONSTANT)
        c = cv2.filter2D(k, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        new = (~known) & (c > 0.5)
        if not new.any():
            break
        img[new] = s[new] / c[new][:, None]
        known |= new
    return img, known


def _pull_push(img: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill the unknown texels with a smooth extension of the known ones (masked pull-push:
    2x2 weighted means down to 1x1, then coarse values pushed into the holes going up)."""
    if known.all() or not known.any():
        return img
    levels = [(img * known[..., None], known.astype(np.float32))]
    while max(levels[-1][1].shape) > 1:
        c, w = levels[-1]
        H, W = w.shape
        ph, pw = H % 2, W % 2
        c = np.pad(c, ((0, ph), (0, pw), (0, 0)))
        w = np.pad(w, ((0, ph), (0, pw)))
        cs = c[0::2, 0::2] + c[1::2, 0::2] + c[0::2, 1::2] + c[1::2, 1::2]
        ws = w[0::2, 0::2] + w[1::2, 0::2] + w[0::2, 1::2] + w[1::2, 1::2]
        # normalize to a weight in [0, 1] so each level is a premultiplied image
        wn = np.minimum(ws, 1.0)
        cn = np.where(ws[..., None] > 0, cs / np.maximum(ws, 1e-12)[..., None] * wn[..., None], 0.0)
        levels.append((cn, wn))
    c, w = levels[-1]
    col = np.where(w[..., None] > 0, c / np.maximum(w, 1e-12)[..., None], 0.0)
    for c, w in reversed(levels[:-1]):
        H, W = w.shape
        up = np.repeat(np.repeat(col, 2, axis=0), 2, axis=1)[:H, :W]
        col = c + (1.0 - w)[..., None] * up  # premultiplied over the coarser estimate
    out = img.copy()
    out[~known] = col[~known]
    return out.astype(np.float32)


def _face_normals_unit(mesh: Mesh, atlas: Atlas) -> np.ndarray:
    T = mesh.to_unit
    V = atlas.vertices @ T[:3, :3].T + T[:3, 3]
    tri = V[atlas.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def _cos_to_camera(cam: Camera, pts: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    d = cam.center[None] - pts
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-30)
    return np.einsum("ij,ij->i", nrm, d)


def _check_size(size) -> int:
    if not isinstance(size, (int, np.integer)) or isinstance(size, bool) or not (8 <= size <= 16384):
        raise InputError(f"texture size must be an integer in [8, 16384] texels, got {size!r}")
    return int(size)


def _check_gutter(gutter) -> int:
    if not isinstance(gutter, (int, np.integer)) or isinstance(gutter, bool) or gutter < 0:
        raise InputError(f"gutter must be an integer >= 0 texels, got {gutter!r}")
    return int(gutter)


def _check_views(mesh: Mesh, atlas: Atlas, cameras, views, gbuffers) -> int:
    if atlas.n_faces != mesh.n_faces:
        raise InputError(f"atlas has {atlas.n_faces} faces but the mesh has {mesh.n_faces}; build the atlas from this mesh")
    k = len(cameras)
    if k == 0:
        raise InputError("no cameras given; expected at least one view")
    views = np.asarray(views)
    if views.ndim != 4 or views.shape[0] != k or views.shape[3] != 3 or views.dtype != np.uint8:
        raise InputError(f"views must be ({k}, H, W, 3) uint8 sRGB for {k} cameras, got {views.dtype} {views.shape}")
    if gbuffers.depth.shape != views.shape[:3]:
        raise InputError(f"gbuffers must match the views: depth {gbuffers.depth.shape} vs views {views.shape[:3]}")
    for c in cameras:
        if (c.height, c.width) != views.shape[1:3]:
            raise InputError(f"camera {c.name!r} is {c.width}x{c.height} but views are {views.shape[2]}x{views.shape[1]}")
    return k


def displacement_warp(displacements: dict[int, np.ndarray]) -> WarpFn:
    """A ``warp_fn`` for :func:`bake_texture` from dense displacement fields: view ``v``'s point
    projecting to ``xy`` is sampled at ``xy + disp_v(xy)`` (bilinear lookup of the field, edges
    replicated), the views not in ``displacements`` at ``xy``. ``disp_v (H, W, 2)`` holds
    ``D_v(p) - p`` at the pixel centres ``p`` (the joint warp's ``displacement``), so sampling
    the unwarped image through it equals sampling the warped image ``I_v(D_v(p))``, with one
    bilinear resampling instead of two."""
    import cv2

    fields = {}
    for v, d in displacements.items():
        d = np.asarray(d, dtype=np.float32)
        if d.ndim != 3 or d.shape[2] != 2 or not np.isfinite(d).all():
            raise InputError(f"displacement of view {v} must be a finite (H, W, 2) field, got {d.shape}")
        fields[int(v)] = np.ascontiguousarray(d)

    def warp(v: int, xy: np.ndarray) -> np.ndarray:
        d = fields.get(int(v))
        if d is None or len(xy) == 0:
            return xy
        return xy + remap_points(d, xy[:, 0], xy[:, 1], cv2.BORDER_REPLICATE).astype(np.float64)

    return warp


def bake(method: str, mesh: Mesh, atlas: Atlas, cameras: list[Camera], views: np.ndarray, gbuffers: GBuffers,
         labels: np.ndarray, selected: np.ndarray | None = None, size: int = 1024, gutter: int = 4,
         seam_leveling: bool = False, blend_sigma: float | None = None, warp_fn: WarpFn | None = None,
         leveling_views: np.ndarray | None = None) -> tuple[BakeResult, dict]:
    """The texture of ``method`` from its per-face ``labels``, one entry point for every method.

    ``average`` blends the ``selected`` views (indices into ``views``; None: all) with
    :func:`average_texture` and ignores the labels; every other method bakes each face from its
    labelled view with :func:`bake_texture`, after MVS-Texturing's global seam leveling when
    ``seam_leveling`` (``bake.seam_leveling``: on for 'mvs', off for 'full' by default).
    ``warp_fn`` (see :func:`bake_texture`) moves where each view is sampled; the leveling then
    measures its seams on ``leveling_views`` (the views as the warp shows them; default ``views``).
    Returns the result and small JSON-able facts (seam jumps before/after the leveling).
    """
    attrs: dict = {}
    if method == "average":
        sel = np.arange(len(views)) if selected is None else np.asarray(selected, dtype=np.int64).reshape(-1)
        return average_texture(mesh, atlas, [cameras[i] for i in sel], views[sel], subset_gbuffers(gbuffers, sel),
                               size=size, gutter=gutter), attrs
    offsets = None
    if seam_leveling:
        from consistentex.stitch.leveling import seam_leveling as level

        lev = level(mesh, labels, cameras, views if leveling_views is None else leveling_views, gbuffers)
        offsets = lev.corner_offsets
        attrs.update(seam_jump_before=float(lev.seam_jump_before), seam_jump_after=float(lev.seam_jump_after))
    res = bake_texture(mesh, atlas, cameras, views, gbuffers, labels, size=size, gutter=gutter, corner_offsets=offsets,
                       blend_sigma=blend_sigma, blend_views=selected, warp_fn=warp_fn)
    return res, attrs
