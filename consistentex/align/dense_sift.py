"""Dense SIFT descriptors at every pixel, as in Ce Liu's SIFT Flow code (``mexDenseSIFT``).

One 128-D descriptor per pixel (grid spacing 1): 4x4 spatial cells of ``cell_size`` pixels,
8 orientation bins. The steps follow the released ``ImageFeature::imSIFT``:

1. the image (float in [0, 1]) is smoothed with a 7x7 Gaussian of sigma 1 (the demo's
   ``imfilter(im, fspecial('gaussian', 7, 1))``);
2. Sobel derivatives per channel; per pixel the channel with the largest gradient magnitude wins;
3. soft orientation binning: band k gets ``max(cos(theta - 2 pi k / 8), 0) ** 9 * magnitude``
   (the original's "alpha = 9" weighting);
4. each band is filtered with the original's separable cell filter ``[.25, 1, ..., 1, .25]``
   (``cell_size`` ones), by convolution, so a cell histogram is one look-up;
5. the 16 cells sit at offsets ``{-1, 0, 1, 2} * cell_size`` in y and x (clamped at the border);
6. the 128-vector is normalized by ``norm + 0.01`` (the original's regularizer: flat, noise-free
   regions get near-zero descriptors instead of amplified noise, and a constant image gets
   exactly zero, never NaN), truncated at 0.2 (Lowe's rule; the released code skips this step)
   and rescaled to its pre-truncation norm, then stored as ``uint8`` ``min(255 * v, 255)``.

Two optional steps, off by default here and on in ``SiftFlowConfig``: ``illumination_sigma``
(descriptors of the log-domain high-pass ``illumination_normalize``: invariant to smooth gain
fields and tone curves) and ``noise_floor`` (the regularizer of step 6 becomes a contrast floor
relative to the image's estimated noise, ``contrast_floor``: noise gives weak descriptors).

The flow code treats descriptors in units of ``uint8 / 255`` (see ``sift_flow``).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
from numba import njit, prange

from consistentex.errors import InputError

N_BINS = 8
N_CELLS = 4
SIFT_DIM = N_BINS * N_CELLS * N_CELLS
_ORIENTATION_POWER = 9  # the original's "alpha": decay of a gradient's energy away from a bin
_NORM_EPS = 0.01  # the original's regularizer in v / (|v| + 0.01)
_LOG_OFFSET = 0.02  # illumination_normalize: log(I + 0.02), noise gain in the dark <= 50
_QUANT_SIGMA = 1.0 / (255.0 * np.sqrt(12.0))  # std of uint8 rounding: the least noise an 8-bit image has

_SOBEL_X = np.array([[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]], dtype=np.float32)
_SOBEL_Y = _SOBEL_X.T.copy()


def _cell_filter(cell_size: int) -> np.ndarray:
    """The released code's 1-D cell filter, length ``2 * cell_size + 1``, anchored at its centre."""
    f = np.zeros(2 * cell_size + 1, dtype=np.float32)
    f[0] = f[cell_size + 1] = 0.25
    f[1 : cell_size + 1] = 1.0
    return f


def orientation_bands(image: np.ndarray, presmooth_sigma: float = 1.0) -> np.ndarray:
    """Per-pixel orientation energies before cell pooling.

    Parameters
    ----------
    image : (H, W) or (H, W, C) uint8 (sRGB) or float32 in [0, 1]
    presmooth_sigma : sigma of the 7x7 Gaussian applied first (0 disables it).

    Returns
    -------
    (H, W, 8) float32 band energies ``max(cos(theta - theta_k), 0) ** 9 * |grad|``.
    """
    return _bands_from_float(_to_float(image), presmooth_sigma)


def _to_float(image: np.ndarray) -> np.ndarray:
    img = image.astype(np.float32)
    if image.dtype == np.uint8:
        img *= np.float32(1.0 / 255.0)
    return img if img.ndim == 3 else img[:, :, None]


