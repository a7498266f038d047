"""Pairwise residual flows f_ij / f_ji against ground truth: a known drift of one view."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import ndimage

from consistentex.align.pairs import ERODE_PX, overlapping_pairs, pair_flow, pair_mask
from consistentex.correspond import correspondence, overlap_fractions
from consistentex.errors import InputError
from consistentex.perturb import apply_drift, smooth_random_field

from ..conftest import mesh_path

pytestmark = pytest.mark.gl

S = 128
I, J = 0, 1  # neighbouring azimuths of the default rig's first ring (~35-60 % overlap)
DRIFT_PX = 5.0


@pytest.fixture(scope="module")
def scene():
    """spot's geometry at 128x128, coloured by the 3D procedural solid texture.

    spot's own texture is mostly flat white: there SIFT Flow has no data term and its small-
    displacement term keeps the flow near 0 whatever the drift (a limitation of SIFT Flow, not of
    the pair machinery; see test_spot_texture_pair_no_worse_than_direct_sift_flow). The solid
    texture has detail everywhere and is view-consistent (a function of the 3D point).
    """
    from consistentex.mesh import load_mesh
    from consistentex.procedural import solid_texture
    from consistentex.render import render_gbuffers
    from consistentex.rig import RigConfig, default_rig

    mesh = load_mesh(mesh_path("spot", "spot_triangulated.obj"), texture=mesh_path("spot", "spot_texture.png"))
    cams = default_rig(RigConfig(width=S, height=S))
    gb = render_gbuffers(mesh, cams, albedo=lambda p: solid_texture(p, seed=0))
    tex = render_gbuffers(mesh, cams).albedo  # spot's own texture
    return mesh, cams, gb, tex


def _drift(mask: np.ndarray, amp: float, seed: int = 1) -> np.ndarray:
    d = smooth_random_field(S, S, 3, 2, np.random.default_rng(seed)).astype(np.float32)
    return (d / np.abs(d).max() * amp * mask[..., None]).astype(np.float32)


def _expected_f_ij(mesh, gb, cams, i, j, d):
    """f_ij in view i's frame when view j was drifted by ``d`` (output(x) = input(x + d(x))).

    View i's pixel p shows the point seen at g(p) in view j's clean image. In the drifted image
    that content sits at s with s + d(s) = g(p) (fixed point), and view j's pixel s is
    warped_j's pixel g_ji(s); so f_ij(p) = g_ji(s) - p. Returns the flow and where it is defined
    (s lands well inside the j->i overlap).
    """
    g, _ = correspondence(mesh, gb, cams, i, j)
    g_ji, ov_ji = correspondence(mesh, gb, cams, j, i)
    s = g.copy()
    for _ in range(8):
        s = g - cv2.remap(d, s[..., 0], s[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    back = cv2.remap(g_ji, s[..., 0], s[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    yy, xx = np.mgrid[0:S, 0:S].astype(np.float32)
    inner = ndimage.binary_erosion(ov_ji, np.ones((3, 3), bool), iterations=2)
    xi = np.clip(np.rint(s[..., 0]).astype(int), 0, S - 1)
    yi = np.clip(np.rint(s[..., 1]).astype(int), 0, S - 1)
    return back - np.stack([xx, yy], -1), inner[yi, xi]


def _epe(f, g, sel):
    return float(np.hypot(*(f - g)[sel].T).mean())


@pytest.fixture(scope="module")
def drifted(scene):
    mesh, cams, gb, _ = scene
    d = _drift(gb.mask[J], DRIFT_PX)
    images = gb.albedo.copy()
    images[J] = apply_drift(gb.albedo[J], d, gb.mask[J])
    return d, images, pair_flow(mesh, gb, cams, images, I, J)


def test_drift_recovered_in_both_frames(scene, drifted):
    """The drift is recovered in both frames, about as well as SIFT Flow recovers it with no warp
    at all (so the thresholds follow SIFT Flow's own accuracy, which is being tuned elsewhere)."""
    from consistentex.align.sift_flow import sift_flow

    mesh, cams, gb, _ = scene
    d, images, pf = drifted
    assert pf.f_ij.shape == pf.f_ji.shape == (S, S, 2) and pf.f_ij.dtype == pf.f_ji.dtype == np.float32
    assert pf.mask_i.sum() > 300 and pf.mask_j.sum() > 300
    # f_ji lives in the drifted view's own frame: there it is the drift itself.
    zero_ji = _epe(np.zeros_like(d), d, pf.mask_j)
    epe_ji = _epe(pf.f_ji, d, pf.mask_j)
    direct = _epe(sift_flow(images[J], gb.albedo[J], mask=pf.mask_j), d, pf.mask_j)
    # f_ij: the drift carried into view i's frame through the correspondence.
    want, ok = _expected_f_ij(mesh, gb, cams, I, J, d)
    sel = pf.mask_i & ok
    zero_ij = _epe(np.zeros_like(want), want, sel)
    epe_ij = _epe(pf.f_ij, want, sel)
    print(f"EPE f_ji {epe_ji:.3f} (zero flow {zero_ji:.3f}, SIFT Flow without warp {direct:.3f}), "
          f"f_ij {epe_ij:.3f} (zero flow {zero_ij:.3f}), pixels {pf.mask_j.sum()} / {sel.sum()}")
    assert zero_ji > 1.5
    assert epe_ji < 0.5 * zero_ji and epe_ji < direct + 0.3, (epe_ji, zero_ji, direct)
    assert sel.sum() > 0.6 * pf.mask_i.sum()
    assert epe_ij < 0.6 * zero_ij and epe_ij < direct + 0.6, (epe_ij, zero_ij, direct)


def test_drift_residual_matches_both_references(scene, drifted):
    """drift_residual against (a) what the surface itself says, for a drifted view j: view i's
    pixel p and the drifted view j brought into view i (warped_j, by the geometry) at p + f(p)
    show the same 3D point; (b) the drift itself for a drifted view i (p + d(p) goes to view j
    and back: identity)."""
    from consistentex.align.pairs import drift_residual
    from consistentex.render import surface_points

    mesh, cams, gb, _ = scene
    d, _, _ = drifted
    got, valid = drift_residual(mesh, gb, cams, I, J, drift_j=d)
    _, ok = _expected_f_ij(mesh, gb, cams, I, J, d)
    assert valid.sum() > 0.9 * (ok & valid).sum() and valid.sum() > 300

    # (a) point maps: view i's, and view j's as the drifted image shows it, output(x) = clean(x + d(x))
    def remap(a, pos):
        return cv2.remap(np.ascontiguousarray(a, np.float32), np.ascontiguousarray(pos[..., 0], np.float32),
                         np.ascontiguousarray(pos[..., 1], np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    yy, xx = np.mgrid[0:S, 0:S].astype(np.float32)
    grid = np.stack([xx, yy], -1)
    P_i = surface_points(mesh, gb.face_id[I], gb.bary[I])
    P_j = surface_points(mesh, gb.face_id[J], gb.bary[J])
    drifted_j = remap(P_j, grid + d)
    g, _ = correspondence(mesh, gb, cams, I, J)
    warped_j = remap(drifted_j, g)  # view j brought into view i: warped_j(x) = drifted_j(g(x))
    err_f = np.linalg.norm(remap(warped_j, grid + got) - P_i, axis=-1)[valid]
    err_0 = np.linalg.norm(warped_j - P_i, axis=-1)[valid]
    pixel = float(np.median(gb.depth[I][gb.mask[I]])) / float(cams[I].K[0, 0])  # footprint, unit frame
    assert np.median(err_0) > 2 * pixel  # the drift (up to 5 px) moves the content several pixels
    # bilinear lookups of the point maps next to depth edges mix two surfaces: a robust test
    close = float(np.mean(err_f < 0.5 * pixel))
    assert np.median(err_f) < 0.15 * pixel and close > 0.8, (np.median(err_f) / pixel, close)
    back, v2 = drift_residual(mesh, gb, cams, J, I, drift_i=d)
    inner = v2 & ndimage.binary_erosion(gb.mask[J], np.ones((3, 3), bool), iterations=3)
    assert inner.sum() > 300
    assert _epe(back, d, inner) < 0.1  # round trip through two correspondences: sub-pixel
    zero, v0 = drift_residual(mesh, gb, cams, I, J)
    _, overlap = correspondence(mesh, gb, cams, I, J)
    # no drift: g_ji(g(p)) - p, which the validity test bounds by 0.5 px; its mean is far below
    # the bound. At 128 x 128 the 2-px erosion of the j -> i overlap leaves 46% of the overlap.
    assert v0.sum() > 0.4 * overlap.sum()
    assert np.hypot(*zero[v0].T).mean() < 0.05


def test_flow_is_zero_outside_masks(drifted):
    _, _, pf = drifted
    assert not pf.f_ij[~pf.mask_i].any()
    assert not pf.f_ji[~pf.mask_j].any()
    assert pf.seconds > 0


def test_no_drift_gives_near_zero_flow(scene):
    mesh, cams, gb, _ = scene
    pf = pair_flow(mesh, gb, cams, gb.albedo, I, J)
    assert np.hypot(*pf.f_ij[pf.mask_i].T).mean() < 0.35
    assert np.hypot(*pf.f_ji[pf.mask_j].T).mean() < 0.35


def test_spot_texture_pair_no_worse_than_direct_sift_flow(scene):
    """On spot's flat texture SIFT Flow itself recovers only part of a drift; the warp through
    the correspondence must not add to that error (compare with SIFT Flow run directly between
    the drifted view and its clean self, no warp involved)."""
    from consistentex.align.sift_flow import sift_flow

    mesh, cams, gb, tex = scene
    d = _drift(gb.mask[J], DRIFT_PX)
    images = tex.copy()
    images[J] = apply_drift(tex[J], d, gb.mask[J])
    pf = pair_flow(mesh, gb, cams, images, I, J)
    direct = sift_flow(images[J], tex[J], mask=pf.mask_j)
    assert _epe(pf.f_ji, d, pf.mask_j) < _epe(direct, d, pf.mask_j) + 0.3


def test_overlapping_pairs_match_overlap_fractions(scene):
    mesh, cams, gb, _ = scene
    views = [0, 1, 2, 4, 8, 9]
    frac = overlap_fractions(mesh, gb, cams)  # 128 x 128 views: the default stride is 1
    want = [(a, b) for k, a in enumerate(views) for b in views[k + 1:] if max(frac[a, b], frac[b, a]) >= 0.05]
    got = overlapping_pairs(mesh, gb, cams, views, min_fraction=0.05)
    assert got == want
    assert all(a < b for a, b in got) and (0, 4) not in got  # opposite azimuths: no overlap
    assert overlapping_pairs(mesh, gb, cams, views, min_fraction=1.0) == []
    assert len(overlapping_pairs(mesh, gb, cams, views, min_fraction=0.0)) >= len(got)
    assert overlapping_pairs(mesh, gb, cams, [9, 1, 0, 1], min_fraction=0.05) == overlapping_pairs(mesh, gb, cams, [0, 1, 9])
    with pytest.raises(InputError):
        overlapping_pairs(mesh, gb, cams, [0, 99])
    with pytest.raises(InputError):
        overlapping_pairs(mesh, gb, cams, [0, 1], min_fraction=1.5)


def test_max_neighbours_keeps_each_views_largest_overlaps(scene):
    from consistentex.align.pairs import pair_overlaps

    mesh, cams, gb, _ = scene
    views = list(range(gb.n_views))
    every, area = pair_overlaps(mesh, gb, cams, views, min_fraction=0.0)
    for k in (1, 2, 3):
        got = overlapping_pairs(mesh, gb, cams, views, min_fraction=0.0, max_neighbours=k)
        # reference: per view, rank its pairs by area by hand; a pair stays if either view keeps it
        want = set()
        for v in views:
            mine = sorted((p for p in every if v in p), key=lambda p: -area[every.index(p)])
            want |= set(mine[:k])
        assert set(got) == want and got == sorted(got)
        assert all(sum(v in p for p in got) >= min(k, sum(v in p for p in every)) for v in views)
    assert overlapping_pairs(mesh, gb, cams, views, min_fraction=0.0, max_neighbours=10 ** 3) == every
    with pytest.raises(InputError, match="max_neighbours"):
        overlapping_pairs(mesh, gb, cams, views, max_neighbours=0)


def test_overlap_fractions_on_a_pixel_grid_estimate_the_full_ones(scene):
    mesh, cams, gb, _ = scene
    full = overlap_fractions(mesh, gb, cams)
    # 128 x 128 views, ~3000 foreground pixels each; stride 2 keeps a quarter of them (measured
    # 0.033 at most; at 512 x 512 stride 4 is within 0.006)
    est = overlap_fractions(mesh, gb, cams, stride=2)
    assert np.allclose(np.diag(est), 1.0)
    assert np.abs(est - full).max() < 0.05
    with pytest.raises(InputError, match="stride"):
        overlap_fractions(mesh, gb, cams, stride=0)


def test_mask_is_overlap_minus_silhouette_bands(scene):
    mesh, cams, gb, _ = scene
    coords, overlap = correspondence(mesh, gb, cams, I, J)
    assert pair_mask(overlap, coords, gb.mask[I], gb.mask[J], erode_px=0).sum() == overlap.sum()
    m = pair_mask(overlap, coords, gb.mask[I], gb.mask[J])
    assert m.sum() < overlap.sum() and not (m & ~overlap).any()
    # at least ERODE_PX pixels (chessboard distance) from view i's background ...
    dist_i = ndimage.distance_transform_cdt(gb.mask[I], metric="chessboard")
    assert dist_i[m].min() > ERODE_PX
    # ... and the warp never reads view j's background: all four bilinear taps are foreground.
    x, y = coords[m, 0], coords[m, 1]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    for dy in (0, 1):
        for dx in (0, 1):
            assert gb.mask[J][y0 + dy, x0 + dx].all()
    # a wider band removes more; a focus mask is intersected.
    assert pair_mask(overlap, coords, gb.mask[I], gb.mask[J], erode_px=4).sum() < m.sum()
    focus = np.zeros((S, S), bool)
    focus[:, : S // 2] = True
    mf = pair_mask(overlap, coords, gb.mask[I], gb.mask[J], focus=focus)
    assert np.array_equal(mf, m & focus)


def test_focus_masks_restrict_the_flows(scene, drifted):
    from consistentex.align.sift_flow import SiftFlowConfig

    mesh, cams, gb, _ = scene
    _, images, _ = drifted
    fi = np.zeros((S, S), bool)
    fi[S // 2:] = True
    fj = np.zeros((S, S), bool)
    fj[:, S // 2:] = True
    quick = SiftFlowConfig(n_levels=2, n_top_iterations=10, n_iterations=8)
    pf = pair_flow(mesh, gb, cams, images, I, J, focus_i=fi, focus_j=fj, config=quick)
    assert pf.mask_i.any() and not (pf.mask_i & ~fi).any()
    assert pf.mask_j.any() and not (pf.mask_j & ~fj).any()
    assert not pf.f_ij[~pf.mask_i].any() and not pf.f_ji[~pf.mask_j].any()


def test_pair_with_nothing_to_align_is_empty(scene):
    """An empty O_ij (no overlap left after focus and erosion) gives empty masks and zero flows,
    not the InputError sift_flow raises on an all-False mask."""
    mesh, cams, gb, _ = scene
    none = np.zeros((S, S), bool)
    pf = pair_flow(mesh, gb, cams, gb.albedo, I, J, focus_i=none, focus_j=none)
    assert not pf.mask_i.any() and not pf.mask_j.any()
    assert not pf.f_ij.any() and not pf.f_ji.any()


def test_bad_inputs(scene):
    mesh, cams, gb, _ = scene
    with pytest.raises(InputError, match="different"):
        pair_flow(mesh, gb, cams, gb.albedo, 1, 1)
    with pytest.raises(InputError, match="uint8"):
        pair_flow(mesh, gb, cams, gb.albedo.astype(np.float32), 0, 1)
    with pytest.raises(InputError, match="out of range"):
        pair_flow(mesh, gb, cams, gb.albedo, 0, 99)
    with pytest.raises(InputError, match="focus_i"):
        pair_flow(mesh, gb, cams, gb.albedo, 0, 1, focus_i=np.ones((4, 4), bool))
    with pytest.raises(InputError, match="camera"):
        pair_flow(mesh, gb, cams[:3], gb.albedo, 0, 1)


def test_the_silhouette_erosion_is_scipys():
    """``pairs._erode`` (OpenCV) against ``scipy.ndimage.binary_erosion`` with the 3 x 3 square,
    the outside counting as background, on blobs touching the image border."""
    from consistentex.align.pairs import _erode

    rng = np.random.default_rng(5)
    for trial in range(8):
        m = ndimage.binary_dilation(rng.random((61, 83)) < 0.03, iterations=4)
        m[0, ::3] = True
        m[:, -1] = trial % 2 == 0
        for px in (0, 1, 2, 3):
            want = m if px == 0 else ndimage.binary_erosion(m, structure=np.ones((3, 3), bool), iterations=px,
                                                            border_value=0)
            got = _erode(m, px)
            assert got.dtype == bool and np.array_equal(got, want), (trial, px)


def test_the_warp_into_a_window_is_the_whole_warp_there(scene, drifted):
    """``warped_into(..., window=)`` (what the pair flows compute) gives the pixels of the whole
    warp inside the window, for windows smaller than, across and beyond the overlap."""
    from consistentex.align.pairs import flow_window, warped_into

    mesh, cams, gb, _ = scene
    _, images, _ = drifted
    for a, b in ((I, J), (J, I), (0, 3)):
        coords, overlap = correspondence(mesh, gb, cams, a, b)
        full = warped_into(mesh, gb, cams, images, a, b, coords, overlap)
        y0, y1, x0, x1 = flow_window(overlap, 0)
        for w in ((y0, y1, x0, x1), (y0 + 5, y0 + 30, x0 + 3, x1 - 4), (0, S, 0, S), flow_window(overlap, 24)):
            got = warped_into(mesh, gb, cams, images, a, b, coords, overlap, window=w)
            assert np.array_equal(got[w[0]:w[1], w[2]:w[3]], full[w[0]:w[1], w[2]:w[3]]), (a, b, w)
        assert (full[y0:y1, x0:x1] != images[a][y0:y1, x0:x1]).any()  # the warp changed something there
