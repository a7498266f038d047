"""Stage III c: joint FFD warp of the selected views (paper Sec. 3.3, "Image warping", Eq. Obj:Func).

Every view ``i`` gets a cubic B-spline deformation ``D_i(p) = c_i b(p)`` on an ``L x L`` lattice
(:mod:`consistentex.align.ffd`, L = 40), and its warped image is the backward resampling
``I*_i(p) = I_i(D_i(p))``: it stays registered with view i's G-buffers, which the bake uses.

Directions and sign. ``g = correspondence(mesh, gb, cams, i, j)`` maps view i's pixels into view
j (the paper's ``g_ji``), ``correspondence(..., j, i)`` maps view j's into view i (the paper's
``g_ij``). The flows follow :mod:`consistentex.align.pairs`: view i's pixel ``x`` shows the content
that view j shows at ``g_ji(x + f_ij(x))``. The warped view i shows at ``p`` what view i shows at
``D_i(p)``, i.e. what view j shows at ``g_ji(D_i(p) + f_ij(D_i(p)))``; the warped view j shows at
``g_ji(p)`` what view j shows at ``D_j(g_ji(p))``. The two agree when
``g_ji(D_i(p) + f_ij(D_i(p))) = D_j(g_ji(p))``; mapping both sides back with ``g_ij`` and taking
f at ``p`` instead of ``D_i(p)`` (first order in the deformation)::

    r_ij(p) = D_i(p) + f_ij(p) - g_ij(D_j(g_ji(p))) = 0.

The sign of f is ``+`` here where the paper prints ``-``: the paper's f_ij maps the other way
(into O_ij), ours is the displacement from view i's pixel to its match. At the identity
``r_ij(p) = f_ij(p)`` (``g_ij o g_ji = id`` on the overlap). Both ordered pairs (i, j) and (j, i)
of an overlapping pair contribute, each over its own mask (``mask_i`` / ``mask_j`` of the
:class:`~consistentex.align.pairs.PairFlow`, times the focus).

Objective (Eq. Obj:Func), minimized by Gauss-Newton over all views jointly::

    E = s * sum_(i,j) sum_p w_ij(p) |r_ij(p)|^2 + sum_i mu1 |d_i|^2 + mu2 Tr(d_i Lap d_i^T),

with ``d_i = c_i - c_i^(0)`` (control displacements, pixels) and ``Lap`` the 4-neighbour graph
Laplacian of the lattice. The paper writes ``Tr(c_i L c_i^T)``; the identity lattice is linear,
so on ``d_i`` the term is the same smoothness without the constant and without the outward pull
a graph Laplacian puts on the linear identity's boundary controls.

Scale. The paper sums the data term over pixels and its mu1 = 2, mu2 = 200 assume that sum.
Here the sum runs over a sample grid of step ``stride`` and is scaled by
``s = stride^2 * reference_pixels / (H W)``: the sum over every pixel of a 512 x 512 view
whatever the resolution and the stride, so mu1, mu2 keep one meaning (with L = 40, a lattice cell
of a 512 view holds ~190 pixels: the data term of one control is ~45 times its weight per
overlapping pair, mu1 = 2 shrinks a well-observed displacement by a few percent;
``benchmarks/bench_warp.py`` measures recovery against scaled mu's).

Confidence ``w_ij(p)`` in [0, 1] (``WarpConfig.confidence``): SIFT Flow on flat regions returns
the smooth interpolation of whatever it matched elsewhere, often wrong (mug: 3.85 px against 2.17
px for zero flow). ``"fb"``: forward-backward consistency through the geometry, view i's pixel
p -> view j at ``x = g_ji(p + f_ij(p))`` -> back at ``g_ij(x + f_ji(x))``, weight
``exp(-e^2 / 2 fb_sigma^2)`` of the distance e to p; ``"texture"``: smallest eigenvalue of the
structure tensor of view i's grey image (Gaussian window ``texture_sigma_px``), weight
``lambda / (lambda + texture_tau)``: a match is determined in both directions only where the
image has 2-D structure; ``"both"`` (default): their product; ``"none"``: 1. With low weights the
regularizer takes over and the deformation tends to the identity, never to a wrong flow.

Jacobian. ``d r / d d_i = b(p) (x) I_2``; ``d r / d d_j = -grad g_ij(y) (x) b(g_ji(p))`` at
``y = D_j(g_ji(p))``, with ``grad g_ij`` the exact derivative of the bilinear lookup of the
correspondence field (finite differences of its four corners). A term counts only where the
four corners are in the overlap and within ``max_cell_jump_px`` of one another (no depth edge
inside the cell), and where ``g_ij(g_ji(p))`` returns to within 1 px of p at the identity. That
round trip's small error (bilinear lookup of a sampled field) is taken out of each term, so at
the identity ``r_ij = f_ij`` exactly and zero flows leave every view untouched
(:func:`composed_residual`). The unknowns are the control displacements ``d_i``.

Assembly. The rows of the normal equations that view i's terms (i, j) add are one pure function,
:func:`assemble_view_block` (blocks (i,i), (j,j), (i,j), (j,i) and the gradient), summed by the
driver :func:`solve_controls`, which takes a ``map_fn`` (builtin ``map`` by default; a process
pool's or Dask's ``map`` fan the views out). Products of the 4 x 4 supports are accumulated by
``np.bincount`` into ``L^2 x L^2`` bins, so neither J nor a per-pixel triplet list is formed.
The system (``2 L^2`` unknowns per view) is solved by conjugate gradients with a block-Jacobi
preconditioner (each view's diagonal block factorized by SuperLU), or by SuperLU on the whole
system (``solver="splu"``); ``WarpResult.solver`` reports the fill-in.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from numba import njit
from scipy import sparse
from scipy.ndimage import distance_transform_edt
from scipy.sparse import linalg as splinalg

from consistentex.align.ffd import Lattice, basis, dense_displacement, identity_controls, lattice_laplacian, local_offsets
from consistentex.errors import ConfigError, InputError
from consistentex.sampling import bilinear_with_gradient, remap
from consistentex.align.config import WarpConfig  # noqa: F401  (defined in the light config module)

__all__ = ["WarpConfig", "WarpResult", "PairTerms", "ViewBlock", "align_views", "apply_deformation",
           "prepare_pair_terms", "assemble_view_block", "composed_residual", "solve_controls",
           "flow_confidence", "texture_strength", "warp_residual", "auto_stride", "BlockPattern"]


@dataclass(frozen=True, eq=False)
class WarpResult:
    """Output of :func:`align_views`.

    Attributes
    ----------
    images : (n, H, W, 3) uint8 sRGB, ``I_i(D_i(p))``.
    masks : (n, H, W) bool, the masks resampled the same way.
    displacement : (n, H, W, 2) float32, ``D_i(p) - p`` as ``(dx, dy)``, pixels.
    controls : (n, 2, L, L) float64, control positions ``c_i`` (pixels, ``[x|y, row, column]``).
    residual_before, residual_after : float
        Mean ``|r_ij(p)|`` (px, unweighted) over the samples of the data term (the mask pixels on
        the ``stride`` grid) of every ordered pair where the composition is valid at the
        identity and at the solution; before = identity (= mean |f| there).
    residual_weighted_before, residual_weighted_after : float
        The same, confidence-weighted mean.
    objective : list of float
        E at the start and after every Gauss-Newton iteration.
    iterations : int, Gauss-Newton iterations done.
    seconds : dict, wall time of ``prepare`` (correspondences, confidence, bases), ``assembly``,
        ``solve``, ``apply`` and ``total``.
    pairs : list of (i, j), the ordered pairs that had terms; n_terms : int, data terms (samples).
    stride : int, the sample step used.
    solver : dict, linear-solver statistics (nnz of the normal matrix, fill-in, CG iterations).
    """

    images: np.ndarray
    masks: np.ndarray
    displacement: np.ndarray
    controls: np.ndarray
    residual_before: float
    residual_after: float
    residual_weighted_before: float
    residual_weighted_after: float
    objective: list
    iterations: int
    seconds: dict
    pairs: list
    n_terms: int
    stride: int
    solver: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# which cells of a correspondence map bilinear lookups may read
# (the lookups themselves: consistentex.sampling.bilinear_with_gradient)


def _cell_ok(coords: np.ndarray, overlap: np.ndarray, max_jump: float) -> np.ndarray:
    """``(H-1, W-1) bool``: the four corners of the cell are in the overlap and within
    ``max_jump`` pixels of one another in both coordinates."""
    c = [coords[:-1, :-1], coords[:-1, 1:], coords[1:, :-1], coords[1:, 1:]]
    ok = overlap[:-1, :-1] & overlap[:-1, 1:] & overlap[1:, :-1] & overlap[1:, 1:]
    hi = np.maximum(np.maximum(c[0], c[1]), np.maximum(c[2], c[3]))
    lo = np.minimum(np.minimum(c[0], c[1]), np.minimum(c[2], c[3]))
    spread = hi - lo
    return ok & (spread[..., 0] <= max_jump) & (spread[..., 1] <= max_jump)


# ---------------------------------------------------------------------------------------------
# confidence


def _grey_extended(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    g = image.astype(np.float32).mean(-1) / 255.0
    if mask.any() and not mask.all():
        _, (iy, ix) = distance_transform_edt(~mask, return_indices=True)
        g = g[iy, ix]
    return g


def texture_strength(image: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Smallest eigenvalue of the structure tensor of a view, ``(H, W) float64``.

    ``image (H, W, 3) uint8 sRGB`` is taken as grey in [0, 1]; the background is first filled with
    the nearest object pixel so that the silhouette is not mistaken for texture.
    """
    g = _grey_extended(image, mask)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    k = int(2 * np.ceil(3 * sigma) + 1)
    jxx = cv2.GaussianBlur(gx * gx, (k, k), sigma).astype(np.float64)
    jxy = cv2.GaussianBlur(gx * gy, (k, k), sigma).astype(np.float64)
    jyy = cv2.GaussianBlur(gy * gy, (k, k), sigma).astype(np.float64)
    return np.maximum(0.5 * (jxx + jyy - np.sqrt((jxx - jyy) ** 2 + 4 * jxy * jxy)), 0.0)