def _bands_from_float(img: np.ndarray, presmooth_sigma: float) -> np.ndarray:
    if img.ndim == 2:
        img = img[:, :, None]
    if presmooth_sigma > 0:
        img = cv2.GaussianBlur(img, (7, 7), presmooth_sigma, borderType=cv2.BORDER_REPLICATE)
        if img.ndim == 2:
            img = img[:, :, None]
    dx = cv2.filter2D(img, cv2.CV_32F, _SOBEL_X, borderType=cv2.BORDER_REPLICATE)
    dy = cv2.filter2D(img, cv2.CV_32F, _SOBEL_Y, borderType=cv2.BORDER_REPLICATE)
    if dx.ndim == 2:
        dx, dy = dx[:, :, None], dy[:, :, None]
    return _bands_kernel(np.ascontiguousarray(dx, dtype=np.float32), np.ascontiguousarray(dy, dtype=np.float32),
                         _BAND_COS, _BAND_SIN)


_BAND_COS = np.cos(2.0 * np.pi / N_BINS * np.arange(N_BINS)).astype(np.float32)
_BAND_SIN = np.sin(2.0 * np.pi / N_BINS * np.arange(N_BINS)).astype(np.float32)


@njit(parallel=True, cache=True)
def _bands_kernel(dx, dy, bcos, bsin):
    """Per pixel: the channel of largest gradient magnitude (first wins ties, as in the
    original), then band k = max(cos(theta - theta_k), 0) ** 9 * |grad|."""
    H, W, C = dx.shape
    B = bcos.shape[0]
    out = np.empty((H, W, B), dtype=np.float32)
    for y in prange(H):
        for x in range(W):
            best = np.float32(-1.0)
            gx = np.float32(0.0)
            gy = np.float32(0.0)
            for c in range(C):
                m = np.sqrt(dx[y, x, c] * dx[y, x, c] + dy[y, x, c] * dy[y, x, c])
                if m > best:
                    best = m
                    gx = dx[y, x, c]
                    gy = dy[y, x, c]
            safe = best if best > 0 else np.float32(1.0)
            nx = gx / safe
            ny = gy / safe
            for k in range(B):
                r = nx * bcos[k] + ny * bsin[k]
                if r < 0:
                    r = np.float32(0.0)
                r2 = r * r
                r4 = r2 * r2
                out[y, x, k] = r4 * r4 * r * best
    return out


@njit(parallel=True, cache=True, fastmath=True)
def _assemble(cells, cell_size, truncation, norm_eps):
    """The 4 x 4 cells around each pixel, normalized by ``|v| + eps``, clamped at
    ``truncation``, rescaled to the pre-truncation norm, as uint8 (float32 arithmetic). The
    norm is the sum of the 16 cells' energies, computed once per pixel."""
    H, W, B = cells.shape
    energy = np.empty((H, W), dtype=np.float32)
    for y in prange(H):
        for x in range(W):
            s = np.float32(0.0)
            for b in range(B):
                s += cells[y, x, b] * cells[y, x, b]
            energy[y, x] = s
    out = np.empty((H, W, 16 * B), dtype=np.uint8)
    for y in prange(H):
        v = np.empty(16 * B, dtype=np.float32)
        for x in range(W):
            ss = np.float32(0.0)
            n = 0
            for ii in range(4):
                yy = min(max(y + (ii - 1) * cell_size, 0), H - 1)
                for jj in range(4):
                    xx = min(max(x + (jj - 1) * cell_size, 0), W - 1)
                    ss += energy[yy, xx]
                    for b in range(B):
                        v[n + b] = cells[yy, xx, b]
                    n += B
            scale = np.float32(1.0) / (np.sqrt(ss) + norm_eps[y, x])
            ss2 = np.float32(0.0)
            for k in range(16 * B):
                a = min(v[k] * scale, truncation)
                v[k] = a
                ss2 += a * a
            # rescale to the pre-truncation norm (<= 1; ~0 on flat regions)
            re = np.sqrt(ss * scale * scale / ss2) * np.float32(255.0) if ss2 > 0 else np.float32(0.0)
            for k in range(16 * B):
                out[y, x, k] = np.uint8(min(v[k] * re + np.float32(0.5), np.float32(255.0)))
    return out


_LAPLACE_MAD = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], dtype=np.float32)


