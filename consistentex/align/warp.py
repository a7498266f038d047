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
:func:`assemble_view_block` (blocks (i,i), (j,j), (i,j) and the gradient; (j,i) is the
transpose of (i,j), used as such and never stored), summed by the
driver :func:`solve_controls`, which takes a ``map_fn`` (builtin ``map`` by default; a process
pool's or Dask's ``map`` fan the views out). Products of the 4 x 4 supports are accumulated by
``np.bincount`` into ``L^2 x L^2`` bins, so neither J nor a per-pixel triplet list is formed.
The system (``2 L^2`` unknowns per view) is solved by conjugate gradients with a block-Jacobi
preconditioner (each view's diagonal block factorized by SuperLU), or by SuperLU on the whole
system (``solver="splu"``); ``WarpResult.solver`` reports the fill-in.

Modules. The per-pair terms, the confidence and the assembly of one view's block are in
:mod:`consistentex.align.warp_terms` (re-exported here); this module holds the Gauss-Newton
driver, the resampling and the stage.
"""

from __future__ import annotations

import dataclasses

import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from scipy import sparse
from scipy.ndimage import distance_transform_edt
from scipy.sparse import linalg as splinalg

from consistentex.align.ffd import Lattice, dense_displacement, identity_controls, lattice_laplacian
from consistentex.errors import ConfigError, InputError
from consistentex.sampling import remap
from consistentex.align.config import WarpConfig  # noqa: F401  (defined in the light config module)
# the per-pair terms and their assembly (re-exported: public names and the private helpers this
# module and its tests use)
from consistentex.align.warp_terms import (  # noqa: F401
    BlockPattern, PairTerms, ViewBlock, _cell_ok, _data_objective, _stencils_to_block, _terms,
    assemble_view_block, auto_stride, composed_residual, flow_confidence, prepare_pair_terms,
    texture_strength)

__all__ = ["WarpConfig", "WarpResult", "PairTerms", "ViewBlock", "align_views", "warp_terms", "restrict_terms", "apply_deformation",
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
# Gauss-Newton driver


def _regularizer(L: int, mu1: float, mu2: float) -> sparse.csr_matrix:
    lap = lattice_laplacian(L)
    one = (mu1 * sparse.identity(L * L) + mu2 * lap).tocsr()
    return sparse.block_diag([one, one], format="csr")


def _solve(grid: list, rhs: np.ndarray, n: int, m: int, config: WarpConfig, stats: dict,
           cache: dict) -> np.ndarray:
    """Solve the normal equations given as ``grid[a][b]``, the ``(m, m)`` CSR blocks of views a, b
    (None where zero; every diagonal block present) of which only one of ``(a, b)``, ``(b, a)``
    may be stored off the diagonal: the matrix is ``D + U + U^T``, ``U`` the stored off-diagonal
    blocks (a block stored on both sides counts with its transpose on the other)."""
    if config.solver == "splu":
        Hm = _global_matrix(grid, n, m)
        stats["matrix_nnz"] = int(Hm.nnz)
        lu = splinalg.splu(Hm.tocsc(), permc_spec="MMD_AT_PLUS_A")
        stats.setdefault("factor_nnz", []).append(int(lu.L.nnz + lu.U.nnz))
        return lu.solve(rhs)
    # block-Jacobi: each view's diagonal block, factorized at the first Gauss-Newton iteration and
    # kept (the blocks change little; a stale preconditioner only costs CG iterations)
    if "lus" not in cache:
        cache["lus"] = [splinalg.splu(grid[v][v].tocsc(), permc_spec="MMD_AT_PLUS_A") for v in range(n)]
        stats["precond_nnz"] = int(sum(lu.L.nnz + lu.U.nnz for lu in cache["lus"]))
        stats["diag_blocks_nnz"] = int(sum(grid[v][v].nnz for v in range(n)))
    lus = cache["lus"]
    # each stored off-diagonal block with its transpose (a CSC view of the same arrays, no copy)
    off = [(a, b, blk, blk.T) for a, row in enumerate(grid) for b, blk in enumerate(row) if blk is not None and a != b]
    stats["matrix_nnz"] = int(sum(grid[v][v].nnz for v in range(n)) + sum(blk.nnz for _, _, blk, _ in off))  # held

    def matvec(x):
        # block by block: the global matrix is never assembled (it would double the memory)
        x = np.asarray(x).reshape(n, m)
        y = np.stack([grid[v][v] @ x[v] for v in range(n)])
        for a, b, blk, blk_t in off:
            y[a] += blk @ x[b]
            y[b] += blk_t @ x[a]
        return y.reshape(-1)

    def prec(x):
        x = np.asarray(x).reshape(-1)
        return np.concatenate([lus[v].solve(x[v * m:(v + 1) * m]) for v in range(n)])

    its = [0]

    def cb(_):
        its[0] += 1

    A = splinalg.LinearOperator((n * m, n * m), matvec=matvec, dtype=np.float64)
    Mop = splinalg.LinearOperator((n * m, n * m), matvec=prec, dtype=np.float64)
    x, info = splinalg.cg(A, rhs, rtol=config.cg_rtol, maxiter=config.cg_maxiter, M=Mop, callback=cb)
    stats.setdefault("cg_iterations", []).append(its[0])
    if info != 0:
        stats["cg_not_converged"] = stats.get("cg_not_converged", 0) + 1
    return x


def _fold_lower(grid: list) -> None:
    """In place: every block ``grid[a][c]`` below the diagonal (a > c) joins the block above it,
    transposed (``grid[c][a] += grid[a][c]^T``), and is removed; the matrix ``D + U + U^T`` of
    :func:`_solve` stays the same, with as few stored blocks (and block products) as pairs."""
    for a in range(len(grid)):
        for c in range(a):
            if grid[a][c] is not None:
                low, grid[a][c] = grid[a][c].T, None
                grid[c][a] = low.tocsr() if grid[c][a] is None else grid[c][a] + low


def _global_matrix(grid: list, n: int, m: int) -> sparse.csr_matrix:
    """The whole matrix ``D + U + U^T`` of :func:`_solve`'s ``grid``."""
    full = [[None] * n for _ in range(n)]
    for a, row in enumerate(grid):
        for b, blk in enumerate(row):
            if blk is None:
                continue
            if a == b:
                full[a][a] = blk
            else:
                full[a][b] = blk if full[a][b] is None else full[a][b] + blk
                full[b][a] = blk.T.tocsr() if full[b][a] is None else full[b][a] + blk.T
    empty = sparse.csr_matrix((m, m))
    rows = [sparse.hstack([b if b is not None else empty for b in row], format="csr") for row in full]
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
        grid = [[None] * n for _ in range(n)]
        stencils: dict = {}
        g = np.zeros(n * m)
        # each view's block folded in as it arrives and then dropped (they are most of the memory)
        for b, vb in enumerate(map_fn(assemble_view_block, view_terms, [delta] * k, [L] * k)):
            info["block_seconds"][b] += vb.seconds
            for (a, c), blk in vb.blocks.items():
                grid[a][c] = blk if grid[a][c] is None else grid[a][c] + blk
            for a, gv in vb.grad.items():
                g[a * m:(a + 1) * m] += gv
            for a, st in vb.stencils.items():
                stencils[a] = stencils[a] + st if a in stencils else st
            del vb
        for a in range(n):
            grid[a][a] = R if a not in stencils else _stencils_to_block(stencils[a], L) + R
        _fold_lower(grid)
        g += Rg @ (delta - delta0).reshape(-1)
        spent("assembly", t0)
        info["iterations"] = it + 1
        if not g.any():  # nothing pulls: the identity (or the current controls) is the optimum
            break
        t1 = clock()
        step = _solve(grid, -g, n, m, config, stats, pcache).reshape(delta.shape)
        del grid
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
    disp = np.empty((n, H, W, 2), np.float32)
    for v in range(n):
        disp[v] = dense_displacement(lat, controls[v]).astype(np.float32)
    out, out_m = warp_by_displacement(images, masks, disp)
    return out, out_m, disp


def warp_by_displacement(images: np.ndarray, masks: np.ndarray, displacement: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``out_i(p) = I_i(p + d_i(p))`` (bilinear) for dense displacements ``(n, H, W, 2)``: the
    images and masks of :func:`apply_deformation` (same background handling)."""
    n, H, W = images.shape[:3]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    out = np.empty_like(images)
    out_m = np.empty_like(masks)
    for v in range(n):
        d = displacement[v]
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
    return out, out_m


def compose_displacement(correction: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """The displacement of resampling through ``previous`` and then through ``correction`` (both
    ``(n, H, W, 2)``, ``d(p) = D(p) - p``): ``c(p) + previous(p + c(p))``, ``previous`` sampled
    bilinearly (border replicated). Warping an image by ``previous`` and the result by
    ``correction`` equals warping it once by this, up to the one interpolation saved."""
    correction = np.asarray(correction, dtype=np.float32)
    previous = np.asarray(previous, dtype=np.float32)
    n, H, W = correction.shape[:3]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    out = np.empty_like(correction)
    for v in range(n):
        c = correction[v]
        mx, my = xx + c[..., 0], yy + c[..., 1]
        out[v] = c + remap(np.ascontiguousarray(previous[v]), mx, my, cv2.BORDER_REPLICATE)
    return out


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


def warp_terms(mesh, gb, cameras, images, masks=None, flows=None, focus=None, config=None,
               map_fn: Callable = map) -> list[list[PairTerms]]:
    """The data terms :func:`align_views` solves with (same parameters), grouped by their first
    view: computed once, restricted to a focus by :func:`restrict_terms`, passed back as
    ``align_views(..., terms=...)``. ``map_fn``: ``map`` or a thread pool's ``map`` over the
    pairs (the same terms, in the same order)."""
    config = _config(config)
    images, masks = _check_inputs(gb, cameras, images, masks, flows, focus)
    focus = focus or {}
    if flows is None:
        flows = _default_flows(mesh, gb, cameras, images, focus, config)
    lattice, stride, scale = _sampling(gb, config)
    return _collect_terms(mesh, gb, cameras, images, masks, flows, focus, lattice, config, scale, stride, map_fn)


def restrict_terms(view_terms: list[list[PairTerms]], focus: dict) -> list[list[PairTerms]]:
    """The terms of ordered pair (a, b) at the samples inside ``focus[(a, b)] (H, W) bool`` (pairs
    not in ``focus`` keep all of theirs): exactly the terms :func:`warp_terms` makes with that
    focus (every term is computed per sample), without recomputing a correspondence. Each pair
    keeps its block pattern (a superset of what its samples fill: the extra entries stay 0)."""
    out: dict[int, list] = {}
    for ts in view_terms:
        for t in ts:
            fm = focus.get((t.i, t.j))
            if fm is not None:
                t = _subset(t, fm[t.p[:, 1].astype(np.int64), t.p[:, 0].astype(np.int64)])
            if t.n:
                out.setdefault(t.i, []).append(t)
    return [out[v] for v in sorted(out)]


def _subset(t: PairTerms, keep: np.ndarray) -> PairTerms:
    pt = t.pattern
    if pt is not None:
        pt = dataclasses.replace(pt, grp=pt.grp[keep])
    return PairTerms(t.i, t.j, t.p[keep], t.base_p[keep], t.A[keep], t.q[keep], t.base_q[keep], t.B[keep],
                     t.f[keep], t.w[keep], t.field, t.cell_ok, t.gq[keep], pt, t.origin)


def _sampling(gb, config: WarpConfig) -> tuple[Lattice, int, float]:
    H, W = gb.mask.shape[1:]
    lattice = Lattice(config.L, H, W)
    stride = config.stride or auto_stride(lattice)
    # the data term summed over every pixel of a reference-size view (module doc, "Scale")
    return lattice, stride, stride * stride * config.reference_pixels / float(H * W)


def align_views(mesh, gb, cameras, images, masks=None, flows=None, focus=None, config=None,
                map_fn: Callable = map, prior=None, terms: list | None = None) -> WarpResult:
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
    terms : the data terms, from :func:`warp_terms` (and :func:`restrict_terms`) with these
        views, flows and config, or None: computed here from ``flows`` and ``focus``.

    Returns
    -------
    WarpResult
    """
    config = _config(config)
    t_all = time.perf_counter()
    images, masks = _check_inputs(gb, cameras, images, masks, flows, focus)
    n = gb.n_views
    focus = focus or {}
    if flows is None and terms is None:
        flows = _default_flows(mesh, gb, cameras, images, focus, config)
    lattice, stride, scale = _sampling(gb, config)
    if prior is not None:
        prior = _check_prior(prior, n, config.L)

    t0 = time.perf_counter()
    view_terms = (terms if terms is not None else
                  _collect_terms(mesh, gb, cameras, images, masks, flows, focus, lattice, config, scale, stride))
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
                   config: WarpConfig, scale: float, stride: int, map_fn: Callable = map) -> list[list[PairTerms]]:
    """The data terms of both ordered pairs (i, j), (j, i) of every flow, grouped by their first
    view (ascending; views without terms left out).

    ``images`` (n, H, W, 3) uint8, ``masks`` (n, H, W) bool; each ordered pair's samples are
    its flow mask, times the view's mask and the focus. The correspondences are computed per
    pair and dropped after it (the terms keep the windows they look up). ``map_fn`` maps over
    the pairs (``map``, or a thread pool's: the kernels release the GIL); the terms come out in
    the pairs' order either way.
    """
    from consistentex.correspond import correspondence

    structure = {}
    if config.confidence in ("texture", "both"):
        used = sorted({k for key in flows for k in key})
        structure = {v: texture_strength(images[v], masks[v], config.texture_sigma_px) for v in used}

    def cor(a, b):
        co, ov = correspondence(mesh, gb, cameras, a, b)
        return co, ov, _cell_ok(co, ov, config.max_cell_jump_px)

    def pair_terms(key) -> list[PairTerms]:
        i, j = key
        pf = flows[(i, j)]
        out, corr = [], None  # corr: both directions' correspondences, once a direction has samples
        for a, b, f_ab, f_ba, m_a, m_b in ((i, j, pf.f_ij, pf.f_ji, pf.mask_i, pf.mask_j),
                                             (j, i, pf.f_ji, pf.f_ij, pf.mask_j, pf.mask_i)):
            sm = m_a & masks[a]
            fm = focus.get((a, b))
            if fm is not None:
                sm = sm & fm
            if not sm.any():
                continue
            if corr is None:
                corr = {(i, j): cor(i, j), (j, i): cor(j, i)}
            c_ab, c_ba = corr[(a, b)], corr[(b, a)]

            def weight(p, f_ab=f_ab, f_ba=f_ba, m_b=m_b, c_ab=c_ab, c_ba=c_ba, a=a):
                if config.confidence == "none":
                    return np.ones(len(p))
                return flow_confidence(p, f_ab, f_ba, m_b, c_ab, c_ba, structure.get(a), config)

            t = prepare_pair_terms(a, b, lattice, sm, f_ab, c_ab, c_ba, weight, scale, stride,
                                   config.max_cell_jump_px)
            if t.n:
                out.append(t)
        return out

    terms_by_view: dict[int, list] = {}
    for ts in map_fn(pair_terms, sorted(flows)):
        for t in ts:
            terms_by_view.setdefault(t.i, []).append(t)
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