def flow_confidence(p: np.ndarray, f_ab: np.ndarray, f_ba: np.ndarray, mask_b: np.ndarray,
                    corr_ab: tuple[np.ndarray, np.ndarray], corr_ba: tuple[np.ndarray, np.ndarray],
                    structure_a: np.ndarray | None, config: WarpConfig) -> np.ndarray:
    """Confidence ``(N,) float64`` in [0, 1] of the flow of view a at the pixels ``p (N, 2)``.

    ``f_ab, f_ba (H, W, 2)``: the pair's flows in view a's / view b's frame; ``mask_b`` f_ba's
    mask; ``corr_ab = (coords, overlap, cell_ok)``: ``correspondence(..., a, b)`` and its
    :func:`_cell_ok`, ``corr_ba`` the reverse; ``structure_a (H, W)``: :func:`texture_strength` of view a (for 'texture'/'both').
    """
    w = np.ones(len(p))
    mode = config.confidence
    if mode in ("fb", "both"):
        pi = np.rint(p).astype(np.int64)
        x1 = p + f_ab[pi[:, 1], pi[:, 0]].astype(np.float64)
        q1, _, _, ok1 = bilinear_with_gradient(corr_ab[0], x1, corr_ab[2])
        fb_, _, _, ok2 = bilinear_with_gradient(f_ba, q1)
        qi = np.clip(np.rint(q1).astype(np.int64), 0, [f_ba.shape[1] - 1, f_ba.shape[0] - 1])
        ok2 &= mask_b[qi[:, 1], qi[:, 0]]
        p2, _, _, ok3 = bilinear_with_gradient(corr_ba[0], q1 + fb_, corr_ba[2])
        e2 = ((p2 - p) ** 2).sum(1)
        w *= np.where(ok1 & ok2 & ok3, np.exp(-0.5 * e2 / config.fb_sigma_px ** 2), 0.0)
    if mode in ("texture", "both"):
        pi = np.rint(p).astype(np.int64)
        lam = structure_a[pi[:, 1], pi[:, 0]]
        w *= lam / (lam + config.texture_tau)
    return w


# ---------------------------------------------------------------------------------------------
# terms