def estimate_noise_sigma(image: np.ndarray) -> float:
    """Robust std of additive white noise: median absolute response of Immerkaer's Laplacian
    difference kernel (zero on any locally linear image), scaled to Gaussian units.

    Parameters
    ----------
    image : (H, W) or (H, W, C) float32 (any intensity units).

    Returns
    -------
    float, sigma in the units of ``image`` (the mean over channels); 0 for images under 3x3.
    """
    img = image.astype(np.float32)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.shape[0] < 3 or img.shape[1] < 3:
        return 0.0
    sig = []
    for c in range(img.shape[2]):
        r = cv2.filter2D(img[:, :, c], cv2.CV_32F, _LAPLACE_MAD, borderType=cv2.BORDER_REPLICATE)[1:-1, 1:-1]
        # |N * n| of white noise n ~ N(0, s^2) is half-normal with scale 6 s (|N|_2 = 6)
        sig.append(float(np.median(np.abs(r))) / (0.6745 * 6.0))
    return float(np.mean(sig))


def illumination_normalize(image: np.ndarray, sigma: float, offset: float = _LOG_OFFSET) -> np.ndarray:
    """Remove smooth multiplicative illumination: ``log(I + offset) - G_sigma * log(I + offset)``.

    A smooth gain field ``g`` multiplies the image; in the log domain it is additive and, being
    of low frequency, is removed by the high-pass (up to its curvature over ``sigma``). A tone
    curve ``I ** gamma`` becomes the scale ``gamma`` in the log domain, which the descriptor
    normalization absorbs. ``offset`` keeps the log finite and bounds the amplification of
    noise in dark pixels to ``1 / offset``.

    Parameters
    ----------
    image : (H, W) or (H, W, C) float32 in [0, 1].
    sigma : std of the Gaussian low-pass, pixels (> 0).

    Returns
    -------
    (H, W[, C]) float32 log-contrast image (zero-mean locally; a constant image gives zeros).
    """
    lg = np.log(image.astype(np.float32) + np.float32(offset))
    low = cv2.GaussianBlur(lg, (0, 0), float(sigma), borderType=cv2.BORDER_REFLECT).reshape(lg.shape)
    out = lg - low
    return out.reshape(image.shape).astype(np.float32)


@lru_cache(maxsize=16)
def _unit_noise_norm(cell_size: int, presmooth_sigma: float, n_channels: int) -> float:
    """Median raw (pre-normalization) descriptor norm of white noise of unit std (calibrated
    once by simulation, fixed seed), so that a noise floor can be set in noise units."""
    rng = np.random.default_rng(12345)
    noise = rng.standard_normal((96, 96, n_channels)).astype(np.float32)
    bands = _bands_from_float(noise, presmooth_sigma)
    f = _cell_filter(int(cell_size))
    cells = cv2.sepFilter2D(bands, cv2.CV_32F, f, f, borderType=cv2.BORDER_REPLICATE)
    n = _raw_norms(np.ascontiguousarray(cells, dtype=np.float32), int(cell_size))
    return float(np.median(n[16:-16, 16:-16]))


@njit(parallel=True, cache=True)
def _raw_norms(cells, cell_size):
    H, W, B = cells.shape
    out = np.empty((H, W), dtype=np.float32)
    for y in prange(H):
        for x in range(W):
            ss = 0.0
            for ii in range(-1, 3):
                yy = min(max(y + ii * cell_size, 0), H - 1)
                for jj in range(-1, 3):
                    xx = min(max(x + jj * cell_size, 0), W - 1)
                    for b in range(B):
                        ss += cells[yy, xx, b] * cells[yy, xx, b]
            out[y, x] = np.sqrt(ss)
    return out


