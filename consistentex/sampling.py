"""Bilinear sampling of images and fields at sub-pixel positions: the one place it is written.

Pixel ``(x, y)`` is the centre of column ``x``, row ``y`` (OpenCV's and scipy's convention, so
``img[y, x]`` is the sample at integer ``(x, y)``). Channel-last arrays, as everywhere.

Four variants, because the stages that use them differ numerically and the output must not
change bit for bit (issue #26); pick by what the caller needs, not by taste:

- :func:`bilinear`: numpy, float64 arithmetic, any coordinate shape. ``border="extrapolate"``
  (the default) continues the border cell's bilinear patch outside the image;
  ``border="replicate"`` clamps the interpolation weights, so outside points read the nearest
  border sample. Inside ``[0, W-1] x [0, H-1]`` both are the same numbers.
- :func:`bilinear_with_gradient`: the same interpolant with its x and y derivatives and an
  in-image/valid-cell flag, compiled with numba (the Gauss-Newton loop of the joint warp calls it
  for every term of every iteration).
- :func:`remap_points` and :func:`remap`: ``cv2.remap`` (``INTER_LINEAR``) at scattered points
  and on a dense map. OpenCV quantizes positions to 1/32 px and rounds integer images to
  integers, so these differ from :func:`bilinear` by up to 1/32 of the local gradient; they keep
  the input dtype and support OpenCV's border modes (``cv2.BORDER_*``).

``tests/test_sampling.py`` checks each against ``scipy.ndimage.map_coordinates(order=1)`` with
the matching border mode.
"""

from __future__ import annotations

from functools import cache

import numpy as np

__all__ = ["bilinear", "bilinear_with_gradient", "remap", "remap_points"]

_BORDERS = ("extrapolate", "replicate")


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray, border: str = "extrapolate") -> np.ndarray:
    """Bilinear samples of ``img`` at float pixel positions ``(x, y)`` (numpy, no rounding).

    Parameters
    ----------
    img : (H, W) or (H, W, C) float array, H, W >= 2 (e.g. float32 sRGB in [0, 1])
    x, y : float arrays of one shape ``S`` (float64 in practice), pixel coordinates
    border : ``"extrapolate"`` or ``"replicate"``
        Outside ``[0, W-1] x [0, H-1]``: continue the nearest border cell's bilinear patch
        linearly (``"extrapolate"``), or read the nearest border sample (``"replicate"``, as
        ``map_coordinates(mode="nearest")``). Callers that clip their coordinates first get the
        same numbers from both.

    Returns
    -------
    (*S) or (*S, C) array of the promoted dtype of ``img`` and ``x`` (float64 for float64 ``x``).
    """
    if border not in _BORDERS:
        raise ValueError(f"border must be one of {_BORDERS}, got {border!r}")
    if img.ndim not in (2, 3) or img.shape[0] < 2 or img.shape[1] < 2:
        raise ValueError(f"img must be (H, W) or (H, W, C) with H, W >= 2, got shape {img.shape}")
    H, W = img.shape[:2]
    x0 = np.clip(np.floor(x).astype(np.int64), 0, W - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, H - 2)
    fx, fy = x - x0, y - y0
    if border == "replicate":
        fx, fy = np.clip(fx, 0.0, 1.0), np.clip(fy, 0.0, 1.0)
    if img.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    a = img[y0, x0]
    b = img[y0, x0 + 1]
    c = img[y0 + 1, x0]
    d = img[y0 + 1, x0 + 1]
    # this association order is what the stages computed before issue #26: keep it (bit for bit)
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def bilinear_with_gradient(field: np.ndarray, xy: np.ndarray, cell_ok: np.ndarray | None = None):
    """Bilinear lookup of ``field (H, W, C)`` at ``xy (N, 2)`` with its derivatives (numba).

    Points outside the image take the bilinear patch of the nearest border cell (as
    :func:`bilinear` with ``border="extrapolate"``) and are flagged not ok.

    Parameters
    ----------
    field : (H, W, C) float32 or float64, H, W >= 2
    xy : (N, 2) float, ``(x, y)`` pixel positions (any shape ending in 2 is flattened)
    cell_ok : (H-1, W-1) bool or None
        Which cells (the square between four samples) may be read; None: all.

    Returns
    -------
    value, d_dx, d_dy : (N, C) float64
    ok : (N,) bool
        ``xy`` inside ``[0, W-1] x [0, H-1]`` and, when ``cell_ok`` is given, in an ok cell.
    """
    if field.ndim != 3 or field.shape[0] < 2 or field.shape[1] < 2:
        raise ValueError(f"field must be (H, W, C) with H, W >= 2, got shape {field.shape}")
    xy = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2)
    has_cells = cell_ok is not None
    cells = np.ascontiguousarray(cell_ok) if has_cells else np.ones((1, 1), dtype=bool)
    return _gradient_kernel()(np.ascontiguousarray(field), xy, cells, has_cells)