@dataclass(frozen=True, eq=False)
class BlockPattern:
    """Fixed sparsity of the (i, j) block an ordered pair's terms fill (p, g_ji(p) never move).

    grp : (N,) int64, each term's (base_p, base_q) group; pos : (U, 256) int64, the pattern entry
    of each of a group's 16 x 16 support products; nnz : entries of one coordinate block;
    indptr, indices, perm : CSR structure of the ``(2 L^2, 2 L^2)`` block ``[[xx, xy], [yx, yy]]``
    and, for each of its entries, the index into the coordinate-block-major value vector
    (``cd * nnz + e``); indptr_t, indices_t, perm_t : the same for the transposed block.
    """

    grp: np.ndarray
    pos: np.ndarray
    nnz: int
    indptr: np.ndarray
    indices: np.ndarray
    perm: np.ndarray
    indptr_t: np.ndarray
    indices_t: np.ndarray
    perm_t: np.ndarray


@dataclass(frozen=True, eq=False)
class PairTerms:
    """The data terms of one ordered pair (i, j): samples p of view i and everything fixed.

    Attributes
    ----------
    i, j : int, the views (indices into the controls).
    p : (N, 2) float64, sample pixels of view i; base_p (N,) int64, A (N, 16) float64: b(p).
    q : (N, 2) float64, ``g_ji(p)`` in view j; base_q, B: b(q).
    f : (N, 2) float64, ``f_ij(p)``; w : (N,) float64, weight (confidence times the scale s).
    field : (H, W, 2) float32, ``correspondence(..., j, i)`` (the paper's g_ij), looked up
        bilinearly; cell_ok : (H-1, W-1) bool, its usable cells.
    gq : (N, 2) float64, ``g_ij(q)`` (within 1 px of p).
    pattern : BlockPattern or None (terms that are only evaluated, never assembled).
    """

    i: int
    j: int
    p: np.ndarray
    base_p: np.ndarray
    A: np.ndarray
    q: np.ndarray
    base_q: np.ndarray
    B: np.ndarray
    f: np.ndarray
    w: np.ndarray
    field: np.ndarray
    cell_ok: np.ndarray
    gq: np.ndarray
    pattern: BlockPattern | None = None

    @property
    def n(self) -> int:
        return int(len(self.p))


def auto_stride(lattice: Lattice) -> int:
    """``max(1, round(min(hx, hy) / 4))``: 12-20 samples per lattice cell (see WarpConfig.stride)."""
    return max(1, int(np.floor(min(lattice.hx, lattice.hy) / 4.0 + 0.5)))


def _with_cells(corr, max_jump):
    return corr if len(corr) == 3 else (corr[0], corr[1], _cell_ok(corr[0], corr[1], max_jump))


def prepare_pair_terms(i: int, j: int, lattice: Lattice, sample_mask: np.ndarray, f_ij: np.ndarray,
                       corr_ij: tuple, corr_ji: tuple, weight: Callable[[np.ndarray], np.ndarray] | None,
                       scale: float, stride: int, max_jump: float, with_pattern: bool = True) -> PairTerms:
    """The terms of the ordered pair (i, j) on the ``stride`` grid of ``sample_mask (H, W) bool``.

    ``corr_ij = correspondence(..., i, j)`` and ``corr_ji = correspondence(..., j, i)`` as
    ``(coords, overlap)`` (or with their ``_cell_ok`` as a third element); ``weight(p (N, 2)) ->
    (N,)`` the confidence (None: 1), times ``scale``. Samples whose round trip ``g_ij(g_ji(p))``
    misses p by 1 px or more, or of weight 0, are left out. ``with_pattern=False`` skips the
    sparsity pattern (terms only evaluated, never assembled).
    """
    corr_ji = _with_cells(corr_ji, max_jump)
    H, W = sample_mask.shape
    grid = np.zeros((H, W), bool)
    grid[::stride, ::stride] = True
    sel = sample_mask & grid & corr_ij[1]
    ys, xs = np.nonzero(sel)
    p = np.stack([xs, ys], -1).astype(np.float64)
    q = corr_ij[0][ys, xs].astype(np.float64)
    back, _, _, ok = bilinear_with_gradient(corr_ji[0], q, corr_ji[2])
    ok &= ((back - p) ** 2).sum(1) < 1.0
    p, q, back = p[ok], q[ok], back[ok]
    f = f_ij[p[:, 1].astype(np.int64), p[:, 0].astype(np.int64)].astype(np.float64)
    w = (weight(p) if weight is not None else np.ones(len(p))) * float(scale)
    keep = w > 0
    return _terms(i, j, lattice, p[keep], q[keep], f[keep], w[keep], back[keep], corr_ji, with_pattern)


def _terms(i, j, lattice, p, q, f, w, gq, corr_ji, with_pattern) -> PairTerms:
    base_p, A = basis(lattice, p)
    base_q, B = basis(lattice, q)
    pattern = _pair_pattern(base_p, base_q, lattice.L) if with_pattern and len(p) else None
    return PairTerms(int(i), int(j), p, base_p, A, q, base_q, B, f, w,
                     np.ascontiguousarray(corr_ji[0], dtype=np.float32), corr_ji[2], gq, pattern)


def composed_residual(terms: PairTerms, deltas: np.ndarray, L: int):
    """``r = u_i(p) + f - (g_ij(q + u_j(q)) - g_ij(q))`` of the terms (module doc), with
    ``u = D - id`` given by the control displacements ``deltas (n, 2, L, L)`` (``c - c^(0)``, px).

    This is ``D_i(p) + f - g_ij(D_j(q))`` with the lookup's round-trip error at the identity,
    ``g_ij(g_ji(p)) - p`` (bilinear interpolation of the correspondence field, under 1 px), taken
    out: at the identity ``r = f`` exactly.

    Returns ``r (N, 2)``, ``M (N, 2, 2)`` = ``d g_ij / d y`` at ``y = D_j(q)`` (``M[:, :, 0]`` the
    x-derivative), ``ok (N,) bool`` (valid lookup), all float64 but ok.
    """
    off = local_offsets(L)
    ci = deltas[terms.i].reshape(2, -1)
    cj = deltas[terms.j].reshape(2, -1)
    ip = terms.base_p[:, None] + off[None]
    iq = terms.base_q[:, None] + off[None]
    ui = np.stack([(terms.A * ci[0][ip]).sum(1), (terms.A * ci[1][ip]).sum(1)], -1)
    uj = np.stack([(terms.B * cj[0][iq]).sum(1), (terms.B * cj[1][iq]).sum(1)], -1)
    g, gx, gy, ok = bilinear_with_gradient(terms.field, terms.q + uj, terms.cell_ok)
    M = np.stack([gx, gy], -1)
    return ui + terms.f - (g - terms.gq), M, ok