def contrast_floor(
    image: np.ndarray,
    cell_size: int,
    presmooth_sigma: float,
    noise_floor: float,
    illumination_sigma: float = 0.0,
    norm_eps: float = _NORM_EPS,
) -> np.ndarray:
    """Per-pixel regularizer ``eps`` of the descriptor normalization ``v / (|v| + eps)``.

    ``eps = max(norm_eps, noise_floor * sigma_n(p) * k)``: ``k`` is the median raw descriptor
    norm of unit white noise (``_unit_noise_norm``) and ``sigma_n(p)`` the noise std in the
    domain the gradients are taken in. The noise is estimated once in the linear image
    (``estimate_noise_sigma``, at least the uint8 quantization noise ``1 / (255 sqrt 12)``);
    after ``illumination_normalize`` it is scaled by the log's derivative ``1 / (I(p) + offset)``
    at the local mean intensity, because the log amplifies noise in dark regions. A descriptor
    made of noise alone then has norm about ``1 / (1 + noise_floor)`` instead of 1.

    Parameters
    ----------
    image : (H, W, C) float32 in [0, 1], linear (before illumination normalization).

    Returns
    -------
    (H, W) float32.
    """
    img = image if image.ndim == 3 else image[:, :, None]
    H, W = img.shape[:2]
    if noise_floor <= 0:
        return np.full((H, W), norm_eps, dtype=np.float32)
    sig = max(estimate_noise_sigma(img), _QUANT_SIGMA)
    k = noise_floor * _unit_noise_norm(int(cell_size), float(presmooth_sigma), img.shape[2])
    if illumination_sigma > 0:
        local = cv2.GaussianBlur(img.mean(axis=2), (0, 0), 2.0 * cell_size, borderType=cv2.BORDER_REFLECT)
        eps = (k * sig) / (local + np.float32(_LOG_OFFSET))
    else:
        eps = np.full((H, W), k * sig, dtype=np.float32)
    return np.maximum(eps, np.float32(norm_eps)).astype(np.float32)


def dense_sift(
    image: np.ndarray,
    cell_size: int = 3,
    presmooth_sigma: float = 1.0,
    truncation: float = 0.2,
    norm_eps: float = _NORM_EPS,
    noise_floor: float = 0.0,
    illumination_sigma: float = 0.0,
    relative_floor: float = 0.0,
) -> np.ndarray:
    """Dense SIFT: one descriptor per pixel.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8 sRGB (or float32 in [0, 1]).
    cell_size : side of one of the 4x4 spatial cells, pixels (original: 3).
    presmooth_sigma : sigma of the 7x7 Gaussian smoothing applied first (original: 1).
    truncation : clamp of the normalized descriptor entries (Lowe's 0.2).
    norm_eps : regularizer of the normalization ``v / (|v| + norm_eps)`` (original: 0.01); the
        smallest value the contrast floor takes.
    noise_floor : if > 0, the regularizer becomes ``max(norm_eps, noise_floor * sigma_n * k)``
        (``contrast_floor``): descriptors of regions whose contrast is at the image's noise
        level get small, not full-strength random, vectors. 0: the original's fixed 0.01.
    illumination_sigma : if > 0, descriptors are computed on ``illumination_normalize(image,
        illumination_sigma)`` (log-domain high-pass), invariant to smooth gain fields and tone
        curves. 0: on the image itself (original).
    relative_floor : if > 0, the regularizer is at least ``relative_floor`` times the 90th
        percentile of the image's raw descriptor norms (a contrast floor relative to the
        image's own structure; invariant to global gain and, after ``illumination_normalize``,
        to gamma). 0: off.

    Returns
    -------
    (H, W, 128) uint8, entry ``min(255 * v, 255)`` of the normalized descriptor ``v``;
    layout cell-row, cell-column, orientation (fastest).
    """
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3):
        raise InputError(
            f"dense_sift: received {type(image).__name__} with shape {getattr(image, 'shape', None)};"
            " expected an (H, W) or (H, W, C) array"
        )
    if cell_size < 1:
        raise InputError(f"dense_sift: received cell_size={cell_size}; expected an integer >= 1")
    img = _to_float(image)
    eps = contrast_floor(img, cell_size, presmooth_sigma, noise_floor, illumination_sigma, norm_eps)
    if illumination_sigma > 0:
        img = illumination_normalize(img, illumination_sigma)
    bands = _bands_from_float(img, presmooth_sigma)
    f = _cell_filter(int(cell_size))
    cells = cv2.sepFilter2D(bands, cv2.CV_32F, f, f, borderType=cv2.BORDER_REPLICATE)
    cells = np.ascontiguousarray(cells, dtype=np.float32)
    if relative_floor > 0:
        # contrast relative to the image's own strong structure (its 90th-percentile descriptor
        # norm): weak smooth structure, such as the halo the high-pass leaves in flat regions
        # next to edges or a residual of the gain field, gives weak descriptors
        norms = _raw_norms(cells, int(cell_size))
        ref = float(np.percentile(norms[:: 3, :: 3], 90.0))
        eps = np.maximum(eps, np.float32(relative_floor * ref))
    return _assemble(np.ascontiguousarray(cells, dtype=np.float32), int(cell_size), np.float32(truncation), eps)
