"""Stage III a: colour adjustment of the selected views on an FFD lattice (paper Sec. 3.3).

Model (paper, "Color adjustment"). Per view ``i`` and channel ``x``, with ``B(p)`` the cubic
B-spline (FFD) weights of pixel ``p`` on an ``L x L`` control lattice spanning the image::

    Î_i(p) = B(p) c1 + I_i(p) B(p) (1 - c0 - c1)  =  I_i(p) + (1 - I_i(p)) B(p) c1 - I_i(p) B(p) c0

``c1`` pulls the colour towards white and ``c0`` towards black; ``c0 = c1 = 0`` is the identity.
Constraints (paper): ``0 <= c0``, ``0 <= c1``, ``c0 + c1 <= 1`` (so ``Î`` stays in [0, 1]) and the
controls whose support holds no foreground pixel (the paper's ``M_i``) fixed at 0.

**Substitution: expanded bounds** (``ColorConfig.expand``, default 0.5; 0 is the paper's).
Per pixel the model is the affine map ``Î = gain I + offset`` with ``gain = 1 - B(c0 + c1)``
and ``offset = B c1``; the paper's bounds make ``gain <= 1`` and ``offset >= 0``, so the model can
only compress contrast: a view lit darker than its neighbours is brightened towards white, never
by a gain, and the fidelity term prices darkening (``c0``) and brightening (``c1 / (1 - I)``)
unequally, which tilts the consensus dark. Here the bounds are ``c0, c1 >= -expand``,
``c0 + c1 <= 1``: gains up to ``1 + 2 expand``, negative offsets, the same price for a gain
``1 + e`` as for ``1 - e``, and the adjusted colour clipped to [0, 1]. Still a convex QP over a
triangle per control (shifted and scaled), solved and tested against cvxpy as before. Measured
(per-view PSNR of the adjusted views against their clean renders, spot at 512 px, illumination
alone, 24 views): 29.63 dB with the paper's bounds, 31.99 with ``expand`` 0.25 or 0.5 (the bound
is never reached), overlap residual 8.9 -> 5.8; the duck 32.48 -> 33.98; end to end in
``ColorConfig.expand``'s description.

Objective, per channel (the channels are independent problems, solved together)::

    E = sum_{(i,j)} sum_{p in O_ij} w_p (Î_i(p) - Î_j(g(p)))^2 / sum w_p
        + (mu / n_a) sum_i (c0_i^T L c0_i + c1_i^T L c1_i)
        + (mu1 / n_a) sum_i (|c0_i|^2 + |c1_i|^2)

over the ordered overlapping pairs (both directions of every pair of
:func:`~consistentex.align.pairs.overlapping_pairs`), ``g = correspondence(mesh, gb, cams, i, j)``
and ``O_ij`` the pixels of :func:`~consistentex.align.pairs.pair_mask` (well inside both
silhouettes, times the focus mask) on a grid of step ``stride``; ``n_a`` is the number of
active controls, so the weights do not depend on the resolution, the stride or the number of
views. ``w_p = 1 / (1 + (|grad I_i(p)|^2 + |grad I_j(g(p))|^2) / edge_gradient^2)`` (fixed
before solving, so the problem stays a QP): see below.

**The trivial minimiser and the fidelity term.** As printed, the QP is minimised by
``c0 + c1 = 1`` with a constant ``c1``: every view becomes one flat colour and both printed
terms vanish. With its bounds the paper's model also can only *compress* contrast (it maps ``[0, 1]`` onto
``[B c1, 1 - B c0]``), so any pull towards agreement is a pull towards grey. We exclude it the
way the paper's own warp objective (its Eq. with ``mu1 |c - c^(0)|^2``) does: a fidelity term
``mu1 |c|^2`` towards the identity ``c = 0``. It makes the problem strictly convex (one
minimiser), fixes the global ambiguity (all views brightened or darkened together costs
fidelity and gains nothing), and prefers the smallest adjustment that reconciles the views.
The benchmark (``benchmarks/bench_color.py``) measures the contrast kept (per-view standard
deviation of the adjusted foreground over that of the input and of the clean view).

**Where the paper is silent** (choices made here):

* the lattice: uniform cubic B-spline, control ``m`` at ``x = (m - 1)(W - 1)/(L - 3)`` so that
  the ``L - 3`` spans cover the image exactly (one control beyond each border, as in Rueckert's
  FFD); :func:`ffd_basis`;
* ``L`` is the 4-neighbour graph Laplacian of the lattice *restricted to the active controls*
  (inactive ones influence no foreground pixel; coupling to them would only act as an extra
  pull to 0 along the silhouette);
* ``Î_j(g(p))`` is evaluated as the model applied to the bilinear colour of view ``j`` at
  ``g(p)`` with ``B(g(p))`` (the B-spline varies over ``W / (L - 3)`` pixels, so this differs
  from the bilinear lookup of ``Î_j`` by far less than one grey level);
* sample weights ``w_p`` (``edge_gradient``; None gives the paper's plain sum). On clean,
  consistent renders the plain sum is dominated by edges, where texture sampling and any
  misregistration leave large residuals; since the model can shrink those only by compressing
  contrast, the unweighted solution greyed clean views (spot, 10 views at 128 px: contrast 0.92
  of the input, overlap residual 5.09 -> 5.70). A heteroscedastic noise model (residual variance
  grows with the local gradient times a misalignment) down-weights them: the same views then
  stay unchanged (contrast 0.998-1.000, residual 5.09 -> 5.09) and illumination fields are removed as
  well as before;
* colour space: ``sRGB`` (default) or ``linear`` (the model and the residuals in linear light,
  sRGB transfer function); the benchmark compares the two;
* ``mu = 1``, ``mu1 = 0.05``: not given in the paper; chosen on the benchmark (smaller ``mu1``
  agrees better and compresses contrast more: spot, severity 0.3, 256 px: mu1 0.01 -> RMSE 5.6,
  contrast 0.85; 0.05 -> 7.3, 0.90; 0.2 -> 8.4, 0.93; RMSE before 12.9).

**Solver.** The constraints are rarely active at the optimum (none was on the demo and a
512-px case: the controls stayed within [-0.2, 0.8]), so the unconstrained quadratic is solved
first, by Jacobi-preconditioned conjugate gradients; when its minimiser is feasible it is the
QP's optimum (the KKT conditions hold with zero multipliers), found in 2-3 times fewer
Hessian products than the projected method needs (demo: 82 against 139, with a lower
objective). Otherwise (or with censored samples, whose data term is not quadratic), a
Jacobi-preconditioned accelerated projected gradient (FISTA with gradient-based adaptive
restart) starts from the projection of that minimiser. The Hessian is never formed: the data term is applied through
one sparse matrix of the samples' B-spline weights (16 per end of each residual), shared by the
three channels and by ``c0``/``c1``; the projection onto ``{c0, c1 >= -expand, c0 + c1 <= 1}`` is the
closed-form projection onto a triangle, per control. Checked against cvxpy/Clarabel in the tests.

Units: the images are ``uint8`` sRGB; inside, float ``[0, 1]``; ``residual_before`` /
``residual_after`` are mean Euclidean RGB distances in sRGB ``[0, 255]`` units, measured on
the returned ``uint8`` images over the same samples the objective uses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import scipy.sparse as sp
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from consistentex.align.pairs import ERODE_PX, _erode, overlapping_pairs
from consistentex.cameras import Camera
from consistentex.correspond import DEPTH_TOLERANCE, visible_in
from consistentex.errors import ConfigError, InputError, SolverError
from consistentex.mesh import Mesh
from consistentex.render import GBuffers, surface_points
from consistentex.sampling import bilinear
from consistentex.align.config import ColorConfig  # noqa: F401  (defined in the light config module)

__all__ = ["ColorConfig", "ColorResult", "ColorProblem", "adjust_colors", "apply_color_controls",
           "color_problem", "solve_color_problem", "color_objective", "ffd_basis", "ffd_matrix",
           "active_controls", "srgb_to_linear", "linear_to_srgb"]


@dataclass(frozen=True, eq=False)
class ColorResult:
    """Colour-adjusted views and the controls that produced them.

    Attributes
    ----------
    images : (n, H, W, 3) uint8 sRGB
        The adjusted views; pixels outside the masks are the input's, bit for bit.
    c0, c1 : (n, 3, L, L) float64
        Control weights towards black / white per view and channel (R, G, B), lattice rows = y.
    active : (n, L, L) bool
        Controls free in the QP (the others, the paper's M_i, are 0).
    residual_before, residual_after : float
        Mean Euclidean RGB distance between ``images[i](p)`` and ``images[j](g(p))`` (bilinear),
        in sRGB [0, 255] units, over the same overlap samples (input images / adjusted images).
    objective_before, objective_after : float
        The QP objective (summed over channels) at ``c = 0`` and at the solution.
    pairs : list of (i, j)
        Ordered pairs whose overlap samples entered the data term (both directions of a pair).
    samples : int
        Number of overlap samples N (all ordered pairs together).
    stride : int
        Sample grid step used, pixels.
    iterations : int
        Solver iterations.
    converged : bool
        Whether the solver met ``tol`` before ``max_iter``.
    seconds : dict
        Wall time of ``setup`` (pairs, correspondences, samples), ``solve`` and ``apply``, and ``total``.
    global_affine : (3, 2) float64
        The shared per-channel ``(gain, offset)`` (offset in working-colour units) applied after the
        controls (``ColorConfig.restore_global``; ``(1, 0)`` when off).
    """

    images: np.ndarray
    c0: np.ndarray
    c1: np.ndarray
    active: np.ndarray
    residual_before: float
    residual_after: float
    objective_before: float
    objective_after: float
    pairs: list
    samples: int
    stride: int
    iterations: int
    converged: bool
    seconds: dict = field(default_factory=dict)
    global_affine: np.ndarray = field(default_factory=lambda: np.array([[1.0, 0.0]] * 3))


# --------------------------------------------------------------------------------------------
# colour spaces


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB transfer function inverse: float sRGB in [0, 1] -> linear light in [0, 1] (same shape)."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear light in [0, 1] -> float sRGB in [0, 1] (same shape; clipped to [0, 1] first)."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def _to_work(images_u8: np.ndarray, space: str) -> np.ndarray:
    f = images_u8.astype(np.float64) / 255.0
    return srgb_to_linear(f) if space == "linear" else f


def _to_u8(work: np.ndarray, space: str) -> np.ndarray:
    f = linear_to_srgb(work) if space == "linear" else np.clip(work, 0.0, 1.0)
    return np.rint(f * 255.0).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# the cubic B-spline lattice


def ffd_basis(pos: np.ndarray, size: int, L: int) -> tuple[np.ndarray, np.ndarray]:
    """Uniform cubic B-spline weights of 1-D pixel positions on ``L`` controls spanning ``size`` pixels.

    Control ``m`` (0-based) sits at pixel ``(m - 1) (size - 1) / (L - 3)``: the ``L - 3`` spans
    cover ``[0, size - 1]`` and one control lies beyond each border. Positions outside
    ``[0, size - 1]`` are clamped onto it.

    Parameters
    ----------
    pos : (P,) float, pixel coordinates (pixel centres at integers).
    size : int, pixels along this axis (>= 2).
    L : int, controls along this axis (>= 4).

    Returns
    -------
    index : (P, 4) int64, the controls ``k .. k + 3`` of each position's span.
    weight : (P, 4) float64, their weights (non-negative, summing to 1).
    """
    u = np.clip(np.asarray(pos, dtype=np.float64), 0.0, size - 1) * ((L - 3) / (size - 1))
    k = np.minimum(np.floor(u).astype(np.int64), L - 4)
    t = u - k
    t2, t3 = t * t, t * t * t
    w = np.stack([(1 - t) ** 3, 3 * t3 - 6 * t2 + 4, -3 * t3 + 3 * t2 + 3 * t + 1, t3], axis=-1) / 6.0
    return k[:, None] + np.arange(4), w


def ffd_matrix(size: int, L: int) -> np.ndarray:
    """(size, L) float64: row ``x`` holds the B-spline weights of pixel ``x`` (see :func:`ffd_basis`)."""
    idx, w = ffd_basis(np.arange(size, dtype=np.float64), size, L)
    out = np.zeros((size, L))
    np.put_along_axis(out, idx, w, axis=1)
    return out


def active_controls(masks: np.ndarray, L: int) -> np.ndarray:
    """(n, L, L) bool: controls whose support holds at least one foreground pixel of ``masks (n, H, W) bool``."""
    n, H, W = masks.shape
    by = ffd_matrix(H, L) > 0
    bx = ffd_matrix(W, L) > 0
    m = masks.astype(np.float64)
    return np.stack([by.T.astype(np.float64) @ m[v] @ bx.astype(np.float64) for v in range(n)]) > 0


def _basis_2d(x: np.ndarray, y: np.ndarray, H: int, W: int, L: int, view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global control indices (P, 16) and weights (P, 16) of points (x, y) in the given views."""
    ix, wx = ffd_basis(x, W, L)
    iy, wy = ffd_basis(y, H, L)
    idx = (view[:, None, None] * (L * L) + iy[:, :, None] * L + ix[:, None, :]).reshape(len(x), 16)
    w = (wy[:, :, None] * wx[:, None, :]).reshape(len(x), 16)
    return idx, w


def _lattice_laplacian(active: np.ndarray) -> sp.csr_matrix:
    """Graph Laplacian (4-neighbour) of each view's lattice restricted to its active controls,
    block-diagonal over views: (n L^2, n L^2) csr."""
    n, L, _ = active.shape
    g = np.arange(n * L * L).reshape(n, L, L)
    a_h = active[:, :, :-1] & active[:, :, 1:]
    a_v = active[:, :-1, :] & active[:, 1:, :]
    src = np.concatenate([g[:, :, :-1][a_h], g[:, :-1, :][a_v]])
    dst = np.concatenate([g[:, :, 1:][a_h], g[:, 1:, :][a_v]])
    N = n * L * L
    A = sp.coo_matrix((np.ones(len(src)), (src, dst)), shape=(N, N))
    A = (A + A.T).tocsr()
    return (sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsr()


# --------------------------------------------------------------------------------------------
# the problem


@dataclass(frozen=True, eq=False)
class ColorProblem:
    """The assembled QP of one set of views (what :func:`solve_color_problem` solves).

    Attributes
    ----------
    shape : (n, H, W)
    L : int
    pairs : list of (i, j), the ordered pairs with samples
    view_i, view_j : (N,) int64, the two views of each sample
    p : (N, 2) float64, sample position (x, y) in view i (integer pixels)
    q : (N, 2) float64, its correspondence g(p) in view j
    t_i, t_j : (N, 3) float64, colours of view i at p and of view j at q (bilinear), in the
        working colour space, [0, 1]
    weight : (N,) float64, the samples' weights in the data term (see ColorConfig.edge_gradient)
    active : (n, L, L) bool
    stride : int
    side : (N, 3) int8 or None, which residuals ``r = Î_i - Î_j`` count (``ColorConfig.saturated``):
        0 both signs; 1 only r > 0 (view i clipped: its true colour is at least Î_i); -1 only
        r < 0 (view j clipped); 2 none (both clipped). None: all 0.
    """

    shape: tuple
    L: int
    pairs: list
    view_i: np.ndarray
    view_j: np.ndarray
    p: np.ndarray
    q: np.ndarray
    t_i: np.ndarray
    t_j: np.ndarray
    weight: np.ndarray
    active: np.ndarray
    stride: int
    side: np.ndarray | None = None

    @property
    def n_samples(self) -> int:
        return len(self.view_i)


def _check_inputs(gb: GBuffers, cameras, images, masks, focus) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(gb, GBuffers):
        raise InputError(f"gb must be GBuffers, got {type(gb).__name__}")
    n = gb.n_views
    H, W = gb.mask.shape[1:]
    if n < 2:
        raise InputError(f"colour adjustment needs at least 2 views, got {n}")
    try:
        n_cams = len(cameras)
    except TypeError:
        raise InputError(f"cameras must be a list of Camera, got {type(cameras).__name__}") from None
    if n_cams != n:
        raise InputError(f"need one camera per view: {n} G-buffer views, {n_cams} cameras")
    images = np.asarray(images)
    if images.dtype != np.uint8:
        raise InputError(f"images must be uint8 sRGB, got dtype {images.dtype}")
    if images.shape != (n, H, W, 3):
        raise InputError(f"images must be ({n}, {H}, {W}, 3) uint8 sRGB (one per G-buffer view), got {images.shape}")
    fg = gb.mask
    if masks is not None:
        masks = np.asarray(masks)
        if masks.dtype != np.bool_ or masks.shape != (n, H, W):
            raise InputError(f"masks must be ({n}, {H}, {W}) bool or None, got {masks.shape} {masks.dtype}")
        fg = fg & masks
    if focus is not None:
        if not isinstance(focus, dict):
            raise InputError(f"focus must be None or a dict {{(i, j): (H, W) bool}}, got {type(focus).__name__}")
        for key, f in focus.items():
            ok = isinstance(key, tuple) and len(key) == 2 and all(isinstance(v, (int, np.integer)) for v in key)
            if not ok or not (0 <= key[0] < n and 0 <= key[1] < n) or key[0] == key[1]:
                raise InputError(f"focus keys must be ordered pairs (i, j) of two different views in [0, {n}), got {key!r}")
            if not isinstance(f, np.ndarray) or f.dtype != np.bool_ or f.shape != (H, W):
                raise InputError(f"focus[{key}] must be a ({H}, {W}) bool array, got {getattr(f, 'shape', type(f).__name__)} {getattr(f, 'dtype', '')}")
    for name, a in (("depth", gb.depth), ("bary", gb.bary)):
        if not np.isfinite(a).all():
            raise InputError(f"G-buffer {name} holds NaN or infinite values; expected finite floats")
    return images, fg


def color_problem(mesh: Mesh, gb: GBuffers, cameras: list[Camera], images: np.ndarray, masks: np.ndarray | None = None,
                  config: ColorConfig | None = None, focus: dict | None = None) -> ColorProblem:
    """Gather the overlap samples of the colour-adjustment QP (see the module doc).

    Parameters are those of :func:`adjust_colors`. The correspondences are those of
    :func:`consistentex.correspond.correspondence` at the sampled pixels only (same depth test),
    and the samples of ordered pair (i, j) are the pixels of
    :func:`~consistentex.align.pairs.pair_mask` on the ``stride`` grid.

    Raises
    ------
    InputError
        Inconsistent shapes, wrong dtypes, fewer than 2 views, no overlapping pair.
    """
    config = _config(config)
    images, fg = _check_inputs(gb, cameras, images, masks, focus)
    n, H, W = fg.shape
    s = config.stride_for(H, W)
    pairs_u = overlapping_pairs(mesh, gb, cameras, min_fraction=config.min_overlap)
    if not pairs_u:
        raise InputError(f"no pair of the {n} views overlaps by at least min_overlap={config.min_overlap}; colour adjustment needs one")
    work = _to_work(images, config.color_space)
    eroded = np.stack([_erode(fg[v], config.erode_px) for v in range(n)])
    # view i's sampled pixels, their surface points and normals, once per view
    ys, xs = np.mgrid[0:H:s, 0:W:s]
    per_view = {}
    for v in range(n):
        sel = eroded[v][::s, ::s]
        fid = gb.face_id[v][::s, ::s]
        bary = gb.bary[v][::s, ::s]
        pts = surface_points(mesh, fid, bary)[sel]
        nrm = gb.normal[v][::s, ::s][sel].astype(np.float64)
        per_view[v] = (xs[sel], ys[sel], pts, nrm)
    focus = focus or {}
    out = {k: [] for k in ("vi", "vj", "p", "q")}
    used = []
    for a, b in pairs_u:
        for i, j in ((a, b), (b, a)):
            x, y, pts, nrm = per_view[i]
            if len(x) == 0:
                continue
            uv, vis = visible_in(pts, nrm, cameras[j], gb.depth[j], gb.mask[j], DEPTH_TOLERANCE)
            keep = vis.copy()
            qx, qy = uv[:, 0], uv[:, 1]
            # pair_mask: the correspondence lands (nearest pixel) well inside view j's foreground
            xi, yi = np.rint(qx).astype(np.int64), np.rint(qy).astype(np.int64)
            inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
            keep &= inside
            keep[keep] = eroded[j][yi[keep], xi[keep]]
            if (i, j) in focus:
                keep &= focus[(i, j)][y, x]
            if not keep.any():
                continue
            used.append((int(i), int(j)))
            k = int(keep.sum())
            out["vi"].append(np.full(k, i, np.int64))
            out["vj"].append(np.full(k, j, np.int64))
            out["p"].append(np.stack([x[keep], y[keep]], -1).astype(np.float64))
            out["q"].append(np.stack([qx[keep], qy[keep]], -1).astype(np.float64))
    if not used:
        raise InputError(f"the overlapping pairs {pairs_u} have no overlap pixels left inside both masks (stride {s}, erode_px {config.erode_px}, focus)")
    vi, vj = np.concatenate(out["vi"]), np.concatenate(out["vj"])
    p, q = np.concatenate(out["p"]), np.concatenate(out["q"])
    t_i = work[vi, p[:, 1].astype(np.int64), p[:, 0].astype(np.int64)]
    t_j = np.empty_like(t_i)
    for j in np.unique(vj):
        m = vj == j
        t_j[m] = bilinear(work[j], q[m, 0], q[m, 1], border="replicate")
    weight = np.ones(len(vi))
    if config.edge_gradient is not None:
        g2_i = np.zeros(len(vi))
        g2_j = np.zeros(len(vi))
        for v in range(n):
            mi, mj = vi == v, vj == v
            if not (mi.any() or mj.any()):
                continue
            gy, gx = np.gradient(work[v], axis=(0, 1))
            g2 = ((gx * gx + gy * gy).mean(axis=-1))[..., None]
            g2_i[mi] = g2[p[mi, 1].astype(np.int64), p[mi, 0].astype(np.int64), 0]
            g2_j[mj] = bilinear(g2, q[mj, 0], q[mj, 1], border="replicate")[:, 0]
        weight = 1.0 / (1.0 + (g2_i + g2_j) / config.edge_gradient ** 2)
    side = None if config.saturated is None else _censoring(images, vi, vj, p, q, config.saturated)
    return ColorProblem((n, H, W), config.L, used, vi, vj, p, q, t_i, t_j, weight, active_controls(fg, config.L), s, side)


def _censoring(images: np.ndarray, vi, vj, p, q, level: int) -> np.ndarray:
    """``ColorProblem.side`` (N, 3) int8: a sample's channel is clipped in view i when its pixel
    is at least ``level``, in view j when the bilinear lookup at q mixes in at least half of
    such pixels."""
    clip_i = images[vi, p[:, 1].astype(np.int64), p[:, 0].astype(np.int64)] >= level
    clip_j = np.zeros_like(clip_i)
    for j in np.unique(vj):
        m = vj == j
        frac = bilinear((images[j] >= level).astype(np.float64), q[m, 0], q[m, 1], border="replicate")
        clip_j[m] = frac >= 0.5
    side = np.zeros(clip_i.shape, np.int8)
    side[clip_i & ~clip_j] = 1
    side[clip_j & ~clip_i] = -1
    side[clip_i & clip_j] = 2
    return side


def _config(config) -> ColorConfig:
    if config is None:
        return ColorConfig()
    if isinstance(config, dict):
        return ColorConfig(**config)
    if not isinstance(config, ColorConfig):
        raise InputError(f"config must be a ColorConfig, a dict of its fields or None, got {type(config).__name__}")
    return config


class _Operator:
    """The quadratic objective of a ColorProblem, matrix-free: controls X (n L^2, 6) = [c0 RGB | c1 RGB]."""

    def __init__(self, prob: ColorProblem, config: ColorConfig):
        n, H, W = prob.shape
        L = prob.L
        N = prob.n_samples
        self.N = N
        idx_i, w_i = _basis_2d(prob.p[:, 0], prob.p[:, 1], H, W, L, prob.view_i)
        idx_j, w_j = _basis_2d(prob.q[:, 0], prob.q[:, 1], H, W, L, prob.view_j)
        nv = n * L * L
        indptr = np.arange(0, 32 * N + 1, 16)[: 2 * N + 1]
        self.S = sp.csr_matrix((np.concatenate([w_i, w_j]).ravel(), np.concatenate([idx_i, idx_j]).ravel(), indptr), shape=(2 * N, nv))
        self.t_i = np.ascontiguousarray(prob.t_i, dtype=np.float64)
        self.t_j = np.ascontiguousarray(prob.t_j, dtype=np.float64)
        self.a = self.t_i - self.t_j  # residual at c = 0
        self.w = (prob.weight / prob.weight.sum())[:, None]  # data weights, summing to 1
        # the rows of S as the fused gradient kernel reads them
        self._idx = (np.ascontiguousarray(idx_i, dtype=np.int64), np.ascontiguousarray(idx_j, dtype=np.int64))
        self._wts = (np.ascontiguousarray(w_i, dtype=np.float64), np.ascontiguousarray(w_j, dtype=np.float64))
        self._w2 = np.ascontiguousarray(2.0 * self.w[:, 0])
        self.side = (np.zeros((N, 3), np.int8) if prob.side is None
                     else np.ascontiguousarray(prob.side, dtype=np.int8).reshape(N, 3))
        act = prob.active.reshape(-1)
        self.active = act
        self.n_a = max(int(act.sum()), 1)
        self.lap = _lattice_laplacian(prob.active)
        self.w_lap = config.mu / self.n_a
        self.w_fid = config.mu1 / self.n_a
        # diagonal of the Hessian (Jacobi preconditioner)
        S2 = self.S.multiply(self.S).T.tocsr()
        wts = np.concatenate([np.hstack([self.t_i ** 2, (1 - self.t_i) ** 2]), np.hstack([self.t_j ** 2, (1 - self.t_j) ** 2])])
        d = 2.0 * (S2 @ (wts * np.vstack([self.w, self.w])))
        d += 2 * self.w_lap * self.lap.diagonal()[:, None] + 2 * self.w_fid
        d[~act] = 1.0
        self.d = d

    def residual(self, X: np.ndarray, with_constant: bool = True) -> np.ndarray:
        """(N, 3): Î_i(p) - Î_j(q) per channel."""
        U = self.S @ X
        N = self.N
        # Î_i - Î_j = a + (1 - t_i) B_i c1 - t_i B_i c0 - (1 - t_j) B_j c1 + t_j B_j c0
        r = U[:N, 3:] - self.t_i * (U[:N, 3:] + U[:N, :3]) - U[N:, 3:] + self.t_j * (U[N:, 3:] + U[N:, :3])
        return r + self.a if with_constant else r

    def censored_residual(self, X: np.ndarray) -> np.ndarray:
        """(N, 3): the residuals as the data term counts them: 0 where a clipped colour may be
        higher than what the other view asks (``side``)."""
        r = self.residual(X)
        s = self.side
        return np.where((s == 0) | ((s == 1) & (r > 0)) | ((s == -1) & (r < 0)), r, 0.0)

    def _gradient(self, X: np.ndarray, with_constant: bool) -> np.ndarray:
        """``2 S^T (w * dR/dU) r(X)`` plus the regularizers' gradients, in one pass over the
        samples (:func:`_data_gradient`; ``tests/align/test_color.py`` checks it against the
        product with the sparse S and S^T)."""
        X = np.ascontiguousarray(X, dtype=np.float64)
        g = np.zeros_like(X)
        _data_gradient(self._idx[0], self._wts[0], self._idx[1], self._wts[1], self.t_i, self.t_j, self.a,
                       bool(with_constant), self._w2, X, g, self.side)
        g += 2 * self.w_lap * (self.lap @ X) + 2 * self.w_fid * X
        g[~self.active] = 0.0
        return g

    def gradient(self, X: np.ndarray) -> np.ndarray:
        return self._gradient(X, True)

    def hessian_vec(self, X: np.ndarray) -> np.ndarray:
        """The product with the Hessian of the uncensored quadratic (an upper bound of the
        censored one's: what the step size needs)."""
        return self._gradient(X, False)

    def objective(self, X: np.ndarray) -> np.ndarray:
        """(3,) per channel."""
        r = self.censored_residual(X)
        data = (self.w * r ** 2).sum(axis=0)
        lap = (X * (self.lap @ X)).sum(axis=0)
        fid = (X ** 2).sum(axis=0)
        reg = self.w_lap * lap + self.w_fid * fid
        return data + reg[:3] + reg[3:]


@njit(cache=True)
def _data_gradient(idx_i, w_i, idx_j, w_j, t_i, t_j, a, with_constant, w2, X, g, side):  # pragma: no cover (numba)
    """Per sample n: the lattice lookups U = S X of its two views, the residual of
    :meth:`_Operator.residual` (with ``a`` when ``with_constant``, then censored by ``side`` as
    in :meth:`_Operator.censored_residual`), and its gradient scattered back through the same
    16 + 16 weights (S^T), added into ``g``."""
    N, K = idx_i.shape
    ui = np.empty(6)
    uj = np.empty(6)
    Ri = np.empty(6)
    Rj = np.empty(6)
    for n in range(N):
        ui[:] = 0.0
        uj[:] = 0.0
        for k in range(K):
            ci = idx_i[n, k]
            wi = w_i[n, k]
            cj = idx_j[n, k]
            wj = w_j[n, k]
            for c in range(6):
                ui[c] += wi * X[ci, c]
                uj[c] += wj * X[cj, c]
        for c in range(3):
            r = ui[3 + c] - t_i[n, c] * (ui[3 + c] + ui[c]) - uj[3 + c] + t_j[n, c] * (uj[3 + c] + uj[c])
            if with_constant:
                r += a[n, c]
                sd = side[n, c]
                if sd == 2 or (sd == 1 and r <= 0.0) or (sd == -1 and r >= 0.0):
                    r = 0.0
            r *= w2[n]
            Ri[c] = -t_i[n, c] * r
            Ri[3 + c] = r - t_i[n, c] * r
            Rj[c] = t_j[n, c] * r
            Rj[3 + c] = t_j[n, c] * r - r
        for k in range(K):
            ci = idx_i[n, k]
            wi = w_i[n, k]
            cj = idx_j[n, k]
            wj = w_j[n, k]
            for c in range(6):
                g[ci, c] += wi * Ri[c]
                g[cj, c] += wj * Rj[c]


def _project(Y: np.ndarray, s0: np.ndarray, s1: np.ndarray, b: float = 0.0) -> np.ndarray:
    """Euclidean projection of (y0, y1) = (Y[:, :3], Y[:, 3:]) onto
    {y0 >= -b s0, y1 >= -b s1, y0 / s0 + y1 / s1 <= 1} (the controls' set {c >= -b, c0 + c1 <= 1}
    in the preconditioned coordinates y = s c): the triangle {u >= 0, u0 / s0 + u1 / s1 <= 1 + 2 b}
    shifted by u = y + b s."""
    r = 1.0 + 2.0 * b
    y0, y1 = Y[:, :3] + b * s0, Y[:, 3:] + b * s1
    t0, t1 = r * s0, r * s1
    a0, a1 = 1.0 / t0, 1.0 / t1
    z0, z1 = np.maximum(y0, 0.0), np.maximum(y1, 0.0)
    bad = a0 * z0 + a1 * z1 > 1.0
    if bad.any():
        # on the facet a . u = 1: project onto the segment from (t0, 0) to (0, t1)
        e0, e1 = -t0[bad], t1[bad]
        lam = ((y0[bad] - t0[bad]) * e0 + y1[bad] * e1) / (e0 * e0 + e1 * e1)
        lam = np.clip(lam, 0.0, 1.0)
        z0[bad] = t0[bad] + lam * e0
        z1[bad] = lam * e1
    return np.hstack([z0 - b * s0, z1 - b * s1])


def solve_color_problem(prob: ColorProblem, config: ColorConfig | None = None, x0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Solve the colour QP of ``prob`` (module doc, "Solver").

    Without censored samples, the unconstrained minimiser by preconditioned CG from ``x0``,
    returned when feasible. Otherwise Jacobi-preconditioned FISTA with gradient-based adaptive
    restart (from the projected CG minimiser, or ``x0``); its step is the inverse of 1.2 x the
    largest eigenvalue of the preconditioned Hessian (power iteration, fixed start).

    Returns
    -------
    c0, c1 : (n, 3, L, L) float64
    info : dict with ``iterations`` (Hessian products of CG plus FISTA steps), ``converged``,
        ``objective_before``, ``objective_after`` (summed over channels), ``lipschitz`` (None
        without FISTA), ``method`` (``"cg"``, ``"cg+fista"`` or ``"fista"``).
    """
    config = _config(config)
    op = _Operator(prob, config)
    n = prob.shape[0]
    L = prob.L
    nv = n * L * L
    act = op.active
    b = float(config.expand)
    X = np.zeros((nv, 6)) if x0 is None else np.asarray(x0, dtype=np.float64).reshape(nv, 6).copy()
    X[~act] = 0.0
    cg_iterations = 0
    if not op.side.any():  # a quadratic: its unconstrained minimiser first (module doc, "Solver")
        X_u, cg_iterations, cg_ok = _unconstrained_minimiser(op, X)
        if cg_ok and _is_feasible(X_u, b):  # (_feasible: only round-off to remove)
            return _solution(op, _feasible(X_u, b), n, L, {"iterations": cg_iterations, "converged": True, "lipschitz": None,
                                             "method": "cg"})
        if np.isfinite(X_u).all():  # (else FISTA starts where CG did)
            X = _project_plain(X_u, b)
    sq = np.sqrt(op.d)                  # y = sq * x
    # power iteration on D^-1/2 H D^-1/2 (deterministic start)
    v = np.where(act[:, None], 1.0, 0.0) * np.linspace(1.0, 2.0, 6)[None, :]
    lam = 1.0
    for _ in range(12):
        w = op.hessian_vec(v / sq) / sq
        nrm = np.linalg.norm(w)
        if nrm == 0:
            break
        lam = float(np.sum(v * w) / np.sum(v * v))
        v = w / nrm
    lip = 1.2 * max(lam, 1e-12)  # 12 power steps reach within ~5 % of the top eigenvalue here
    s0, s1 = sq[:, :3], sq[:, 3:]
    Y = _project(X * sq, s0, s1, b)
    Z = Y.copy()
    theta = 1.0
    converged = False
    it = 0
    for it in range(1, config.max_iter + 1):
        g = op.gradient(Z / sq) / sq
        Y_new = _project(Z - g / lip, s0, s1, b)
        Y_new[~act] = 0.0
        step = Y_new - Y
        delta = float(np.abs(step / sq).max())
        if float(np.sum((Z - Y_new) * step)) > 0:   # restart the momentum (O'Donoghue & Candes)
            theta = 1.0
            Z = Y_new
        else:
            theta_new = 0.5 * (1 + np.sqrt(1 + 4 * theta * theta))
            Z = Y_new + ((theta - 1) / theta_new) * step
            theta = theta_new
        Y = Y_new
        if delta < config.tol:
            converged = True
            break
    X = Y / sq
    X[~act] = 0.0
    X = _feasible(X, b)
    return _solution(op, X, n, L, {"iterations": cg_iterations + it, "converged": converged, "lipschitz": lip,
                                   "method": "cg+fista" if cg_iterations else "fista"})


#: Relative residual (preconditioned CG, against the gradient at zero) at which the unconstrained
#: minimiser is taken: the controls then lie within ~1e-4 of the optimum, as close as the
#: projected method's ``tol`` gets (measured on the demo), at a lower objective.
CG_RTOL = 1e-6


def _unconstrained_minimiser(op: "_Operator", X0: np.ndarray) -> tuple[np.ndarray, int, bool]:
    """Minimise ``op``'s quadratic objective over the active controls without the constraints:
    solve ``H X = -grad(0)`` by CG from ``X0``, preconditioned by the Hessian's diagonal
    (``op.d``). Returns ``(X, iterations, converged)``."""
    from scipy.sparse import linalg as sla

    shape = X0.shape
    size = X0.size
    rhs = -op.gradient(np.zeros(shape)).reshape(-1)
    dinv = np.where(op.active[:, None], 1.0 / op.d, 0.0).reshape(-1)
    H = sla.LinearOperator((size, size), dtype=np.float64,
                           matvec=lambda v: op.hessian_vec(np.reshape(v, shape)).reshape(-1))
    M = sla.LinearOperator((size, size), dtype=np.float64, matvec=lambda v: dinv * np.ravel(v))
    its = [0]

    def count(_):
        its[0] += 1

    x, info = sla.cg(H, rhs, x0=X0.reshape(-1), rtol=CG_RTOL, atol=0.0, maxiter=10 * int(op.n_a) + 100, M=M,
                     callback=count)
    X = x.reshape(shape)
    X[~op.active] = 0.0
    return X, its[0], info == 0 and bool(np.isfinite(X).all())


def _is_feasible(X: np.ndarray, b: float) -> bool:
    """Whether controls ``X (nv, 6)`` lie in {c >= -b, c0 + c1 <= 1} (to float round-off)."""
    return bool((X >= -b - 1e-12).all() and (X[:, :3] + X[:, 3:] <= 1.0 + 1e-12).all())


def _project_plain(X: np.ndarray, b: float) -> np.ndarray:
    """The Euclidean projection of controls ``X (nv, 6)`` onto the constraint set."""
    one = np.ones((X.shape[0], 3))
    return _project(X, one, one, b)


def _solution(op: "_Operator", X: np.ndarray, n: int, L: int, info: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    nv = X.shape[0]
    obj0 = float(op.objective(np.zeros((nv, 6))).sum())
    obj1 = float(op.objective(X).sum())
    if not np.isfinite(obj1) or obj1 > obj0 * (1 + 1e-9):
        raise SolverError(f"colour QP solver diverged: objective {obj1} at the solution, {obj0} at the identity")
    c = X.reshape(n, L, L, 2, 3).transpose(3, 0, 4, 1, 2)  # (2, n, 3, L, L)
    return np.ascontiguousarray(c[0]), np.ascontiguousarray(c[1]), {
        **info, "objective_before": obj0, "objective_after": obj1}


def _feasible(X: np.ndarray, b: float = 0.0) -> np.ndarray:
    """Remove float round-off outside the constraint set (c >= -b, c0 + c1 <= 1)."""
    U = np.maximum(X, -b) + b          # u = c + b >= 0, u0 + u1 <= 1 + 2 b
    s = U[:, :3] + U[:, 3:]
    over = s > 1.0 + 2.0 * b
    if over.any():
        scale = np.where(over, (1.0 + 2.0 * b) / np.where(over, s, 1.0), 1.0)
        U[:, :3] *= scale
        U[:, 3:] *= scale
    return U - b


def color_objective(prob: ColorProblem, c0: np.ndarray, c1: np.ndarray, config: ColorConfig | None = None) -> np.ndarray:
    """(3,) float64: the QP objective per channel (R, G, B) of controls ``c0, c1 (n, 3, L, L)``."""
    return _Operator(prob, _config(config)).objective(_controls_matrix(c0, c1))


def _controls_matrix(c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
    """Controls ``c0, c1 (n, 3, L, L)`` as the solver's ``X (n L^2, 6)`` = [c0 RGB | c1 RGB]."""
    n, L = c0.shape[0], c0.shape[-1]
    return np.stack([np.asarray(c0, np.float64), np.asarray(c1, np.float64)]).transpose(1, 3, 4, 0, 2).reshape(n * L * L, 6)


# --------------------------------------------------------------------------------------------
# applying controls


def apply_color_controls(images: np.ndarray, masks: np.ndarray, c0: np.ndarray, c1: np.ndarray,
                         config: ColorConfig | None = None, global_affine: np.ndarray | None = None) -> np.ndarray:
    """Apply colour controls: ``Î = B c1 + I (1 - B c0 - B c1)`` on the foreground of every view
    (the paper writes ``I B (1 - c0 - c1)``: the same, the B-spline weights sum to 1).

    Parameters
    ----------
    images : (n, H, W, 3) uint8 sRGB
    masks : (n, H, W) bool, the pixels to adjust (the others are returned unchanged)
    c0, c1 : (n, 3, L, L) float, control weights, ``L = config.L``
    config : ColorConfig or None; uses ``L`` and ``color_space``
    global_affine : (3, 2) float or None
        Per-channel ``(gain, offset)`` applied after the controls, in working-colour units
        (``ColorResult.global_affine``); None: none.

    Returns
    -------
    (n, H, W, 3) uint8 sRGB
    """
    config = _config(config)
    images = np.asarray(images)
    masks = np.asarray(masks)
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise InputError(f"images must be (n, H, W, 3) uint8 sRGB, got {images.shape} {images.dtype}")
    n, H, W, _ = images.shape
    if masks.dtype != np.bool_ or masks.shape != (n, H, W):
        raise InputError(f"masks must be ({n}, {H}, {W}) bool, got {masks.shape} {masks.dtype}")
    L = config.L
    cs = []
    for name, c in (("c0", c0), ("c1", c1)):
        c = np.asarray(c)
        if c.shape != (n, 3, L, L) or not np.issubdtype(c.dtype, np.floating):
            raise InputError(f"{name} must be ({n}, 3, {L}, {L}) float, got {c.shape} {c.dtype}")
        if not np.isfinite(c).all():
            raise InputError(f"{name} holds NaN or infinite values; expected finite control weights")
        cs.append(c.astype(np.float64))
    return _written(images, masks, _adjusted(images, masks, cs[0], cs[1], config), config, global_affine)


def _adjusted(images: np.ndarray, masks: np.ndarray, c0: np.ndarray, c1: np.ndarray, config: ColorConfig) -> list:
    """Per view, ``Î = B c1 + I (1 - B c0 - B c1)`` at its mask pixels (row-major order), (K, 3)
    float64 working colour, or None for an empty mask. The B-spline fields are evaluated on the
    mask's bounding box only: the same values there as on the whole image where BLAS sums a
    sub-block as it sums the whole (measured on 24 views at 512 px; a box one pixel wide goes
    through gemv and may differ by an ulp, a byte only at an exact rounding tie)."""
    n, H, W, _ = images.shape
    by, bx = ffd_matrix(H, config.L), ffd_matrix(W, config.L)
    out = []
    for v in range(n):
        m = masks[v]
        rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
        if not rows.size:
            out.append(None)
            continue
        box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
        byv, bxv, mv = by[box[0]], bx[box[1]], m[box]
        f0 = np.stack([(byv @ c0[v, c] @ bxv.T)[mv] for c in range(3)], axis=-1)
        f1 = np.stack([(byv @ c1[v, c] @ bxv.T)[mv] for c in range(3)], axis=-1)
        I = _to_work(images[v][box][mv], config.color_space)
        out.append(f1 + I * (1.0 - f0 - f1))
    return out


def _written(images: np.ndarray, masks: np.ndarray, adjusted: list, config: ColorConfig,
             global_affine: np.ndarray | None = None) -> np.ndarray:
    """``images`` with each view's mask pixels replaced by its :func:`_adjusted` colours (after the
    per-channel ``global_affine (gain, offset)``, clipped to [0, 1], when given), as uint8 sRGB."""
    out = images.copy()
    ga = None if global_affine is None else np.asarray(global_affine, dtype=np.float64).reshape(3, 2)
    for v, adj in enumerate(adjusted):
        if adj is None:
            continue
        if ga is not None:
            adj = np.clip(adj * ga[:, 0] + ga[:, 1], 0.0, 1.0)
        out[v][masks[v]] = _to_u8(adj, config.color_space)
    return out


def shared_affine(adjusted: np.ndarray, original: np.ndarray, masks: np.ndarray, space: str) -> np.ndarray:
    """(3, 2) per-channel ``(gain, offset)``, one for all views, minimizing
    ``sum |gain * adjusted + offset - original|^2`` over the foreground pixels of every view
    (working-colour units)."""
    a = _to_work(adjusted[masks], space).reshape(-1, 3)
    o = _to_work(original[masks], space).reshape(-1, 3)
    out = np.array([[1.0, 0.0]] * 3)
    for c in range(3):
        va = a[:, c].var()
        if a.shape[0] > 1 and va > 1e-12:
            gain = float(np.mean((a[:, c] - a[:, c].mean()) * (o[:, c] - o[:, c].mean())) / va)
            out[c] = (gain, float(o[:, c].mean() - gain * a[:, c].mean()))
    return out


def _mean_residual(images_u8: np.ndarray, prob: ColorProblem) -> float:
    a = images_u8[prob.view_i, prob.p[:, 1].astype(np.int64), prob.p[:, 0].astype(np.int64)].astype(np.float64)
    b = np.empty_like(a)
    for j in np.unique(prob.view_j):  # (one view as float64 at a time, not the whole stack)
        m = prob.view_j == j
        b[m] = bilinear(images_u8[j].astype(np.float64), prob.q[m, 0], prob.q[m, 1], border="replicate")
    return float(np.linalg.norm(a - b, axis=1).mean())


def adjust_colors(mesh: Mesh, gb: GBuffers, cameras: list[Camera], images: np.ndarray, masks: np.ndarray | None = None,
                  config: ColorConfig | None = None, focus: dict | None = None,
                  start: tuple[np.ndarray, np.ndarray] | None = None, rounds: int | None = None,
                  weights_at_start: bool = False) -> ColorResult:
    """Adjust the colours of overlapping views jointly (paper Sec. 3.3; see the module doc).

    Parameters
    ----------
    mesh : the mesh the G-buffers were rendered from.
    gb : GBuffers of the ``n`` views; cameras : their ``n`` cameras.
    images : (n, H, W, 3) uint8 sRGB, the views.
    masks : (n, H, W) bool or None
        Pixels that belong to the object; None: ``gb.mask``; otherwise intersected with it.
    config : ColorConfig, a dict of its fields, or None (the defaults).
    focus : dict {(i, j): (H, W) bool} or None
        Focused overlap O_ij in view i's frame: ordered pair (i, j)'s terms use only its overlap
        pixels inside ``focus[(i, j)]``; pairs not in the dict use their whole overlap.
    start : (c0, c1) or None
        Controls to start the solver from (e.g. a fit of the same views with other masks); the
        optimum is the same, found in fewer iterations.
    rounds : int or None
        Reweighted solves after the first (None: ``config.robust_rounds``; with
        ``config.robust_scale`` None there are none).
    weights_at_start : bool
        With ``start``: the first solve already uses the robust (Cauchy) weights of the residuals
        at ``start``, so that the fit continues the iterative reweighting of the fit that gave
        ``start`` instead of starting it over (the region cut's second fit: one solve, where
        starting over took three; on a 512-px case its images differ from those of the three
        by 0.05 levels on average, at most 2).

    Returns
    -------
    ColorResult

    Raises
    ------
    InputError
        Shapes that disagree, wrong dtypes, fewer than 2 views, no overlapping pair.
    """
    t0 = time.perf_counter()
    config = _config(config)
    prob = color_problem(mesh, gb, cameras, images, masks, config, focus)
    t1 = time.perf_counter()
    robust = config.robust_scale is not None
    base = prob.weight

    def reweighted(X):
        # IRLS: Cauchy weights of the residuals at X (see robust_scale)
        e = np.linalg.norm(_Operator(prob, config).censored_residual(X), axis=1)
        return replace(prob, weight=base / (1.0 + (e / config.robust_scale) ** 2))

    x0 = None if start is None else _controls_matrix(*start)
    first = reweighted(x0) if robust and weights_at_start and x0 is not None else prob
    c0, c1, info = solve_color_problem(first, config, x0=x0)
    rounds = (config.robust_rounds if rounds is None else int(rounds)) if robust else 0
    for _ in range(rounds):
        X = _controls_matrix(c0, c1)
        c0, c1, more = solve_color_problem(reweighted(X), config, x0=X)
        info = {**more, "iterations": info["iterations"] + more["iterations"]}
    t2 = time.perf_counter()
    images = np.asarray(images)
    fg = gb.mask if masks is None else (gb.mask & np.asarray(masks))
    if not (np.isfinite(c0).all() and np.isfinite(c1).all()):
        raise SolverError("the colour QP returned NaN or infinite control weights")
    adjusted = _adjusted(images, fg, np.asarray(c0, np.float64), np.asarray(c1, np.float64), config)  # once for both
    out = _written(images, fg, adjusted, config)
    affine = np.array([[1.0, 0.0]] * 3)
    if config.restore_global:
        affine = shared_affine(out, images, fg, config.color_space)
        out = _written(images, fg, adjusted, config, global_affine=affine)
    t3 = time.perf_counter()
    return ColorResult(
        images=out, c0=c0, c1=c1, active=prob.active,
        residual_before=_mean_residual(images, prob), residual_after=_mean_residual(out, prob),
        objective_before=info["objective_before"], objective_after=info["objective_after"],
        pairs=list(prob.pairs), samples=prob.n_samples, stride=prob.stride,
        iterations=info["iterations"], converged=info["converged"],
        seconds={"setup": t1 - t0, "solve": t2 - t1, "apply": t3 - t2, "total": time.perf_counter() - t0},
        global_affine=affine)
