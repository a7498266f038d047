"""The data terms of the joint FFD warp and their normal-equation blocks (Stage III c).

Split out of :mod:`consistentex.align.warp` (whose module docstring describes the model, the
residual ``r_ij``, the confidence, the Jacobian and the assembly): what one ordered pair of
views contributes, the cells a correspondence lookup may read, the flow confidence, the
per-pair terms (:class:`PairTerms`, :func:`prepare_pair_terms`, :func:`composed_residual`) and
the assembly of one view's normal-equation rows (:func:`assemble_view_block`). The Gauss-Newton
solve, the resampling and the stage stay in :mod:`consistentex.align.warp`, which re-exports
every public name defined here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field as dataclass_field
from functools import lru_cache
from typing import Callable

import cv2
import numpy as np
from numba import njit
from scipy import sparse
from scipy.ndimage import distance_transform_edt

from consistentex.align.ffd import Lattice, basis, local_offsets
from consistentex.sampling import bilinear_with_gradient
from consistentex.align.config import WarpConfig

__all__ = ["PairTerms", "ViewBlock", "BlockPattern", "prepare_pair_terms", "assemble_view_block",
           "composed_residual", "flow_confidence", "texture_strength", "auto_stride"]


# ---------------------------------------------------------------------------------------------
# which cells of a correspondence map bilinear lookups may read
# (the lookups themselves: consistentex.sampling.bilinear_with_gradient)


def _cell_ok(coords: np.ndarray, overlap: np.ndarray, max_jump: float) -> np.ndarray:
    """``(H-1, W-1) bool``: the four corners of the cell are in the overlap and within
    ``max_jump`` pixels of one another in both coordinates."""
    return _cell_ok_kernel(np.ascontiguousarray(coords, dtype=np.float32), np.ascontiguousarray(overlap, dtype=np.bool_),
                           np.float32(max_jump))


@njit(cache=True, nogil=True)
def _cell_ok_kernel(coords, overlap, max_jump):  # pragma: no cover (numba)
    H, W = overlap.shape
    out = np.zeros((max(H - 1, 0), max(W - 1, 0)), dtype=np.bool_)
    for y in range(H - 1):
        for x in range(W - 1):
            if not (overlap[y, x] and overlap[y, x + 1] and overlap[y + 1, x] and overlap[y + 1, x + 1]):
                continue
            ok = True
            for c in range(2):
                a, b, d, e = coords[y, x, c], coords[y, x + 1, c], coords[y + 1, x, c], coords[y + 1, x + 1, c]
                if max(max(a, b), max(d, e)) - min(min(a, b), min(d, e)) > max_jump:
                    ok = False
            out[y, x] = ok
    return out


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

    grp : (N,) int64, each term's (base_p, base_q) group; pos : (U, 256) int32, the pattern entry
    of each of a group's 16 x 16 support products; nnz : entries of one coordinate block;
    indptr, indices, perm : CSR structure of the ``(2 L^2, 2 L^2)`` block ``[[xx, xy], [yx, yy]]``
    and, for each of its entries, the index into the coordinate-block-major value vector
    (``cd * nnz + e``). The (j, i) block is this one's transpose (the normal equations are
    symmetric): the solver uses it as such, so it has no pattern of its own.
    """

    grp: np.ndarray
    pos: np.ndarray
    nnz: int
    indptr: np.ndarray
    indices: np.ndarray
    perm: np.ndarray


@dataclass(frozen=True, eq=False)
class PairTerms:
    """The data terms of one ordered pair (i, j): samples p of view i and everything fixed.

    Attributes
    ----------
    i, j : int, the views (indices into the controls).
    p : (N, 2) float64, sample pixels of view i; base_p (N,) int64, A (N, 16) float32: b(p).
    q : (N, 2) float64, ``g_ji(p)`` in view j; base_q, B: b(q).
    f : (N, 2) float64, ``f_ij(p)``; w : (N,) float64, weight (confidence times the scale s).
    field : (h, w, 2) float32, ``correspondence(..., j, i)`` (the paper's g_ij) on the window of
        view j that holds its usable cells, looked up bilinearly; cell_ok : (h-1, w-1) bool, those
        cells; origin : (2,) float64, ``(x, y)`` of the window's first pixel in view j.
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
    origin: np.ndarray = dataclass_field(default_factory=lambda: np.zeros(2))
    _orders: tuple | None = dataclass_field(default=None, repr=False)

    @property
    def n(self) -> int:
        return int(len(self.p))

    @property
    def orders(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The samples sorted by ``base_p``, by ``base_q`` and by pattern group (what the
        assembly kernels walk), computed once."""
        if self._orders is None:
            grp = self.pattern.grp if self.pattern is not None else np.zeros(self.n, np.int64)
            object.__setattr__(self, "_orders", tuple(np.argsort(k, kind="stable") for k in (self.base_p, self.base_q, grp)))
        return self._orders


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