def _bilinear_gradient_py(field_, xy, cells, has_cells):  # pragma: no cover (compiled by numba)
    H, W, C = field_.shape
    N = xy.shape[0]
    val = np.empty((N, C))
    ddx = np.empty((N, C))
    ddy = np.empty((N, C))
    ok = np.empty(N, dtype=np.bool_)
    for n in range(N):
        x, y = xy[n, 0], xy[n, 1]
        inside = (x >= 0) and (x <= W - 1) and (y >= 0) and (y <= H - 1)
        x0 = int(min(max(np.floor(x), 0.0), W - 2.0))
        y0 = int(min(max(np.floor(y), 0.0), H - 2.0))
        if has_cells:
            inside = inside and cells[y0, x0]
        ok[n] = inside
        fx = x - x0
        fy = y - y0
        for c in range(C):
            a = np.float64(field_[y0, x0, c])
            b = np.float64(field_[y0, x0 + 1, c])
            cc = np.float64(field_[y0 + 1, x0, c])
            d = np.float64(field_[y0 + 1, x0 + 1, c])
            val[n, c] = (a * (1 - fx) + b * fx) * (1 - fy) + (cc * (1 - fx) + d * fx) * fy
            ddx[n, c] = (b - a) * (1 - fy) + (d - cc) * fy
            ddy[n, c] = (cc - a) * (1 - fx) + (d - b) * fx
    return val, ddx, ddy, ok


@cache
def _gradient_kernel():
    # numba is imported on first use, not with this module: render re-exports remap_points from
    # here and must stay light to import (the CLI's input checks import it before any stage).
    from numba import njit

    return njit(cache=True)(_bilinear_gradient_py)


def remap_points(img: np.ndarray, x: np.ndarray, y: np.ndarray, border: int) -> np.ndarray:
    """Bilinear samples of ``img`` at scattered float pixel positions, by ``cv2.remap``.

    Parameters
    ----------
    img : (H, W, C) or (H, W) uint8 or float32 (any dtype cv2.remap takes)
    x, y : (N,) float, pixel coordinates (cast to float32, as cv2 needs)
    border : a ``cv2.BORDER_*`` mode (``BORDER_CONSTANT`` reads 0 outside)

    Returns
    -------
    (N, C) array of ``img``'s dtype (``(N, 1)`` for a 2-D ``img``); integer images are rounded.
    """
    import cv2

    n = len(x)
    # cv2.remap wants 2-D maps, each side below SHRT_MAX: lay the points out in rows of 1024
    cols = 1024
    rows = max(1, -(-n // cols))
    pad = rows * cols - n
    xm = np.pad(x.astype(np.float32), (0, pad)).reshape(rows, cols)
    ym = np.pad(y.astype(np.float32), (0, pad)).reshape(rows, cols)
    out = cv2.remap(img, xm, ym, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(rows * cols, -1)[:n]


def remap(img: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, border: int | None = None) -> np.ndarray:
    """``out[r, c] = img`` sampled bilinearly at ``(map_x[r, c], map_y[r, c])``, by ``cv2.remap``.

    Parameters
    ----------
    img : (H, W) or (H, W, C) uint8 or float32, C <= 4 (cv2.remap's limit)
    map_x, map_y : (h, w) float32 pixel coordinates (other float dtypes are cast to float32)
    border : a ``cv2.BORDER_*`` mode; None: ``BORDER_REPLICATE``

    Returns
    -------
    (h, w) or (h, w, C) array of ``img``'s dtype (cv2 drops a trailing channel axis of 1).
    """
    import cv2

    if border is None:
        border = cv2.BORDER_REPLICATE
    return cv2.remap(np.ascontiguousarray(img), np.ascontiguousarray(map_x, dtype=np.float32),
                     np.ascontiguousarray(map_y, dtype=np.float32), cv2.INTER_LINEAR, borderMode=border)
