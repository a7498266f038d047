"""consistentex.sampling against an independent reference: scipy's order-1 spline
(``ndimage.map_coordinates(order=1)``) with the border mode each variant claims."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import ndimage

from consistentex import render
from consistentex.sampling import bilinear, bilinear_with_gradient, remap, remap_points

H, W = 23, 31

#: cv2 border mode -> the scipy mode that extends the image the same way
SCIPY_MODE = {cv2.BORDER_REPLICATE: "nearest", cv2.BORDER_CONSTANT: "grid-constant", cv2.BORDER_WRAP: "grid-wrap"}


def _ref(img: np.ndarray, x: np.ndarray, y: np.ndarray, mode: str) -> np.ndarray:
    """(N, C) float64 samples by scipy, channel by channel."""
    img = img.reshape(img.shape[0], img.shape[1], -1).astype(np.float64)
    return np.stack([ndimage.map_coordinates(img[..., c], [y, x], order=1, mode=mode) for c in range(img.shape[2])], -1)


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_bilinear_inside_matches_scipy_for_both_borders(rng):
    img = rng.random((H, W, 3)).astype(np.float32)
    x, y = rng.uniform(0, W - 1, 500), rng.uniform(0, H - 1, 500)
    x[:3], y[:3] = [0, W - 1, W - 1], [0, H - 1, 0]  # the corners: the last cell, fraction 1
    ref = _ref(img, x, y, "nearest")
    for border in ("extrapolate", "replicate"):
        got = bilinear(img, x, y, border=border)
        assert got.shape == (500, 3) and got.dtype == np.float64
        np.testing.assert_allclose(got, ref, atol=1e-6)
    # inside the image the two borders are the same numbers, bit for bit
    np.testing.assert_array_equal(bilinear(img, x, y), bilinear(img, x, y, border="replicate"))


def test_bilinear_of_a_2d_image_and_any_coordinate_shape(rng):
    img = rng.random((H, W))
    x, y = rng.uniform(0, W - 1, (4, 5)), rng.uniform(0, H - 1, (4, 5))
    got = bilinear(img, x, y)
    assert got.shape == (4, 5)
    np.testing.assert_allclose(got.ravel(), _ref(img, x.ravel(), y.ravel(), "nearest")[:, 0], atol=1e-12)


def test_bilinear_outside_replicates_or_extrapolates(rng):
    img = rng.random((H, W, 2))
    x, y = rng.uniform(-4, W + 3, 800), rng.uniform(-4, H + 3, 800)
    np.testing.assert_allclose(bilinear(img, x, y, border="replicate"), _ref(img, x, y, "nearest"), atol=1e-12)
    # extrapolation continues the border cell's patch: exact on a plane (scipy has no such mode)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    plane = 0.3 * xx - 0.7 * yy + 2.0
    np.testing.assert_allclose(bilinear(plane, x, y), 0.3 * x - 0.7 * y + 2.0, atol=1e-9)
    assert not np.allclose(bilinear(plane, x, y, border="replicate"), 0.3 * x - 0.7 * y + 2.0)


def test_bilinear_guards():
    with pytest.raises(ValueError, match="border must be one of"):
        bilinear(np.zeros((4, 4)), np.zeros(1), np.zeros(1), border="wrap")
    with pytest.raises(ValueError, match=r"got shape \(1, 4\)"):
        bilinear(np.zeros((1, 4)), np.zeros(1), np.zeros(1))


def test_bilinear_with_gradient_matches_scipy_and_central_differences(rng):
    """Values against scipy, derivatives against central differences of the values, the
    in-image / cell flags by hand; outside points read the border cell's patch (as
    ``bilinear(border="extrapolate")``)."""
    field = rng.normal(size=(H, W, 2)).astype(np.float32)
    xy = np.c_[rng.uniform(-2, W + 1, 400), rng.uniform(-2, H + 1, 400)]
    cells = rng.random((H - 1, W - 1)) > 0.2
    val, ddx, ddy, ok = bilinear_with_gradient(field, xy, cells)
    assert val.shape == ddx.shape == ddy.shape == (400, 2) and val.dtype == np.float64 and ok.dtype == np.bool_
    inside = (xy[:, 0] >= 0) & (xy[:, 0] <= W - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= H - 1)
    x0 = np.clip(np.floor(xy[:, 0]), 0, W - 2).astype(int)
    y0 = np.clip(np.floor(xy[:, 1]), 0, H - 2).astype(int)
    np.testing.assert_array_equal(ok, inside & cells[y0, x0])
    np.testing.assert_array_equal(bilinear_with_gradient(field, xy)[3], inside)
    np.testing.assert_allclose(val[inside], _ref(field, xy[inside, 0], xy[inside, 1], "nearest"), atol=1e-9)
    np.testing.assert_allclose(val, bilinear(field, xy[:, 0], xy[:, 1]), atol=1e-9)
    q = np.c_[rng.integers(0, W - 1, 200) + rng.uniform(0.1, 0.9, 200), rng.integers(0, H - 1, 200) + rng.uniform(0.1, 0.9, 200)]
    _, gx, gy, _ = bilinear_with_gradient(field, q)
    h = 1e-4
    for d, g in ((np.array([h, 0.0]), gx), (np.array([0.0, h]), gy)):
        num = (bilinear_with_gradient(field, q + d)[0] - bilinear_with_gradient(field, q - d)[0]) / (2 * h)
        np.testing.assert_allclose(g, num, atol=1e-6)
    with pytest.raises(ValueError, match="field must be"):
        bilinear_with_gradient(field[..., 0], xy)


@pytest.mark.parametrize("border", sorted(SCIPY_MODE))
def test_remap_points_matches_scipy_with_each_border(rng, border):
    """On the 1/32-pixel grid cv2 samples at (its fixed-point positions) it agrees with scipy to
    float32 precision, inside and outside the image; anywhere else within 1/32 of the local
    gradient (values in [0, 1], so neighbour steps below 1)."""
    img = rng.random((H, W, 3)).astype(np.float32)
    n = 2500  # more than one 1024-point row, and a partial last row
    x = rng.integers(-3 * 32, (W + 2) * 32, n) / 32.0
    y = rng.integers(-3 * 32, (H + 2) * 32, n) / 32.0
    got = remap_points(img, x, y, border)
    assert got.shape == (n, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, _ref(img, x, y, SCIPY_MODE[border]), atol=1e-5)
    xr, yr = rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)
    np.testing.assert_allclose(remap_points(img, xr, yr, border), _ref(img, xr, yr, "nearest"), atol=1 / 32 + 1e-5)


def test_remap_points_rounds_uint8_and_is_reexported_by_render(rng):
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    x = rng.integers(0, (W - 1) * 32, 300) / 32.0
    y = rng.integers(0, (H - 1) * 32, 300) / 32.0
    got = remap_points(img, x, y, cv2.BORDER_REPLICATE)
    assert got.dtype == np.uint8
    assert np.abs(got.astype(np.float64) - _ref(img, x, y, "nearest")).max() <= 0.5 + 1e-3
    assert render.remap_points is remap_points  # the name render's callers know stays


@pytest.mark.parametrize("shape", [(H, W), (H, W, 3)])
def test_remap_dense_map_matches_scipy(rng, shape):
    img = rng.random(shape).astype(np.float32)
    h, w = 11, 17
    mx = (rng.integers(-2 * 32, (W + 1) * 32, (h, w)) / 32.0).astype(np.float32)
    my = (rng.integers(-2 * 32, (H + 1) * 32, (h, w)) / 32.0).astype(np.float32)
    got = remap(img, mx, my)  # replicated borders by default
    assert got.shape == (h, w) + shape[2:] and got.dtype == np.float32
    ref = _ref(img, mx.ravel().astype(np.float64), my.ravel().astype(np.float64), "nearest")
    np.testing.assert_allclose(got.reshape(h * w, -1), ref, atol=1e-5)
    const = remap(img, mx, my, cv2.BORDER_CONSTANT)
    ref0 = _ref(img, mx.ravel().astype(np.float64), my.ravel().astype(np.float64), "grid-constant")
    np.testing.assert_allclose(const.reshape(h * w, -1), ref0, atol=1e-5)
    # a strided float64 map is taken as the float32 map it rounds to
    np.testing.assert_array_equal(remap(img, mx.astype(np.float64)[:, ::2], my[:, ::2]), remap(img, mx[:, ::2], my[:, ::2]))
