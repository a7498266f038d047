"""Tests of SIFT Flow (consistentex.align.sift_flow) against known ground truth and brute force."""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest
import skimage.data

from consistentex.align.dense_sift import (
    _cell_filter,
    contrast_floor,
    dense_sift,
    estimate_noise_sigma,
    illumination_normalize,
)
from consistentex.align.sift_flow import (
    SiftFlowConfig,
    _dual_layer_bp,
    _gauss_newton_step,
    _half_kernel,
    _half_sift,
    _pass_h,
    _pass_v,
    _pooled,
    _range_term,
    _sum_pool,
    sift_flow,
    sift_flow_energy,
)
from consistentex.errors import InputError
from consistentex.align.known_flow import smooth_flow_field, warp_with_flow
from tests.conftest import mesh_path

N = 128


def _photo(name: str, size: int = N) -> np.ndarray:
    if name == "mug":
        img = cv2.cvtColor(cv2.imread(str(mesh_path("mug", "mug.png")), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    elif name == "spot":
        img = cv2.cvtColor(cv2.imread(str(mesh_path("spot", "spot_texture.png")), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    else:
        img = getattr(skimage.data, name)()
    if img.ndim == 2:
        img = np.stack([img] * 3, axis=-1)
    h, w = img.shape[:2]
    side = min(h, w)
    img = img[(h - side) // 2 : (h - side) // 2 + side, (w - side) // 2 : (w - side) // 2 + side]
    return cv2.resize(np.ascontiguousarray(img[:, :, :3]), (size, size), interpolation=cv2.INTER_AREA)




def _epe(flow, gt, valid):
    return float(np.linalg.norm(flow - gt, axis=-1)[valid].mean())


def _informative(img: np.ndarray) -> np.ndarray:
    """Pixels within the descriptor support of some image structure. Flat regions (large parts
    of the mug and spot textures, the sky of rocket) carry no information about the flow, so
    ground truth there is not recoverable by any matcher; those cases are scored here only."""
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    g = g.astype(np.float32)
    m = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)) > 20
    return cv2.dilate(m.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)


def _appearance_change(img: np.ndarray, seed: int) -> np.ndarray:
    """Smooth gain field, tone curve, blur, noise and a channel permutation."""
    rng = np.random.default_rng(seed)
    h, w = img.shape[:2]
    f = img.astype(np.float32) / 255.0
    gain = cv2.resize(rng.uniform(0.6, 1.4, (3, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    f = np.clip(f * gain[..., None], 0, 1) ** 0.6
    f = cv2.GaussianBlur(f, (0, 0), 1.0)
    f = f[:, :, [2, 0, 1]] + rng.normal(0, 0.02, f.shape).astype(np.float32)
    return np.clip(f * 255 + 0.5, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------
# accuracy against known smooth warps
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name,amp,seed,informative_only,limit",
    [
        ("astronaut", 8, 0, False, 1.0),
        ("coffee", 10, 1, False, 1.2),
        ("chelsea", 12, 2, False, 1.0),
        ("spot", 8, 4, True, 1.0),
        ("mug", 8, 3, True, 2.6),  # mostly straight edges: aperture-limited
    ],
)
def test_recovers_smooth_warp(name, amp, seed, informative_only, limit):
    target = _photo(name)
    gt = smooth_flow_field(N, N, amp, seed)
    source, valid = warp_with_flow(target, gt)
    flow = sift_flow(source, target)
    assert flow.shape == (N, N, 2) and flow.dtype == np.float32
    assert np.isfinite(flow).all()
    if informative_only:
        valid &= _informative(source)
    assert _epe(flow, gt, valid) < limit


@pytest.mark.parametrize("name,seed,informative_only,limit", [("astronaut", 5, False, 1.0), ("rocket", 6, True, 1.2)])
def test_bounded_under_appearance_change(name, seed, informative_only, limit):
    target = _photo(name)
    gt = smooth_flow_field(N, N, 8, seed)
    source, valid = warp_with_flow(target, gt)
    flow = sift_flow(source, _appearance_change(target, seed))
    if informative_only:
        valid &= _informative(source)
    assert _epe(flow, gt, valid) < limit


def test_subpixel_refinement_lowers_epe():
    target = _photo("astronaut")
    gt = smooth_flow_field(N, N, 3, 7) + np.array([0.45, -0.35], dtype=np.float32)
    source, valid = warp_with_flow(target, gt)
    # the refinement of the full pyramid's integer flow (bp_finest_level = 0; above 0 the flow it
    # starts from is already interpolated, not integer)
    integer = sift_flow(source, target, config=SiftFlowConfig(subpixel=False, bp_finest_level=0))
    refined = sift_flow(source, target, config=SiftFlowConfig(bp_finest_level=0))
    assert np.all(integer == np.round(integer))
    e_int, e_ref = _epe(integer, gt, valid), _epe(refined, gt, valid)
    assert e_ref < 0.75 * e_int, (e_int, e_ref)
    assert e_ref < 0.35


@pytest.mark.parametrize("shape", [(300, 310, 128), (151, 77, 128), (37, 41, 8), (5, 4, 128), (1, 1, 3), (2, 9, 128)])
def test_half_sift_is_the_two_pass_smoothing_and_decimation(shape):
    """The pyramid step (one pass with a ring of x-smoothed rows) against the plain two-pass
    form in numpy: x taps at 2X + t - 2, then y taps, border clamped, float32 sums in tap order,
    +0.5 and truncated to uint8. fastmath may fuse a multiply-add: at most 1 level apart, and on
    almost every entry the same."""
    s = np.random.default_rng(shape[0] * shape[1]).integers(0, 256, shape, dtype=np.uint8)
    k = _half_kernel()
    H, W, _ = shape
    H2, W2 = (H + 1) // 2, (W + 1) // 2
    tmp = np.zeros((H, W2, shape[2]), np.float32)
    for t in range(6):
        tmp += k[t] * s[:, np.clip(2 * np.arange(W2) + t - 2, 0, W - 1)].astype(np.float32)
    acc = np.zeros((H2, W2, shape[2]), np.float32)
    for t in range(6):
        acc += k[t] * tmp[np.clip(2 * np.arange(H2) + t - 2, 0, H - 1)]
    ref = np.clip(acc + np.float32(0.5), 0, 255).astype(np.uint8)
    for n_bands in (1, 3, 64):  # rows split among parallel bands: the same bytes
        out = _half_sift(s, k, n_bands)
        assert out.shape == ref.shape and out.dtype == np.uint8
        diff = np.abs(out.astype(np.int16) - ref)
        assert diff.max() <= 1 and (diff > 0).mean() < 1e-4
        if n_bands == 1:
            first = out
        assert np.array_equal(out, first)


@pytest.mark.parametrize("shape", [(301, 310, 3), (64, 33), (1, 1, 3), (7, 2)])
def test_sum_pool_adds_each_2x2_block(shape):
    """The multigrid's 2 x 2 sum pooling (zero-padded to even sides) is numpy's sum over the block
    axes (within float32 rounding: the order of the additions differs) and the float64 sum rounded,
    on values spread over many magnitudes."""
    rng = np.random.default_rng(len(shape) * shape[0])
    x = (rng.random(shape) * np.exp(rng.normal(0, 3, shape))).astype(np.float32)
    H, W = shape[:2]
    p = np.zeros((H + H % 2, W + W % 2) + shape[2:], np.float32)
    p[:H, :W] = x
    blocks = p.reshape(p.shape[0] // 2, 2, p.shape[1] // 2, 2, *shape[2:])
    out = _sum_pool(x)
    assert out.dtype == np.float32 and out.shape == blocks.shape[:1] + blocks.shape[2:3] + shape[2:]
    np.testing.assert_allclose(out, blocks.sum(axis=(1, 3)), rtol=3e-7, atol=0)
    np.testing.assert_allclose(out, blocks.astype(np.float64).sum(axis=(1, 3)), rtol=3e-7, atol=0)


def test_sum_pool_of_signed_values_is_the_exact_sum_within_rounding():
    """Signed terms (the gradient sums) cancel: against the float64 sum the pooling is within
    float32 rounding of the sum of the block's magnitudes."""
    rng = np.random.default_rng(7)
    x = (rng.normal(0, 1, (120, 91, 3)) * np.exp(rng.normal(0, 2, (120, 91, 3)))).astype(np.float32)
    p = np.zeros((120, 92, 3), np.float64)
    p[:, :91] = x
    blocks = p.reshape(60, 2, 46, 2, 3)
    exact, scale = blocks.sum(axis=(1, 3)), np.abs(blocks).sum(axis=(1, 3))
    assert np.all(np.abs(_sum_pool(x) - exact) <= 2 * np.finfo(np.float32).eps * scale)


def test_pooled_is_one_box_filter_per_channel():
    """The 7 Gauss-Newton terms pooled by one box filter are each channel's own window sums."""
    terms = np.random.default_rng(3).normal(0, 1, (53, 47, 7)).astype(np.float32)
    for k in (1, 3, 5):
        out = _pooled(terms.copy(), k)
        ref = np.stack([cv2.boxFilter(terms[:, :, c], -1, (k, k), normalize=False,
                                      borderType=cv2.BORDER_CONSTANT) for c in range(7)], axis=2)
        assert np.array_equal(out, ref)


def test_gauss_newton_step_is_the_elementwise_solve():
    """The refinement's per-pixel step (numba) against its numpy form: the 2 x 2 damped normal
    equations by Cramer's rule, a singular or NaN determinant taken as 1, the flow clipped to
    +-lim around the integer flow. The same bits."""
    rng = np.random.default_rng(3)
    H, W = 37, 29
    terms = rng.normal(0, 1, (H, W, 7)).astype(np.float32)
    terms[..., 0] = np.abs(terms[..., 0])
    terms[..., 2] = np.abs(terms[..., 2])
    terms[:3, :3, :3] = 0.0  # no data: only the damping is left
    terms[4, 4, 1] = np.nan  # a NaN determinant (b^2 > ac, det <= 0, happens at random on many pixels)
    fu, fv = rng.normal(0, 2, (2, H, W)).astype(np.float32)
    iu, iv = np.rint(fu), np.rint(fv)
    lim = np.float32(1.5)
    a, b, c, e, f = (terms[:, :, i] for i in range(5))
    lam = np.float32(1e-3) * (a + c) + np.float32(1e-6)
    a, c = a + lam, c + lam
    det = a * c - b * b
    det = np.where(det > 0, det, np.float32(1.0))
    ref_u = np.clip(fu + -(c * e - b * f) / det, iu - lim, iu + lim)
    ref_v = np.clip(fv + -(a * f - b * e) / det, iv - lim, iv + lim)
    out_u, out_v = fu.copy(), fv.copy()
    _gauss_newton_step(terms, out_u, out_v, iu, iv, lim)
    np.testing.assert_array_equal(out_u, ref_u)
    np.testing.assert_array_equal(out_v, ref_v)


def test_grayscale_input():
    target = cv2.cvtColor(_photo("coffee"), cv2.COLOR_RGB2GRAY)
    gt = smooth_flow_field(N, N, 6, 8)
    source, valid = warp_with_flow(target, gt)
    assert _epe(sift_flow(source, target), gt, valid) < 1.0


# ---------------------------------------------------------------------------------------------
# dense SIFT against a brute-force per-pixel reference
# ---------------------------------------------------------------------------------------------


def _sift_bruteforce(image: np.ndarray, y: int, x: int, cell: int = 3) -> np.ndarray:
    """Descriptor at one pixel by explicit loops (independent of the vectorized path)."""
    f = image.astype(np.float64) / 255.0
    f = cv2.GaussianBlur(f, (7, 7), 1.0, borderType=cv2.BORDER_REPLICATE)
    if f.ndim == 2:
        f = f[:, :, None]
    H, W, C = f.shape

    def px(yy, xx, c):
        return f[min(max(yy, 0), H - 1), min(max(xx, 0), W - 1), c]

    def bands_at(yy, xx):
        yy, xx = min(max(yy, 0), H - 1), min(max(xx, 0), W - 1)
        best = (-1.0, 0.0, 0.0)
        for c in range(C):
            gx = sum(wy * (px(yy + dy, xx + 1, c) - px(yy + dy, xx - 1, c)) for dy, wy in ((-1, 1), (0, 2), (1, 1)))
            gy = sum(wx * (px(yy + 1, xx + dx, c) - px(yy - 1, xx + dx, c)) for dx, wx in ((-1, 1), (0, 2), (1, 1)))
            m = np.hypot(gx, gy)
            if m > best[0]:
                best = (m, gx, gy)
        m, gx, gy = best
        out = np.zeros(8)
        if m > 0:
            for k in range(8):
                t = 2 * np.pi * k / 8
                out[k] = max(gx / m * np.cos(t) + gy / m * np.sin(t), 0.0) ** 9 * m
        return out

    filt = _cell_filter(cell).astype(np.float64)  # anchored at its centre, correlation

    def cell_at(yy, xx):
        acc = np.zeros(8)
        for a in range(2 * cell + 1):
            for b in range(2 * cell + 1):
                w = filt[a] * filt[b]
                if w:
                    acc += w * bands_at(min(max(yy + a - cell, 0), H - 1), min(max(xx + b - cell, 0), W - 1))
        return acc

    v = np.concatenate(
        [cell_at(min(max(y + i * cell, 0), H - 1), min(max(x + j * cell, 0), W - 1)) for i in range(-1, 3) for j in range(-1, 3)]
    )
    v = v / (np.linalg.norm(v) + 0.01)
    n0 = np.linalg.norm(v)
    t = np.minimum(v, 0.2)
    nt = np.linalg.norm(t)
    t = t * (n0 / nt) if nt > 0 else t
    return np.minimum(t * 255.0, 255.0)


@pytest.mark.parametrize("gray", [False, True])
def test_dense_sift_matches_bruteforce(gray):
    img = _photo("astronaut", 48)
    if gray:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    desc = dense_sift(img)
    assert desc.shape == (48, 48, 128) and desc.dtype == np.uint8
    for y, x in [(0, 0), (5, 40), (24, 24), (47, 13), (30, 47)]:
        ref = _sift_bruteforce(img, y, x)
        np.testing.assert_allclose(desc[y, x].astype(np.float64), ref, atol=1.01)


def test_dense_sift_gain_invariance_and_constant_image():
    img = _photo("chelsea", 96)
    dark = np.clip(img.astype(np.float32) * 0.6 + 0.5, 0, 255).astype(np.uint8)
    a, b = dense_sift(img).astype(np.float32), dense_sift(dark).astype(np.float32)
    textured = a.sum(axis=-1) > 0.5 * np.median(a.sum(axis=-1))
    assert np.abs(a - b)[textured].mean() < 1.5  # entries span 0..~80
    const = dense_sift(np.full((32, 32, 3), 128, np.uint8))
    assert not const.any()


def test_noise_estimate_matches_known_sigma():
    rng = np.random.default_rng(3)
    base = cv2.GaussianBlur(_photo("chelsea", 128).astype(np.float32) / 255.0, (0, 0), 2.0)
    for sigma in (0.01, 0.03):
        noisy = base + rng.normal(0, sigma, base.shape).astype(np.float32)
        assert estimate_noise_sigma(noisy) == pytest.approx(sigma, rel=0.2)


def test_noise_floor_makes_noise_descriptors_small():
    """Low-amplitude noise on a flat image: with the original fixed regularizer (0.01) the
    descriptors are full-strength random vectors (norm ~1); with the noise-relative floor they
    shrink to about 1 / (1 + noise_floor), while a real edge keeps a full-strength descriptor."""
    rng = np.random.default_rng(0)
    img = np.full((64, 64, 3), 0.5, np.float32) + rng.normal(0, 0.01, (64, 64, 3)).astype(np.float32)
    u8 = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    norm = lambda d: np.linalg.norm(d.astype(np.float32), axis=-1) / 255.0  # noqa: E731
    plain = norm(dense_sift(u8))
    floored = norm(dense_sift(u8, noise_floor=3.0))
    assert np.median(plain) > 0.9
    assert np.median(floored) < 0.4
    edge = u8.copy()
    edge[:, 32:] = np.clip(edge[:, 32:].astype(np.int32) + 80, 0, 255).astype(np.uint8)
    assert norm(dense_sift(edge, noise_floor=3.0))[32, 30:34].min() > 0.8


def test_contrast_floor_scales_with_noise_and_dark_regions():
    rng = np.random.default_rng(1)
    flat = np.full((48, 48, 3), 0.5, np.float32)
    lo = contrast_floor(flat + rng.normal(0, 0.01, flat.shape).astype(np.float32), 3, 1.0, 1.0)
    hi = contrast_floor(flat + rng.normal(0, 0.04, flat.shape).astype(np.float32), 3, 1.0, 1.0)
    assert hi.mean() == pytest.approx(4 * lo.mean(), rel=0.25)
    ramp = np.repeat(np.linspace(0.05, 0.95, 48, dtype=np.float32)[None, :, None], 48, 0).repeat(3, 2)
    eps = contrast_floor(ramp, 3, 1.0, 1.0, illumination_sigma=8.0)
    assert eps[:, 5].mean() > 3 * eps[:, 42].mean()  # the log amplifies noise in the dark
    assert np.all(contrast_floor(flat, 3, 1.0, 0.0) == np.float32(0.01))  # off: the original


def test_illumination_normalize_removes_smooth_gain_and_gamma():
    img = _photo("coffee", 128).astype(np.float32) / 255.0
    yy, xx = np.mgrid[:128, :128].astype(np.float32)
    gain = (0.6 + 0.8 * (xx / 127.0)) * (1.1 - 0.3 * np.cos(yy / 40.0))  # smooth, 0.56..1.54
    changed = np.clip(img * gain[..., None], 0, 1)
    a, b = illumination_normalize(img, 8.0), illumination_normalize(changed, 8.0)
    unsat = (changed < 0.98).all(axis=-1) & (img > 0.05).all(axis=-1)
    inner = np.zeros_like(unsat)
    inner[16:-16, 16:-16] = True
    d_gain = np.abs(a - b)[unsat & inner].mean()
    assert d_gain < 0.2 * np.abs(a)[unsat & inner].mean()
    # descriptors on the normalized images agree where the raw images' descriptors do not
    s0, s1 = (dense_sift((x * 255 + 0.5).astype(np.uint8), illumination_sigma=8.0).astype(np.float32)
              for x in (img, changed))
    r0, r1 = (dense_sift((x * 255 + 0.5).astype(np.uint8)).astype(np.float32) for x in (img, changed))
    m = unsat & inner
    assert np.abs(s0 - s1)[m].mean() < np.abs(r0 - r1)[m].mean()
    assert not illumination_normalize(np.full((16, 16, 3), 0.4, np.float32), 8.0).any()


def test_flat_region_filled_smoothly_under_noise_and_gain():
    """The two failure modes of the original on flat regions: noise in the target and a smooth
    gain field over a flat area. A textured frame around a flat centre; the flow in the centre
    must be interpolated from the frame (the field is smooth), not drift."""
    rng = np.random.default_rng(5)
    tex = _photo("astronaut").astype(np.float32)
    target = tex.copy()
    target[32:96, 32:96] = target[32:96, 32:96].mean(axis=(0, 1))
    target = cv2.GaussianBlur(target, (0, 0), 0.7).astype(np.uint8)
    gt = smooth_flow_field(N, N, 6, 11)
    source, valid = warp_with_flow(target, gt)
    yy, xx = np.mgrid[:N, :N].astype(np.float32)
    gain = 0.75 + 0.5 * xx / (N - 1)
    changed = np.clip(target.astype(np.float32) * gain[..., None] + rng.normal(0, 6, target.shape), 0, 255).astype(np.uint8)
    flow = sift_flow(source, changed)
    original = SiftFlowConfig(noise_floor=0, illumination_sigma=0, fill_smoothness=0)
    flow0 = sift_flow(source, changed, config=original)
    centre = np.zeros((N, N), bool)
    centre[40:88, 40:88] = True
    assert np.isfinite(flow).all()
    # interpolating this field over the 48x48 hole has an inherent error of ~2.6 px (measured:
    # DeepFlow 3.2, the membrane fill from the exact flow around the hole 2.6-3.8)
    e, e0 = _epe(flow, gt, valid & centre), _epe(flow0, gt, valid & centre)
    assert e < 3.2 and e < 0.8 * e0, (e, e0)
    assert _epe(flow, gt, valid) < 0.9


# ---------------------------------------------------------------------------------------------
# dual-layer BP against brute-force enumeration
# ---------------------------------------------------------------------------------------------


def _bruteforce_min(D, Ru, Rv, cu, cv, alpha, d):
    H, W, Lv, Lu = D.shape
    active = np.ones((H, W), bool)
    best = np.inf
    pairs = list(itertools.product(range(Lu), range(Lv)))
    for combo in itertools.product(range(len(pairs)), repeat=H * W):
        lu = np.array([pairs[k][0] for k in combo], np.int32).reshape(H, W)
        lv = np.array([pairs[k][1] for k in combo], np.int32).reshape(H, W)
        best = min(best, sift_flow_energy(D, Ru, Rv, cu, cv, lu, lv, active, alpha, d))
    return best


def _random_problem(H, W, Lu, Lv, seed, spread=1):
    rng = np.random.default_rng(seed)
    D = (rng.random((H, W, Lv, Lu)) * 6).astype(np.float32)
    cu = rng.integers(-spread, spread + 1, (H, W)).astype(np.int32)
    cv = rng.integers(-spread, spread + 1, (H, W)).astype(np.int32)
    Ru = _range_term(cu, (Lu - 1) // 2, 0.3)
    Rv = _range_term(cv, (Lv - 1) // 2, 0.3)
    return D, Ru, Rv, cu, cv


@pytest.mark.parametrize("shape,Lu,Lv", [((1, 6), 5, 1), ((6, 1), 1, 5), ((1, 5), 3, 1), ((1, 1), 5, 5)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bp_exact_on_chain(shape, Lu, Lv, seed):
    """With one plane of one label the graph is a chain (or, for one pixel, the single u-v
    edge through the data term): trees, on which min-sum BP is exact."""
    H, W = shape
    D, Ru, Rv, cu, cv = _random_problem(H, W, Lu, Lv, seed)
    alpha, d = 1.5, 2.5  # truncation active: |du| >= 2 costs the cap
    active = np.ones((H, W), bool)
    lu, lv = _dual_layer_bp(D, Ru, Rv, cu, cv, active, alpha, d, 8)
    e_bp = sift_flow_energy(D, Ru, Rv, cu, cv, lu, lv, active, alpha, d)
    assert e_bp == pytest.approx(_bruteforce_min(D, Ru, Rv, cu, cv, alpha, d), abs=1e-4)


def test_bp_on_tiny_loopy_grid_close_to_bruteforce():
    """2x2 pixels x (3 x 3) labels: both layers, every message type, window offsets. The graph
    has cycles, so min-sum BP is not guaranteed exact: measured, it reaches the brute-force
    minimum on 6 of these 8 instances and stays within 25% on the other two."""
    alpha, d = 1.0, 2.0
    active = np.ones((2, 2), bool)
    exact = 0
    for seed in range(8):
        D, Ru, Rv, cu, cv = _random_problem(2, 2, 3, 3, seed)
        lu, lv = _dual_layer_bp(D, Ru, Rv, cu, cv, active, alpha, d, 16)
        e_bp = sift_flow_energy(D, Ru, Rv, cu, cv, lu, lv, active, alpha, d)
        e_min = _bruteforce_min(D, Ru, Rv, cu, cv, alpha, d)
        assert e_min - 1e-4 <= e_bp <= 1.25 * e_min
        exact += e_bp <= e_min + 1e-4
    assert exact >= 6


@pytest.mark.parametrize("forward", [True, False])
def test_sweeps_do_not_depend_on_their_blocking(forward):
    """Rows (columns) are independent chains: any grouping into parallel blocks sends the same
    messages (the block size is a cache tuning, see _ROWS_PER_BLOCK)."""
    rng = np.random.default_rng(3)
    H, W, L, r = 13, 11, 5, 2
    M0 = rng.random((H, W, 4, L)).astype(np.float32)
    U = rng.random((H, W, L)).astype(np.float32)
    c = rng.integers(-2, 3, (H, W)).astype(np.int32)
    active = rng.random((H, W)) > 0.1
    for sweep, n in ((_pass_h, H), (_pass_v, W)):
        ref = M0.copy()
        sweep(ref, U, c, active, r, np.float32(1.0), np.float32(3.0), forward, 1)
        assert not np.array_equal(ref, M0)
        for blocks in (2, 4, n):
            M = M0.copy()
            sweep(M, U, c, active, r, np.float32(1.0), np.float32(3.0), forward, blocks)
            assert np.array_equal(M, ref), (sweep.__name__, blocks)


# ---------------------------------------------------------------------------------------------
# mask, degenerate and bad inputs
# ---------------------------------------------------------------------------------------------


def test_mask_zero_outside_and_accurate_inside():
    target = _photo("astronaut")
    gt = smooth_flow_field(N, N, 8, 9)
    source, valid = warp_with_flow(target, gt)
    yy, xx = np.mgrid[:N, :N]
    mask = (yy - 64) ** 2 + (xx - 60) ** 2 < 45**2
    mask[60:70, 55:65] = False  # a hole
    flow = sift_flow(source, target, mask=mask)
    assert np.all(flow[~mask] == 0.0)
    assert _epe(flow, gt, valid & mask) < 1.0


def test_constant_images_give_zero_flow():
    img = np.full((64, 64, 3), 77, np.uint8)
    flow = sift_flow(img, img.copy())
    assert np.isfinite(flow).all() and not flow.any()
    flow = sift_flow(img, np.full((64, 64, 3), 200, np.uint8))
    assert np.isfinite(flow).all()


def test_bad_inputs_raise_input_error():
    a = np.zeros((32, 32, 3), np.uint8)
    with pytest.raises(InputError, match=r"source has shape \(32, 32, 3\) and target \(32, 40, 3\)"):
        sift_flow(a, np.zeros((32, 40, 3), np.uint8))
    with pytest.raises(InputError, match="dtype float32; expected uint8"):
        sift_flow(a.astype(np.float32), a)
    with pytest.raises(InputError, match=r"shape \(32, 32, 4\); expected \(H, W, 3\) or \(H, W\)"):
        sift_flow(np.zeros((32, 32, 4), np.uint8), a)
    with pytest.raises(InputError, match="target is a list"):
        sift_flow(a, [[0]])
    with pytest.raises(InputError, match="expected at least 4x4"):
        sift_flow(np.zeros((2, 2), np.uint8), np.zeros((2, 2), np.uint8))
    with pytest.raises(InputError, match=r"mask has shape \(16, 16\); expected \(32, 32\)"):
        sift_flow(a, a, mask=np.ones((16, 16), bool))
    with pytest.raises(InputError, match="expected a bool array"):
        sift_flow(a, a, mask=np.ones((32, 32), np.uint8))
    with pytest.raises(InputError, match="mask is all False"):
        sift_flow(a, a, mask=np.zeros((32, 32), bool))
    with pytest.raises(InputError, match="config is a dict; expected SiftFlowConfig"):
        sift_flow(a, a, config={"alpha": 1.0})
    assert issubclass(InputError, ValueError)


def test_config_defaults_frozen_documented():
    cfg = SiftFlowConfig()
    assert (cfg.alpha, cfg.d, cfg.eta, cfg.n_levels, cfg.wsize, cfg.top_wsize) == (2.0, 40.0, 0.005, 4, 2, 10)
    assert (cfg.n_top_iterations, cfg.n_iterations, cfg.cell_size) == (40, 8, 3)
    assert cfg.iteration_schedule == "coarse_heavy" and cfg.noise_floor > 0 and cfg.illumination_sigma > 0
    with pytest.raises(Exception):
        cfg.alpha = 3.0  # frozen
    for name, field in SiftFlowConfig.model_fields.items():
        assert field.description, name


# ---------------------------------------------------------------------------------------------
# flows on reduced images (AlignConfig.flow_max_side)
# ---------------------------------------------------------------------------------------------


def test_flow_reduction_is_the_smallest_power_of_two_that_fits():
    from consistentex.align.pairs import flow_reduction

    assert flow_reduction(256, 256, 256) == 1
    assert flow_reduction(257, 100, 256) == 2
    assert flow_reduction(512, 512, 256) == 2
    assert flow_reduction(384, 640, 256) == 4
    assert flow_reduction(1024, 1024, 256) == 4
    assert flow_reduction(4096, 4096, None) == 1


def _known_warp_case(name: str, amp: float, seed: int, appearance: bool, n: int = 256):
    """``source, target, valid``: ``_photo(name)`` warped by a known smooth flow of amplitude
    ``amp`` (the ground truth, returned first), the target optionally with an appearance change;
    ``valid`` leaves out spot's flat regions."""
    target = _photo(name, n)
    gt = smooth_flow_field(n, n, amp, seed)
    source, valid = warp_with_flow(target, gt)
    if appearance:
        target = _appearance_change(target, seed)
    if name == "spot":
        valid &= _informative(source)
    return gt, source, target, valid


@pytest.mark.parametrize("name,amp,seed,appearance", [("astronaut", 6, 0, False), ("coffee", 8, 1, False),
                                                       ("astronaut", 6, 2, True), ("spot", 6, 3, False)])
def test_reduced_flow_recovers_a_known_warp_up_to_the_reduced_grid(name, amp, seed, appearance):
    """At 256 px, the flow of the images reduced twice, brought back to full size, recovers the
    known warp up to the sub-pixel precision of the reduced grid, and is exactly 0 outside the
    mask (measured: astronaut 0.23 against 0.15 px at full size, coffee 0.81 against 0.38)."""
    from consistentex.align.pairs import reduced_sift_flow

    n = 256
    gt, source, target, valid = _known_warp_case(name, amp, seed, appearance, n)
    mask = np.zeros((n, n), bool)
    mask[20:236, 30:226] = True
    valid &= mask
    full = reduced_sift_flow(source, target, mask, None, 1)
    np.testing.assert_array_equal(full, sift_flow(source, target, mask=mask))
    half = reduced_sift_flow(source, target, mask, None, 2)
    assert half.shape == (n, n, 2) and half.dtype == np.float32 and np.isfinite(half).all()
    assert not half[~mask].any()
    e_full, e_half, e_zero = _epe(full, gt, valid), _epe(half, gt, valid), _epe(np.zeros_like(gt), gt, valid)
    print(f"{name} EPE full {e_full:.3f} half {e_half:.3f} zero flow {e_zero:.3f}")
    assert e_half < 0.3 * e_zero
    # the sub-pixel precision is the reduced grid's, whose pixels are 2 px here: allow 0.5 px
    # more error than at full size
    assert e_half < e_full + 0.5, (e_half, e_full)


def test_reduced_flow_of_a_mask_too_thin_to_survive_is_zero():
    from consistentex.align.pairs import reduced_sift_flow

    img = _photo("astronaut", 64)
    mask = np.zeros((64, 64), bool)
    mask[10:50, 20] = True  # one pixel wide: covers 1/4 of every 4 x 4 block it crosses
    out = reduced_sift_flow(img, np.roll(img, 1, axis=1), mask, None, 4)
    assert out.shape == (64, 64, 2) and not out.any()


@pytest.mark.parametrize("name,amp,seed,appearance", [("astronaut", 6, 0, False), ("coffee", 8, 1, False),
                                                       ("chelsea", 10, 4, True), ("spot", 6, 3, False)])
def test_bp_above_full_resolution_is_as_accurate_as_the_full_pyramid(name, amp, seed, appearance):
    """The default ``bp_finest_level = 1`` (BP down to half resolution, then the full-resolution
    Gauss-Newton refinement) against the released code's full pyramid (0), on known warps at
    256 px: as accurate (measured at 256 and 512 px: within 0.02 px, better on three of four)."""
    gt, source, target, valid = _known_warp_case(name, amp, seed, appearance)
    assert SiftFlowConfig().bp_finest_level == 1
    e = {lv: _epe(sift_flow(source, target, config=SiftFlowConfig(bp_finest_level=lv)), gt, valid) for lv in (0, 1)}
    e_zero = _epe(np.zeros_like(gt), gt, valid)
    print(name, {k: round(v, 3) for k, v in e.items()}, round(e_zero, 3))
    assert e[1] < 0.2 * e_zero
    assert e[1] < e[0] + 0.05, e
