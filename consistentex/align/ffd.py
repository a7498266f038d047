"""Cubic B-spline free-form deformation (FFD) on a regular L x L control lattice spanning an image.

A deformation ``D(p) = c b(p)`` (paper Sec. 3.3, "Image warping") maps a pixel position
``p = (x, y)`` to ``sum_k b_k(p) c_k`` where ``c_k`` are the ``L^2`` control points (positions,
pixels) and ``b_k`` the tensor products of uniform cubic B-splines.

Lattice placement: the ``L`` control columns sit at ``x_k = x0 + k hx`` (k = 0..L-1) with
``hx = W / (L - 3)`` and ``x0 = -0.5 - hx``, so the image's extent ``[-0.5, W - 0.5]`` covers
lattice coordinates ``u in [1, L - 2]``: every pixel has its full 4 x 4 support inside the
lattice (one ring of controls lies outside the image). Rows likewise with ``H``. Cubic B-splines
reproduce linear functions, so the identity lattice (``c_k`` at the ``x_k, y_k``) gives
``D(p) = p`` exactly, and the basis sums to one everywhere.

Arrays: controls are ``(2, L, L) float64`` indexed ``[coordinate (x, y), row ky, column kx]``;
a flat control index is ``ky * L + kx``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from consistentex.errors import InputError

__all__ = ["Lattice", "cubic_bspline", "basis", "identity_controls", "evaluate", "dense_displacement",
           "lattice_laplacian", "local_offsets"]


@dataclass(frozen=True)
class Lattice:
    """An ``L x L`` cubic B-spline control lattice over an ``H x W`` image (see module doc)."""

    L: int
    H: int
    W: int

    def __post_init__(self):
        if int(self.L) < 4:
            raise InputError(f"a cubic B-spline lattice needs L >= 4 control points per side, got L={self.L}")
        if int(self.H) < 1 or int(self.W) < 1:
            raise InputError(f"image size must be positive, got H={self.H}, W={self.W}")

    @property
    def hx(self) -> float:
        """Control spacing along x, pixels."""
        return self.W / (self.L - 3)

    @property
    def hy(self) -> float:
        """Control spacing along y, pixels."""
        return self.H / (self.L - 3)

    def to_lattice(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lattice coordinates ``(u, v)`` of pixel positions ``xy (..., 2)`` (float64)."""
        xy = np.asarray(xy, dtype=np.float64)
        return (xy[..., 0] + 0.5) / self.hx + 1.0, (xy[..., 1] + 0.5) / self.hy + 1.0


def local_offsets(L: int) -> np.ndarray:
    """``(16,) int64`` flat offsets ``dy * L + dx`` of the 4 x 4 support, in the order of
    :func:`basis`'s weights (local index ``dy * 4 + dx``)."""
    d = np.arange(4)
    return (d[:, None] * L + d[None, :]).reshape(16).astype(np.int64)


def cubic_bspline(t: np.ndarray) -> np.ndarray:
    """The four uniform cubic B-spline weights at fractional position ``t in [0, 1)``.

    Returns ``(..., 4) float64``: weights of controls ``floor(u) - 1 .. floor(u) + 2``.
    """
    t = np.asarray(t, dtype=np.float64)
    t2, t3 = t * t, t * t * t
    return np.stack([(1 - t) ** 3 / 6.0, (3 * t3 - 6 * t2 + 4) / 6.0, (-3 * t3 + 3 * t2 + 3 * t + 1) / 6.0, t3 / 6.0], -1)


def _axis(u: np.ndarray, L: int) -> tuple[np.ndarray, np.ndarray]:
    # positions outside the image are clamped onto its border cells (their support must exist)
    u = np.clip(u, 1.0, L - 2.0)
    k = np.minimum(np.floor(u), L - 3.0)
    return (k - 1).astype(np.int64), cubic_bspline(u - k)


def basis(lattice: Lattice, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The FFD basis ``b(p)`` of pixel positions ``xy (N, 2) (x, y)``: 16 non-zeros per point.

    Returns
    -------
    base : (N,) int64
        Flat index ``ky0 * L + kx0`` of the support's first control; the support is
        ``base + local_offsets(L)``.
    weights : (N, 16) float64
        ``b_k(p)`` of those controls (non-negative, summing to 1). Positions outside the image
        are clamped onto its border.
    """
    L = lattice.L
    u, v = lattice.to_lattice(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
    kx, wx = _axis(u, L)
    ky, wy = _axis(v, L)
    return ky * L + kx, (wy[:, :, None] * wx[:, None, :]).reshape(-1, 16)


def identity_controls(lattice: Lattice) -> np.ndarray:
    """``(2, L, L) float64`` control positions (pixels) of the identity deformation."""
    k = np.arange(lattice.L, dtype=np.float64)
    xs = -0.5 + (k - 1.0) * lattice.hx
    ys = -0.5 + (k - 1.0) * lattice.hy
    return np.stack([np.broadcast_to(xs[None, :], (lattice.L, lattice.L)),
                     np.broadcast_to(ys[:, None], (lattice.L, lattice.L))]).copy()


def evaluate(lattice: Lattice, controls: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``D(p) = c b(p)`` at positions ``xy (N, 2)``; ``controls (2, L, L)``. Returns ``(N, 2) float64``."""
    base, w = basis(lattice, xy)
    idx = base[:, None] + local_offsets(lattice.L)[None, :]
    c = np.asarray(controls, dtype=np.float64).reshape(2, -1)
    return np.stack([(w * c[0][idx]).sum(1), (w * c[1][idx]).sum(1)], -1)


def _axis_matrix(n_px: int, L: int, h: float) -> np.ndarray:
    """``(n_px, L)`` dense matrix of the 1-D basis at pixel centres 0..n_px-1."""
    u = (np.arange(n_px, dtype=np.float64) + 0.5) / h + 1.0
    k, w = _axis(u, L)
    M = np.zeros((n_px, L))
    rows = np.repeat(np.arange(n_px), 4)
    M[rows, (k[:, None] + np.arange(4)[None]).reshape(-1)] = w.reshape(-1)
    return M


def dense_displacement(lattice: Lattice, controls: np.ndarray) -> np.ndarray:
    """``D(p) - p`` at every pixel centre: ``(H, W, 2) float64`` ``(dx, dy)``, pixels.

    Separable: ``By (H, L) @ (c - c0)[coord] (L, L) @ Bx^T (L, W)``.
    """
    d = np.asarray(controls, dtype=np.float64) - identity_controls(lattice)
    By = _axis_matrix(lattice.H, lattice.L, lattice.hy)
    Bx = _axis_matrix(lattice.W, lattice.L, lattice.hx)
    return np.stack([By @ d[0] @ Bx.T, By @ d[1] @ Bx.T], -1)


def lattice_laplacian(L: int) -> sparse.csr_matrix:
    """Graph Laplacian of the 4-neighbour ``L x L`` lattice, ``(L^2, L^2)`` CSR:
    ``x^T Lap x = sum over lattice edges (x_a - x_b)^2``."""
    idx = np.arange(L * L).reshape(L, L)
    a = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    b = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    ones = np.ones(a.size)
    adj = sparse.coo_matrix((np.concatenate([ones, ones]), (np.concatenate([a, b]), np.concatenate([b, a]))),
                            shape=(L * L, L * L)).tocsr()
    return (sparse.diags(np.asarray(adj.sum(1)).ravel()) - adj).tocsr()