def _lookup_window(coords: np.ndarray, cell_ok: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(field, cell_ok, origin)``: ``coords (H, W, 2)`` and ``cell_ok (H-1, W-1)`` cut to the
    bounding box of the usable cells (a lookup anywhere else is invalid either way), copied, so
    that the terms keep a fraction of the view instead of all of it."""
    rows, cols = np.flatnonzero(cell_ok.any(1)), np.flatnonzero(cell_ok.any(0))
    if not len(rows):
        return np.zeros((2, 2, 2), np.float32), np.zeros((1, 1), bool), np.zeros(2)
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    win = np.ascontiguousarray(coords[y0:y1 + 1, x0:x1 + 1], dtype=np.float32).copy()
    return win, np.ascontiguousarray(cell_ok[y0:y1, x0:x1]).copy(), np.array([x0, y0], dtype=np.float64)


def _terms(i, j, lattice, p, q, f, w, gq, corr_ji, with_pattern, origin=None) -> PairTerms:
    """The terms from their samples; ``corr_ji = (coords, overlap, cell_ok)`` of the whole view j,
    or, with ``origin``, a lookup window already cut (``PairTerms.field, _, cell_ok``)."""
    # the basis weights as float32 (products of two weights are float32 in the kernels, ~1e-7
    # relative; the sums are float64): half the memory of the terms' largest per-sample arrays;
    # the displacements moved by 2e-7 px at most (a 512-px case)
    base_p, A = basis(lattice, p)
    base_q, B = basis(lattice, q)
    A, B = A.astype(np.float32), B.astype(np.float32)
    pattern = _pair_pattern(base_p, base_q, lattice.L) if with_pattern and len(p) else None
    if origin is None:
        fld, cells, origin = _lookup_window(corr_ji[0], corr_ji[2])
    else:
        fld, cells = np.ascontiguousarray(corr_ji[0], dtype=np.float32), corr_ji[2]
    return PairTerms(int(i), int(j), p, base_p, A, q, base_q, B, f, w, fld, cells, gq, pattern,
                     np.asarray(origin, dtype=np.float64))


@njit(cache=True, nogil=True)
def _displacement(base, A, c, off):  # pragma: no cover (numba)
    """``u (N, 2)``: ``u[n, d] = sum_a A[n, a] c[d, base[n] + off[a]]``, the FFD displacement
    of controls ``c (2, L^2)`` at samples of basis weights ``A (N, 16)``."""
    N = len(base)
    u = np.zeros((N, 2))
    for n in range(N):
        sx = 0.0
        sy = 0.0
        for a in range(16):
            k = base[n] + off[a]
            sx += A[n, a] * c[0, k]
            sy += A[n, a] * c[1, k]
        u[n, 0] = sx
        u[n, 1] = sy
    return u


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
    ui = _displacement(terms.base_p, terms.A, np.ascontiguousarray(deltas[terms.i].reshape(2, -1), dtype=np.float64), off)
    uj = _displacement(terms.base_q, terms.B, np.ascontiguousarray(deltas[terms.j].reshape(2, -1), dtype=np.float64), off)
    g, gx, gy, ok = bilinear_with_gradient(terms.field, terms.q + uj - terms.origin, terms.cell_ok)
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


@njit(cache=True, nogil=True, fastmath=True)
def _stencil_kernel(base, order, X, wts, L, out):  # pragma: no cover (numba)
    """``out[(base + o_a) * 49 + s_ab, k] += sum_n w_nk X_na X_nb``: the samples taken cell by
    cell (``order`` sorts them by ``base``), each cell's symmetric 16 x 16 x K sums formed in a
    small local array and added to the stencils once."""
    N, K = wts.shape
    offa = np.empty(16, np.int64)
    sab = np.empty((16, 16), np.int64)
    for a in range(16):
        offa[a] = (a // 4) * L + (a % 4)
        for b in range(16):
            sab[a, b] = (b // 4 - a // 4 + 3) * 7 + (b % 4 - a % 4 + 3)
    loc = np.zeros((16, 16, K))
    s = 0
    while s < N:
        b0 = base[order[s]]
        e = s
        while e < N and base[order[e]] == b0:
            n = order[e]
            for a in range(16):
                xa = X[n, a]
                for b in range(a, 16):
                    xy = xa * X[n, b]
                    for k in range(K):
                        loc[a, b, k] += xy * wts[n, k]
            e += 1
        for a in range(16):
            row_a = (b0 + offa[a]) * 49
            for b in range(a, 16):
                row_b = (b0 + offa[b]) * 49
                for k in range(K):
                    v = loc[a, b, k]
                    out[row_a + sab[a, b], k] += v
                    if b != a:
                        out[row_b + sab[b, a], k] += v
                    loc[a, b, k] = 0.0
        s = e


@njit(cache=True, nogil=True, fastmath=True)
def _pattern_kernel(grp, order, pos, X, Y, wts, out):  # pragma: no cover (numba)
    """``out[pos[g, a * 16 + b], k] += sum_n w_nk X_na Y_nb`` over the samples of each group
    ``g`` (``order`` sorts them by ``grp``), summed locally first."""
    N, K = wts.shape
    loc = np.zeros((16, 16, K))
    s = 0
    while s < N:
        g = grp[order[s]]
        e = s
        while e < N and grp[order[e]] == g:
            n = order[e]
            for a in range(16):
                xa = X[n, a]
                for b in range(16):
                    xy = xa * Y[n, b]
                    for k in range(K):
                        loc[a, b, k] += xy * wts[n, k]
            e += 1
        for a in range(16):
            for b in range(16):
                q = pos[g, a * 16 + b]
                for k in range(K):
                    out[q, k] += loc[a, b, k]
                    loc[a, b, k] = 0.0
        s = e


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


@njit(cache=True, nogil=True)
def _support_entries(bp, bq, off, L2):  # pragma: no cover (numba)
    """The sorted distinct keys ``row * L2 + col`` of the 16 x 16 supports of the groups
    ``(bp, bq)`` (rows ``bp + off``, columns ``bq + off``) and each group's 256 positions among
    them: ``np.unique(keys, return_inverse=True)``, by marking a table of the rows and columns
    the groups span instead of sorting."""
    U, K = len(bp), len(off)
    if U == 0:
        return np.empty(0, dtype=np.int64), np.empty((0, K * K), dtype=np.int64)
    r0, r1, c0, c1 = bp.min(), bp.max() + off.max(), bq.min(), bq.max() + off.max()
    nc = c1 - c0 + 1
    rank = np.zeros((r1 - r0 + 1) * nc, dtype=np.int32)
    for g in range(U):
        for a in range(K):
            r = (bp[g] + off[a] - r0) * nc - c0
            for b in range(K):
                rank[r + bq[g] + off[b]] = 1
    nnz = 0
    for e in range(rank.size):
        if rank[e]:
            rank[e] = nnz
            nnz += 1
        else:
            rank[e] = -1
    ent = np.empty(nnz, dtype=np.int64)
    for e in range(rank.size):
        if rank[e] >= 0:
            ent[rank[e]] = (e // nc + r0) * L2 + e % nc + c0
    inv = np.empty((U, K * K), dtype=np.int64)
    for g in range(U):
        for a in range(K):
            r = (bp[g] + off[a] - r0) * nc - c0
            for b in range(K):
                inv[g, a * K + b] = rank[r + bq[g] + off[b]]
    return ent, inv


def _pair_pattern(base_p: np.ndarray, base_q: np.ndarray, L: int) -> BlockPattern:
    """The fixed sparsity pattern of the (i, j) block of an ordered pair's terms."""
    L2 = L * L
    off = local_offsets(L)
    key, grp = np.unique(base_p * L2 + base_q, return_inverse=True)
    bp, bq = np.divmod(key, L2)
    ent, inv = _support_entries(bp, bq, off, L2)  # np.unique of every group's 256 (row, column) keys
    rows, cols = np.divmod(ent, L2)
    nnz = len(ent)
    # the 2 x 2 coordinate block as index-valued CSR: its data says where each entry comes from
    one = [sparse.csr_matrix((np.arange(nnz, dtype=np.float64) + cd * nnz + 1, (rows, cols)), shape=(L2, L2))
           for cd in range(4)]
    blk = sparse.bmat([[one[0], one[1]], [one[2], one[3]]], format="csr")
    blk.sort_indices()
    # int32 positions: a pattern holds 256 per group and 4 per entry (half the memory of int64)
    return BlockPattern(grp.reshape(-1).astype(np.int64), inv.reshape(len(key), 256).astype(np.int32), nnz,
                        blk.indptr, blk.indices, (blk.data - 1).astype(np.int32))


@dataclass(frozen=True, eq=False)
class ViewBlock:
    """What one view's terms add to the normal equations (see :func:`assemble_view_block`).

    blocks : dict ``(a, b) -> (2 L^2, 2 L^2) CSR``, a != b: the rows of view a, columns of view b
        (the block (b, a) of these terms is its transpose, not stored);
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
        _stencil_kernel(t.base_p, t.orders[0], t.A, w[:, None], L, own)
        stencils[i][:, 0] += own[:, 0]
        stencils[i][:, 2] += own[:, 0]
        mtm = np.einsum("nkc,nkd->ncd", M, M)
        _stencil_kernel(t.base_q, t.orders[1], t.B, np.stack([w * mtm[:, 0, 0], w * mtm[:, 0, 1], w * mtm[:, 1, 1]], -1),
                        L, stencils[j])
        pt = t.pattern
        vals = np.zeros((pt.nnz, 4))
        _pattern_kernel(pt.grp, t.orders[2], pt.pos, t.A, t.B, np.ascontiguousarray(-w[:, None] * M.reshape(-1, 4)), vals)
        blk = sparse.csr_matrix((vals.T.ravel()[pt.perm], pt.indices, pt.indptr), shape=(m, m))
        blocks[(i, j)] = blocks[(i, j)] + blk if (i, j) in blocks else blk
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