# ---------------------------------------------------------------------------------------------
# assembly
#
# Every term adds ``w X_a Y_b`` (X, Y its two 16-weight supports) at (row base + o_a, column
# base' + o_b) of a few L^2 x L^2 blocks. Blocks between a view and itself (X, Y on the same base)
# are kept as 7 x 7 stencils per row control; blocks between two views use the pair's fixed
# sparsity pattern (p and g_ji(p) never change, so neither do the bases), computed once in
# prepare_pair_terms. The numba kernels sum 256 products per term into them: no J, no triplets.


@njit(cache=True)
def _stencil_kernel(base, X, Y, wts, L, out):  # pragma: no cover (numba)
    N, K = wts.shape
    offa = np.empty(16, np.int64)
    sab = np.empty((16, 16), np.int64)
    for a in range(16):
        offa[a] = (a // 4) * L + (a % 4)
        for b in range(16):
            sab[a, b] = (b // 4 - a // 4 + 3) * 7 + (b % 4 - a % 4 + 3)
    for n in range(N):
        b0 = base[n]
        for a in range(16):
            row = (b0 + offa[a]) * 49
            xa = X[n, a]
            for b in range(16):
                e = row + sab[a, b]
                xy = xa * Y[n, b]
                for k in range(K):
                    out[e, k] += xy * wts[n, k]


@njit(cache=True)
def _pattern_kernel(grp, pos, X, Y, wts, out):  # pragma: no cover (numba)
    N, K = wts.shape
    for n in range(N):
        g = grp[n]
        for a in range(16):
            for b in range(16):
                e = pos[g, a * 16 + b]
                xy = X[n, a] * Y[n, b]
                for k in range(K):
                    out[e, k] += xy * wts[n, k]


@lru_cache(maxsize=8)
def _stencil_layout(L: int):
    """Columns ``(L^2, 49) int64`` of a stencil's entries and whether they are in the lattice."""
    ky, kx = np.divmod(np.arange(L * L), L)
    dy, dx = np.divmod(np.arange(49), 7)
    dy, dx = dy - 3, dx - 3
    yy, xx = ky[:, None] + dy[None], kx[:, None] + dx[None]
    inside = (yy >= 0) & (yy < L) & (xx >= 0) & (xx < L)
    return yy * L + xx, inside


def _stencils_to_block(st: np.ndarray, L: int) -> sparse.csr_matrix:
    """``(2 L^2, 2 L^2)`` CSR of a view's own block from its stencils ``st (L^2 * 49, 3)``
    (coordinate blocks xx, xy = yx, yy)."""
    L2 = L * L
    cols, inside = _stencil_layout(L)
    s = st.reshape(L2, 49, 3)
    data = np.concatenate([np.concatenate([s[..., 0], s[..., 1]], 1), np.concatenate([s[..., 1], s[..., 2]], 1)], 0)
    c2 = np.concatenate([cols, cols + L2], 1)
    c2 = np.concatenate([c2, c2], 0)
    keep = np.concatenate([inside, inside], 1)
    keep = np.concatenate([keep, keep], 0) & (data != 0)
    indptr = np.concatenate([[0], np.cumsum(keep.sum(1))])
    return sparse.csr_matrix((data[keep], c2[keep], indptr), shape=(2 * L2, 2 * L2))


def _pair_pattern(base_p: np.ndarray, base_q: np.ndarray, L: int) -> BlockPattern:
    """The fixed sparsity pattern of the (i, j) block of an ordered pair's terms."""
    L2 = L * L
    off = local_offsets(L)
    key, grp = np.unique(base_p * L2 + base_q, return_inverse=True)
    bp, bq = np.divmod(key, L2)
    full = ((bp[:, None, None] + off[None, :, None]) * L2 + (bq[:, None, None] + off[None, None, :])).reshape(len(key), 256)
    ent, inv = np.unique(full, return_inverse=True)
    rows, cols = np.divmod(ent, L2)
    nnz = len(ent)
    # the 2 x 2 coordinate block as index-valued CSR: its data says where each entry comes from
    one = [sparse.csr_matrix((np.arange(nnz, dtype=np.float64) + cd * nnz + 1, (rows, cols)), shape=(L2, L2))
           for cd in range(4)]
    blk = sparse.bmat([[one[0], one[1]], [one[2], one[3]]], format="csr")
    blk.sort_indices()
    bt = blk.T.tocsr()
    bt.sort_indices()
    return BlockPattern(grp.reshape(-1).astype(np.int64), inv.reshape(len(key), 256).astype(np.int64), nnz,
                        blk.indptr, blk.indices, blk.data.astype(np.int64) - 1,
                        bt.indptr, bt.indices, bt.data.astype(np.int64) - 1)


@dataclass(frozen=True, eq=False)
class ViewBlock:
    """What one view's terms add to the normal equations (see :func:`assemble_view_block`).

    blocks : dict ``(a, b) -> (2 L^2, 2 L^2) CSR``, a != b: the rows of view a, columns of view b;
    stencils : dict ``a -> (L^2 * 49, 3) float64``, the diagonal block (a, a) as 7 x 7 stencils of
        its coordinate blocks xx, xy (= yx), yy (see ``_stencils_to_block``);
    grad : dict ``a -> (2 L^2,) float64``; data : float, its data objective ``sum w |r|^2``;
    n_valid : int, terms with a valid lookup; seconds : float.
    """

    blocks: dict
    stencils: dict
    grad: dict
    data: float
    n_valid: int
    seconds: float


def assemble_view_block(terms: list[PairTerms] | tuple, deltas: np.ndarray, L: int) -> ViewBlock:
    """The Gauss-Newton normal-equation rows that one view's terms (i, j), j any, contribute.

    Pure: ``terms`` (one view's :class:`PairTerms`), ``deltas (n, 2, L, L)`` control
    displacements ``c - c^(0)`` (px), the lattice size. Unknowns of view v are ordered ``[x controls | y controls]``,
    flat index ``coord * L^2 + ky * L + kx``. Returns the blocks of ``J^T W J`` (J the Jacobian
    of the residuals w.r.t. the control displacements, W the weights) and of ``J^T W r``; terms
    whose lookup is invalid at ``deltas`` count with weight 0.
    """
    t0 = time.perf_counter()
    L2 = L * L
    m = 2 * L2
    blocks: dict = {}
    grad: dict = {}
    stencils: dict = {}
    data = 0.0
    n_valid = 0
    off = local_offsets(L)
    for t in terms:
        if t.n == 0 or t.pattern is None:
            continue
        r, M, ok = composed_residual(t, deltas, L)
        if not ok.any():
            continue
        w = np.where(ok, t.w, 0.0)
        r = np.where(ok[:, None], r, 0.0)
        M = np.where(ok[:, None, None], M, 0.0)
        n_valid += int(ok.sum())
        data += float((w * (r * r).sum(1)).sum())
        i, j = t.i, t.j
        for v in (i, j):
            if v not in stencils:
                stencils[v] = np.zeros((L2 * 49, 3))
        own = np.zeros((L2 * 49, 1))
        _stencil_kernel(t.base_p, t.A, t.A, w[:, None], L, own)
        stencils[i][:, 0] += own[:, 0]
        stencils[i][:, 2] += own[:, 0]
        mtm = np.einsum("nkc,nkd->ncd", M, M)
        _stencil_kernel(t.base_q, t.B, t.B, np.stack([w * mtm[:, 0, 0], w * mtm[:, 0, 1], w * mtm[:, 1, 1]], -1),
                        L, stencils[j])
        pt = t.pattern
        vals = np.zeros((pt.nnz, 4))
        _pattern_kernel(pt.grp, pt.pos, t.A, t.B, np.ascontiguousarray(-w[:, None] * M.reshape(-1, 4)), vals)
        flat = vals.T.ravel()
        for key, d, ind, ptr in (((i, j), flat[pt.perm], pt.indices, pt.indptr),
                                 ((j, i), flat[pt.perm_t], pt.indices_t, pt.indptr_t)):
            blk = sparse.csr_matrix((d, ind, ptr), shape=(m, m))
            blocks[key] = blocks[key] + blk if key in blocks else blk
        ip = (t.base_p[:, None] + off[None]).ravel()
        iq = (t.base_q[:, None] + off[None]).ravel()
        gi = np.concatenate([np.bincount(ip, (t.A * (w * r[:, 0])[:, None]).ravel(), minlength=L2),
                             np.bincount(ip, (t.A * (w * r[:, 1])[:, None]).ravel(), minlength=L2)])
        mtr = np.einsum("nkd,nk->nd", M, r)
        gj = -np.concatenate([np.bincount(iq, (t.B * (w * mtr[:, 0])[:, None]).ravel(), minlength=L2),
                              np.bincount(iq, (t.B * (w * mtr[:, 1])[:, None]).ravel(), minlength=L2)])
        grad[i] = grad[i] + gi if i in grad else gi
        grad[j] = grad[j] + gj if j in grad else gj
    return ViewBlock(blocks, stencils, grad, data, n_valid, time.perf_counter() - t0)


def _data_objective(terms: list[PairTerms], deltas: np.ndarray, L: int) -> float:
    s = 0.0
    for t in terms:
        if t.n:
            r, _, ok = composed_residual(t, deltas, L)
            s += float((t.w[ok] * (r[ok] ** 2).sum(1)).sum())
    return s


# ---------------------------------------------------------------------------------------------
# Gauss-Newton driver


def _regularizer(L: int, mu1: float, mu2: float) -> sparse.csr_matrix:
    lap = lattice_laplacian(L)
    one = (mu1 * sparse.identity(L * L) + mu2 * lap).tocsr()
    return sparse.block_diag([one, one], format="csr")


def _solve(Hm: sparse.csr_matrix, rhs: np.ndarray, n: int, m: int, config: WarpConfig, stats: dict,
           cache: dict) -> np.ndarray:
    if config.solver == "splu":
        lu = splinalg.splu(Hm.tocsc(), permc_spec="MMD_AT_PLUS_A")
        stats.setdefault("factor_nnz", []).append(int(lu.L.nnz + lu.U.nnz))
        return lu.solve(rhs)
    # block-Jacobi: each view's diagonal block, factorized at the first Gauss-Newton iteration and
    # kept (the blocks change little; a stale preconditioner only costs CG iterations)
    if "lus" not in cache:
        cache["lus"] = [splinalg.splu(Hm[v * m:(v + 1) * m, v * m:(v + 1) * m].tocsc(), permc_spec="MMD_AT_PLUS_A")
                        for v in range(n)]
        stats["precond_nnz"] = int(sum(lu.L.nnz + lu.U.nnz for lu in cache["lus"]))
        stats["diag_blocks_nnz"] = int(sum(Hm[v * m:(v + 1) * m, v * m:(v + 1) * m].nnz for v in range(n)))
    lus = cache["lus"]

    def prec(x):
        x = np.asarray(x).reshape(-1)
        return np.concatenate([lus[v].solve(x[v * m:(v + 1) * m]) for v in range(n)])

    its = [0]

    def cb(_):
        its[0] += 1

    Mop = splinalg.LinearOperator(Hm.shape, matvec=prec, dtype=np.float64)
    x, info = splinalg.cg(Hm, rhs, rtol=config.cg_rtol, maxiter=config.cg_maxiter, M=Mop, callback=cb)
    stats.setdefault("cg_iterations", []).append(its[0])
    if info != 0:
        stats["cg_not_converged"] = stats.get("cg_not_converged", 0) + 1
    return x


def _global_matrix(grid: list, n: int, m: int) -> sparse.csr_matrix:
    empty = sparse.csr_matrix((m, m))
    rows = [sparse.hstack([b if b is not None else empty for b in row], format="csr") for row in grid]
    return sparse.vstack(rows, format="csr")


def solve_controls(view_terms: list[list[PairTerms]], n: int, lattice: Lattice, config: WarpConfig,
                   map_fn: Callable = map, prior: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Gauss-Newton on Eq. Obj:Func for the controls of ``n`` views.

    Parameters
    ----------
    view_terms : one list of :class:`PairTerms` per view that has terms (any grouping works; the
        pipeline groups by the first view of each ordered pair).
    n : number of views; lattice : the FFD lattice; config : WarpConfig.
    map_fn : called as ``map_fn(assemble_view_block, view_terms, [deltas] * k, [L] * k)`` and must
        return the k :class:`ViewBlock` results in order: builtin ``map`` (default), a
        ``concurrent.futures`` executor's ``map``, or for Dask
        ``lambda f, *a: client.gather(client.map(f, *a, pure=False))``. Every call ships each
        view's terms (with their correspondence fields, ``(H, W, 2) float32`` per ordered pair).
    prior : (n, 2, L, L) absolute controls or None (the identity): ``c_i^(0)``, where Gauss-Newton
        starts and what mu1 and mu2 regularize towards (a previous alternation's solution).

    Returns
    -------
    controls : (n, 2, L, L) float64 absolute control positions; info : dict with ``objective``
        (list, at the start and after each iteration), ``iterations``, ``assembly_seconds``,
        ``solve_seconds``, ``block_seconds`` (per view, summed over iterations), ``solver`` stats.
    """
    L = lattice.L
    m = 2 * L * L
    c0 = np.broadcast_to(identity_controls(lattice), (n, 2, L, L)).copy()
    delta0 = np.zeros((n, 2, L, L)) if prior is None else np.asarray(prior, np.float64) - c0
    delta = delta0.copy()  # c - identity: exactly 0 at the identity
    R = _regularizer(L, config.mu1, config.mu2)
    Rg = sparse.block_diag([R] * n, format="csr")
    stats: dict = {}
    pcache: dict = {}
    info = {"objective": [], "iterations": 0, "assembly_seconds": 0.0, "solve_seconds": 0.0,
            "assembly_cpu_seconds": 0.0, "solve_cpu_seconds": 0.0,
            "block_seconds": [0.0] * len(view_terms), "solver": stats}

    def objective(d):
        dv = (d - delta0).reshape(-1)
        return sum(_data_objective(t, d, L) for t in view_terms) + float(dv @ (Rg @ dv))

    def clock():
        return time.perf_counter(), time.process_time()

    def spent(key, since):
        info[key + "_seconds"] += time.perf_counter() - since[0]
        info[key + "_cpu_seconds"] += time.process_time() - since[1]

    obj = objective(delta)
    info["objective"].append(obj)
    for it in range(config.gn_iterations):
        t0 = clock()
        k = len(view_terms)
        vbs = list(map_fn(assemble_view_block, view_terms, [delta] * k, [L] * k))
        grid = [[None] * n for _ in range(n)]
        stencils: dict = {}
        g = np.zeros(n * m)
        for b, vb in enumerate(vbs):
            info["block_seconds"][b] += vb.seconds
            for (a, c), blk in vb.blocks.items():
                grid[a][c] = blk if grid[a][c] is None else grid[a][c] + blk
            for a, gv in vb.grad.items():
                g[a * m:(a + 1) * m] += gv
            for a, st in vb.stencils.items():
                stencils[a] = stencils[a] + st if a in stencils else st
        for a in range(n):
            grid[a][a] = R if a not in stencils else _stencils_to_block(stencils[a], L) + R
        Hm = _global_matrix(grid, n, m)
        g += Rg @ (delta - delta0).reshape(-1)
        spent("assembly", t0)
        info["iterations"] = it + 1
        if not g.any():  # nothing pulls: the identity (or the current controls) is the optimum
            break
        t1 = clock()
        step = _solve(Hm, -g, n, m, config, stats, pcache).reshape(delta.shape)
        stats["matrix_nnz"] = int(Hm.nnz)
        spent("solve", t1)
        t2 = clock()
        # backtracking: the lookup validity and the non-linear g_ij can make a full step worse
        new_obj, alpha = None, 1.0
        for _ in range(4):
            trial = delta + alpha * step
            new_obj = objective(trial)
            if new_obj <= obj:
                break
            alpha *= 0.5
        spent("assembly", t2)
        if new_obj > obj:
            break
        delta = trial
        rel = (obj - new_obj) / max(obj, 1e-300)
        obj = new_obj
        info["objective"].append(obj)
        if rel < config.tol or alpha * np.abs(step).max() < config.step_tol_px:
            break
    return c0 + delta, info


# ---------------------------------------------------------------------------------------------
# apply


def apply_deformation(images: np.ndarray, masks: np.ndarray | None, controls: np.ndarray,
                      config: WarpConfig | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample every view through its deformation: ``out_i(p) = I_i(D_i(p))`` (bilinear).

    Parameters
    ----------
    images : (n, H, W, 3) uint8 sRGB; masks : (n, H, W) bool or None (all True);
    controls : (n, 2, L, L) float64 absolute control positions (pixels); config : WarpConfig
        (only L is used; it must match the controls).

    Returns
    -------
    images : (n, H, W, 3) uint8 sRGB. Where the deformed mask is set, samples come from the view
        with its background filled by the nearest object pixel (no background colour bleeds onto
        the object); elsewhere from the view itself.
    masks : (n, H, W) bool, ``mask_i(D_i(p))`` (bilinear > 0.5).
    displacement : (n, H, W, 2) float32, ``D_i(p) - p``.
    """
    config = _config(config)
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise InputError(f"images must be (n, H, W, 3) uint8 sRGB, got {images.shape} {images.dtype}")
    n, H, W = images.shape[:3]
    if masks is None:
        masks = np.ones((n, H, W), bool)
    masks = np.asarray(masks)
    if masks.shape != (n, H, W) or masks.dtype != np.bool_:
        raise InputError(f"masks must be ({n}, {H}, {W}) bool, got {masks.shape} {masks.dtype}")
    L = config.L
    controls = np.asarray(controls, dtype=np.float64)
    if controls.shape != (n, 2, L, L) or not np.isfinite(controls).all():
        raise InputError(f"controls must be finite ({n}, 2, {L}, {L}) (config.L = {L}), got {controls.shape}")
    lat = Lattice(L, H, W)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    out = np.empty_like(images)
    out_m = np.empty_like(masks)
    disp = np.empty((n, H, W, 2), np.float32)
    for v in range(n):
        d = dense_displacement(lat, controls[v]).astype(np.float32)
        disp[v] = d
        mx, my = xx + d[..., 0], yy + d[..., 1]
        mm = remap(masks[v].astype(np.float32), mx, my, cv2.BORDER_REPLICATE) > 0.5
        src = images[v]
        if masks[v].any() and not masks[v].all():
            _, (iy, ix) = distance_transform_edt(~masks[v], return_indices=True)
            ext = src[iy, ix]
        else:
            ext = src
        a = remap(ext, mx, my, cv2.BORDER_REPLICATE)
        b = remap(src, mx, my, cv2.BORDER_REPLICATE)
        out[v] = np.where(mm[..., None], a, b)
        out_m[v] = mm
    return out, out_m, disp


# ---------------------------------------------------------------------------------------------
# the stage


def _config(config) -> WarpConfig:
    if config is None:
        return WarpConfig()
    if isinstance(config, WarpConfig):
        return config
    if isinstance(config, dict):
        return WarpConfig(**config)
    raise InputError(f"config must be a WarpConfig, a dict or None, got {type(config).__name__}")


def warp_residual(terms: list[PairTerms], deltas: np.ndarray, L: int, ok_also: list | None = None):
    """Per ordered pair: ``|r|`` (N,) and the valid flags at control displacements ``deltas``;
    helper of the residual statistics (``ok_also`` intersects the flags, e.g. the identity's)."""
    out = []
    for k, t in enumerate(terms):
        r, _, ok = composed_residual(t, deltas, L)
        if ok_also is not None:
            ok = ok & ok_also[k]
        out.append((np.hypot(r[:, 0], r[:, 1]), ok))
    return out


def _check_inputs(gb, cameras, images, masks, flows, focus):
    images = np.asarray(images)
    n = gb.n_views
    H, W = gb.mask.shape[1:]
    if images.dtype != np.uint8 or images.shape != (n, H, W, 3):
        raise InputError(f"images must be ({n}, {H}, {W}, 3) uint8 sRGB (one per G-buffer view), got {images.shape} {images.dtype}")
    if len(cameras) != n:
        raise InputError(f"need one camera per view: {n} G-buffer views, {len(cameras)} cameras")
    if masks is None:
        masks = gb.mask
    masks = np.asarray(masks)
    if masks.shape != (n, H, W) or masks.dtype != np.bool_:
        raise InputError(f"masks must be ({n}, {H}, {W}) bool or None, got {masks.shape} {masks.dtype}")
    if flows is not None:
        if not isinstance(flows, dict):
            raise InputError(f"flows must be a dict (i, j) -> PairFlow with i < j, or None, got {type(flows).__name__}")
        for key, pf in flows.items():
            if not (isinstance(key, tuple) and len(key) == 2 and all(isinstance(k, (int, np.integer)) for k in key)
                    and 0 <= key[0] < key[1] < n):
                raise InputError(f"flows keys must be (i, j) with 0 <= i < j < {n}, got {key!r}")
            for name, shape, dt in (("f_ij", (H, W, 2), None), ("f_ji", (H, W, 2), None),
                                    ("mask_i", (H, W), np.bool_), ("mask_j", (H, W), np.bool_)):
                a = getattr(pf, name, None)
                if not isinstance(a, np.ndarray) or a.shape != shape or (dt is not None and a.dtype != dt) \
                        or (dt is None and not np.isfinite(a).all()):
                    raise InputError(f"flows[{key}].{name} must be a finite {shape} {'bool' if dt else 'float'} array, "
                                     f"got {getattr(a, 'shape', type(a).__name__)} {getattr(a, 'dtype', '')}")
    if focus is not None:
        if not isinstance(focus, dict):
            raise InputError(f"focus must be a dict (i, j) -> (H, W) bool or None, got {type(focus).__name__}")
        for key, fm in focus.items():
            if not (isinstance(key, tuple) and len(key) == 2 and all(0 <= int(k) < n for k in key) and key[0] != key[1]):
                raise InputError(f"focus keys must be ordered pairs (i, j) of different views in [0, {n}), got {key!r}")
            if not isinstance(fm, np.ndarray) or fm.shape != (H, W) or fm.dtype != np.bool_:
                raise InputError(f"focus[{key}] must be a ({H}, {W}) bool array, got {getattr(fm, 'shape', type(fm).__name__)}")
    return images, masks


def _mean_stats(res_list, weights):
    num = sum(float(r[ok].sum()) for r, ok in res_list)
    den = sum(int(ok.sum()) for _, ok in res_list)
    wnum = sum(float((r[ok] * w[ok]).sum()) for (r, ok), w in zip(res_list, weights))
    wden = sum(float(w[ok].sum()) for (_, ok), w in zip(res_list, weights))
    return (num / den if den else 0.0), (wnum / wden if wden else 0.0)


def align_views(mesh, gb, cameras, images, masks=None, flows=None, focus=None, config=None,
                map_fn: Callable = map, prior=None) -> WarpResult:
    """Joint FFD warp of ``n`` views so that their pairwise flows are satisfied (module doc).

    Parameters
    ----------
    mesh : the mesh the G-buffers were rendered from; gb : GBuffers of the n views;
    cameras : their n cameras; images : (n, H, W, 3) uint8 sRGB.
    masks : (n, H, W) bool or None (``gb.mask``): foregrounds; samples lie in them.
    flows : dict ``(i, j), i < j -> PairFlow`` (attributes f_ij, f_ji, mask_i, mask_j) or None:
        computed by ``pair_flow`` (default SIFT Flow, serially) for ``overlapping_pairs``.
    focus : dict ordered ``(i, j) -> (H, W) bool`` in view i (O_ij) or None (whole overlap).
    config : WarpConfig or None; map_fn : see :func:`solve_controls`.
    prior : (n, 2, L, L) controls (``WarpResult.controls`` of an earlier solve) or None: the
        deformations start there and are regularized towards them (``WarpConfig.warm_start``).

    Returns
    -------
    WarpResult
    """
    config = _config(config)
    t_all = time.perf_counter()
    images, masks = _check_inputs(gb, cameras, images, masks, flows, focus)
    n = gb.n_views
    H, W = gb.mask.shape[1:]
    focus = focus or {}
    if flows is None:
        flows = _default_flows(mesh, gb, cameras, images, focus, config)
    lattice = Lattice(config.L, H, W)
    if prior is not None:
        prior = _check_prior(prior, n, config.L)
    stride = config.stride or auto_stride(lattice)
    # the data term summed over every pixel of a reference-size view (module doc, "Scale")
    scale = stride * stride * config.reference_pixels / float(H * W)

    t0 = time.perf_counter()
    view_terms = _collect_terms(mesh, gb, cameras, images, masks, flows, focus, lattice, config, scale, stride)
    t_prep = time.perf_counter() - t0

    if view_terms:
        controls, info = solve_controls(view_terms, n, lattice, config, map_fn=map_fn, prior=prior)
    else:
        controls, info = _unsolved(lattice, n, config.L, prior)

    rb, rwb, ra, rwa = _residual_stats(view_terms, controls, lattice, config.L)

    t1 = time.perf_counter()
    out_images, out_masks, disp = apply_deformation(images, masks, controls, config)
    t_apply = time.perf_counter() - t1
    pairs = [(t.i, t.j) for ts in view_terms for t in ts]
    return WarpResult(
        images=out_images, masks=out_masks, displacement=disp, controls=controls,
        residual_before=rb, residual_after=ra, residual_weighted_before=rwb, residual_weighted_after=rwa,
        objective=[float(o) for o in info["objective"]], iterations=int(info["iterations"]),
        seconds={"prepare": t_prep, "assembly": info["assembly_seconds"], "solve": info["solve_seconds"],
                 "assembly_cpu": info["assembly_cpu_seconds"], "solve_cpu": info["solve_cpu_seconds"],
                 "apply": t_apply, "total": time.perf_counter() - t_all},
        pairs=pairs, n_terms=int(sum(t.n for ts in view_terms for t in ts)), stride=int(stride),
        solver=dict(info["solver"]))


def _default_flows(mesh, gb, cameras, images, focus: dict, config: WarpConfig) -> dict:
    """``(i, j), i < j -> PairFlow`` by ``pair_flow`` (serially) for every overlapping pair."""
    from consistentex.align.pairs import overlapping_pairs, pair_flow

    flows = {}
    for i, j in overlapping_pairs(mesh, gb, cameras, min_fraction=config.min_overlap):
        flows[(i, j)] = pair_flow(mesh, gb, cameras, images, i, j, focus_i=focus.get((i, j)), focus_j=focus.get((j, i)))
    return flows


def _check_prior(prior, n: int, L: int) -> np.ndarray:
    """``prior`` as finite ``(n, 2, L, L) float64`` controls; ``InputError`` else."""
    prior = np.asarray(prior, dtype=np.float64)
    if prior.shape != (n, 2, L, L) or not np.isfinite(prior).all():
        raise InputError(f"prior controls must be finite ({n}, 2, {L}, {L}) (views, x|y, L, L), "
                         f"got {prior.shape}")
    return prior


def _collect_terms(mesh, gb, cameras, images, masks, flows: dict, focus: dict, lattice: Lattice,
                   config: WarpConfig, scale: float, stride: int) -> list[list[PairTerms]]:
    """The data terms of both ordered pairs (i, j), (j, i) of every flow, grouped by their first
    view (ascending; views without terms left out).

    ``images`` (n, H, W, 3) uint8, ``masks`` (n, H, W) bool; each ordered pair's samples are
    its flow mask, times the view's mask and the focus. The correspondences are computed once
    per ordered pair.
    """
    from consistentex.correspond import correspondence

    corr: dict = {}

    def cor(a, b):
        if (a, b) not in corr:
            co, ov = correspondence(mesh, gb, cameras, a, b)
            corr[(a, b)] = (co, ov, _cell_ok(co, ov, config.max_cell_jump_px))
        return corr[(a, b)]

    structure = {}
    if config.confidence in ("texture", "both"):
        used = sorted({k for key in flows for k in key})
        structure = {v: texture_strength(images[v], masks[v], config.texture_sigma_px) for v in used}

    terms_by_view: dict[int, list] = {}
    for (i, j) in sorted(flows):
        pf = flows[(i, j)]
        for a, b, f_ab, f_ba, m_a, m_b in ((i, j, pf.f_ij, pf.f_ji, pf.mask_i, pf.mask_j),
                                             (j, i, pf.f_ji, pf.f_ij, pf.mask_j, pf.mask_i)):
            sm = m_a & masks[a]
            fm = focus.get((a, b))
            if fm is not None:
                sm = sm & fm
            if not sm.any():
                continue
            c_ab, c_ba = cor(a, b), cor(b, a)

            def weight(p, f_ab=f_ab, f_ba=f_ba, m_b=m_b, c_ab=c_ab, c_ba=c_ba, a=a):
                if config.confidence == "none":
                    return np.ones(len(p))
                return flow_confidence(p, f_ab, f_ba, m_b, c_ab, c_ba, structure.get(a), config)

            t = prepare_pair_terms(a, b, lattice, sm, f_ab, c_ab, c_ba, weight, scale, stride,
                                   config.max_cell_jump_px)
            if t.n:
                terms_by_view.setdefault(a, []).append(t)
    view_ids = sorted(terms_by_view)
    return [terms_by_view[v] for v in view_ids]


def _unsolved(lattice: Lattice, n: int, L: int, prior):
    """Controls and solve statistics when no pair has terms: the identity, or the prior."""
    controls = (np.broadcast_to(identity_controls(lattice), (n, 2, L, L)).copy()
                if prior is None else prior.copy())
    info = {"objective": [0.0], "iterations": 0, "assembly_seconds": 0.0, "solve_seconds": 0.0,
            "assembly_cpu_seconds": 0.0, "solve_cpu_seconds": 0.0, "solver": {}}
    return controls, info


def _residual_stats(view_terms: list[list[PairTerms]], controls: np.ndarray, lattice: Lattice, L: int):
    """Mean and confidence-weighted mean ``|r|`` (px) at the identity and at ``controls``
    ((n, 2, L, L) float64), over the samples valid at both: ``(rb, rwb, ra, rwa)``."""
    c0 = np.broadcast_to(identity_controls(lattice), controls.shape).copy()
    # the residual statistics on the solve's own samples (the stride grid of the masks): the
    # mean of a smooth field over a regular subgrid, at 1/stride^2 of the cost of every pixel
    all_terms = [t for ts in view_terms for t in ts]
    before = warp_residual(all_terms, np.zeros_like(c0), L)
    after = warp_residual(all_terms, controls - c0, L, [ok for _, ok in before])
    before = [(r, ok_a) for (r, _), (_, ok_a) in zip(before, after)]
    ws = [t.w for t in all_terms]
    rb, rwb = _mean_stats(before, ws)
    ra, rwa = _mean_stats(after, ws)
    return rb, rwb, ra, rwa
