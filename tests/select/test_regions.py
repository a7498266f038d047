"""The selection of view regions (consistentex.select.regions) against patches pasted by this
test's own code, whose pixels are known."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from consistentex.correspond import correspondence, visible_in
from consistentex.errors import InputError
from consistentex.render import GBuffers, restrict_gbuffers
from consistentex.select.config import SelectConfig
from consistentex.select.regions import inconsistent_regions

pytestmark = pytest.mark.gl


def _ellipse(mask: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """An ellipse around a random object pixel grown to ``fraction`` of the object."""
    rng = np.random.default_rng(seed)
    ys, xs = np.nonzero(mask)
    c = rng.integers(len(ys))
    yy, xx = np.mgrid[: mask.shape[0], : mask.shape[1]]
    r2 = (xx - xs[c]) ** 2 + ((yy - ys[c]) / 0.7) ** 2
    return (r2 <= np.sort(r2[mask])[int(fraction * mask.sum())]) & mask


def _repaint(image: np.ndarray, region: np.ndarray) -> np.ndarray:
    """The region's colours hue-rotated by 120 degrees and brightness inverted: plausible, wrong."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
    hsv[..., 0] = (hsv[..., 0].astype(np.int32) + 60) % 180
    hsv[..., 2] = 255 - hsv[..., 2] // 2
    out = image.copy()
    out[region] = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[region]
    return out


@pytest.fixture(scope="module")
def spot160(spot):
    """spot seen by the default rig at 160 x 160 (a patch of a quarter of a 96-px view is
    about as wide as the opening that drops thin residues)."""
    from consistentex.render import render_gbuffers
    from consistentex.rig import RigConfig, default_rig

    cams = default_rig(RigConfig(width=160, height=160))
    return spot, cams, render_gbuffers(spot, cams)


@pytest.fixture(scope="module")
def patched(spot160):
    mesh, cams, gb = spot160
    images = gb.albedo.copy()
    truth = np.zeros(gb.mask.shape, dtype=bool)
    for v, frac in ((3, 0.25), (10, 0.35)):
        truth[v] = _ellipse(gb.mask[v], frac, seed=v)
        images[v] = _repaint(images[v], truth[v])
    return mesh, cams, gb, images, truth


def test_pasted_patches_are_cut_out_and_the_clean_views_keep_everything(patched):
    mesh, cams, gb, images, truth = patched
    res = inconsistent_regions(mesh, gb, cams, images)
    assert res.usable.shape == gb.mask.shape and not (res.usable & ~gb.mask).any()
    assert not (res.usable & res.regions).any()
    for v in (3, 10):
        changed = truth[v] & (np.abs(images[v].astype(int) - gb.albedo[v].astype(int)).max(-1) > 40)
        judged = changed & res.judged[v]  # what other views see at least twice
        assert judged.sum() > 100
        recall = (res.regions[v] & judged).sum() / judged.sum()
        spill = (res.regions[v] & ~truth[v]).sum() / gb.mask[v].sum()
        assert recall > 0.8, (v, recall)
        assert spill < 0.1, (v, spill)  # the dilation's fringe only
    clean = [v for v in range(len(cams)) if v not in (3, 10)]
    assert res.fraction()[clean].max() == 0.0


def test_clean_views_lit_differently_and_drifted_lose_nothing(spot160):
    """Colour-adjusted views differ by a few levels and a pixel of drift: no region is cut."""
    mesh, cams, gb = spot160
    rng = np.random.default_rng(0)
    images = gb.albedo.astype(np.float64)
    for v in range(len(images)):
        images[v] = images[v] * rng.uniform(0.95, 1.05, 3)
        images[v] = cv2.warpAffine(images[v], np.float64([[1, 0, rng.uniform(-1, 1)], [0, 1, rng.uniform(-1, 1)]]),
                                   images[v].shape[1::-1], borderMode=cv2.BORDER_REPLICATE)
    res = inconsistent_regions(mesh, gb, cams, np.clip(np.round(images), 0, 255).astype(np.uint8))
    assert res.regions.sum() == 0


def test_two_views_alone_cannot_say_which_is_wrong(patched):
    mesh, cams, gb, images, truth = patched
    idx = [3, 4]
    sub = GBuffers(gb.face_id[idx], gb.bary[idx], gb.depth[idx], gb.normal[idx], gb.mask[idx])
    res = inconsistent_regions(mesh, sub, [cams[i] for i in idx], images[idx])
    assert not res.judged.any() and not res.regions.any()


def test_a_view_mask_limits_what_the_view_says(patched):
    """The patched view with its patch masked off (as an imported view's mask would) loses nothing
    more, and the others are judged without its pixels there."""
    mesh, cams, gb, images, truth = patched
    masks = gb.mask & ~truth
    res = inconsistent_regions(mesh, gb, cams, images, masks=masks)
    assert not (res.usable & truth).any()
    assert res.fraction().max() == 0.0


def test_restricted_gbuffers_never_see_a_cut_pixel(spot_render):
    mesh, cams, gb = spot_render
    usable = gb.mask.copy()
    usable[1, :, : gb.mask.shape[2] // 2] = False  # the left half of view 1 cut out
    r = restrict_gbuffers(gb, usable)
    assert (r.mask == (gb.mask & usable)).all() and (r.face_id[~r.mask] == -1).all()
    # correspondences from view 0 into view 1 land only on its usable pixels, and are those of
    # the whole G-buffers there (a brute-force lookup of the same points)
    coords, overlap = correspondence(mesh, r, cams, 0, 1)
    full_coords, full_overlap = correspondence(mesh, gb, cams, 0, 1)
    xi = np.clip(np.round(full_coords[..., 0]), 0, gb.mask.shape[2] - 1).astype(int)
    yi = np.clip(np.round(full_coords[..., 1]), 0, gb.mask.shape[1] - 1).astype(int)
    expect = full_overlap & usable[1][yi, xi]
    assert (overlap == expect).all() and expect.sum() > 50
    pts = gb.points(mesh, 1)[gb.mask[1]]
    nrm = gb.normal[1][gb.mask[1]]
    _, vis = visible_in(pts, nrm, cams[1], r.depth[1], r.mask[1])
    assert not vis[~usable[1][gb.mask[1]]].any() and vis[usable[1][gb.mask[1]]].mean() > 0.95
    with pytest.raises(InputError, match="usable masks"):
        restrict_gbuffers(gb, usable[:2])


def test_wrong_inputs_say_what_is_wrong(spot_render):
    mesh, cams, gb = spot_render
    with pytest.raises(InputError, match="uint8"):
        inconsistent_regions(mesh, gb, cams, gb.albedo.astype(np.float32))
    with pytest.raises(InputError, match="one camera per view"):
        inconsistent_regions(mesh, gb, cams[:3], gb.albedo)


def test_the_region_settings_change_the_result_as_documented(patched):
    mesh, cams, gb, images, truth = patched
    base = inconsistent_regions(mesh, gb, cams, images).regions.sum()
    assert inconsistent_regions(mesh, gb, cams, images, config=SelectConfig(region_min_fraction=0.9)).regions.sum() == 0
    assert inconsistent_regions(mesh, gb, cams, images, config=SelectConfig(region_threshold=1.0)).regions.sum() == 0
    assert base > 0


def test_the_region_cut_runs_with_the_selection_and_the_alignment_of_full_only():
    """``--no-select`` and ``--no-align`` turn it off, and so does a baseline; with
    ``selection.views=false`` Stage II keeps every candidate and only the regions are selected."""
    from types import SimpleNamespace

    from consistentex.config import load_config
    from consistentex.tasks.sift_pairs import regions_on, regions_salt
    from consistentex.tasks.stages import compute_select

    def ctx(*sets, method="full"):
        return SimpleNamespace(config=load_config(None, list(sets), method=method), cameras=lambda: [None] * 5)

    assert regions_on(ctx()) and regions_salt(ctx()).startswith(":regions")
    for off in (ctx("select=false"), ctx("alternation.align=false"), ctx("selection.regions=false"),
                ctx(method="mvs"), ctx("select=true", method="average")):
        assert not regions_on(off) and regions_salt(off) == ""
    assert regions_salt(ctx("selection.region_threshold=0.2")) != regions_salt(ctx())
    views_off = ctx("selection.views=false")
    assert regions_on(views_off)
    out = compute_select(views_off, 0)
    assert out.arrays["indices"].tolist() == [0, 1, 2, 3, 4] and out.attrs == {"enabled": True, "views": False}


def test_large_views_are_judged_too(spot):
    """Overlaps of more than 32767 pixels (OpenCV's remap refuses maps that long): two 512-px
    views and a third, one of them patched, run and cut the patch."""
    from consistentex.render import render_gbuffers
    from consistentex.rig import RigConfig, default_rig

    cams = default_rig(RigConfig(width=512, height=512, n_azimuth=12, elevations_deg=[10.0], top=False, bottom=False))
    cams = cams[:3]
    gb = render_gbuffers(spot, cams)
    images = gb.albedo.copy()
    region = _ellipse(gb.mask[1], 0.25, seed=1)
    images[1] = _repaint(images[1], region)
    res = inconsistent_regions(spot, gb, cams, images)
    assert correspondence(spot, gb, cams, 1, 0)[1].sum() > 40000
    assert res.fraction()[1] > 0.05 and res.fraction()[[0, 2]].max() == 0.0


def test_the_fused_disagreement_count_matches_the_numpy_formula():
    """``_count_disagreements`` (one numba pass) against step 2 of the module doc written with
    ``sampling.bilinear`` (border replicated), coordinates inside, on and outside the image."""
    from consistentex.sampling import bilinear
    from consistentex.select.regions import _count_disagreements

    rng = np.random.default_rng(3)
    H, W, h, w = 23, 31, 17, 19
    lo = rng.random((h, w, 3), dtype=np.float32) * 0.6
    hi = lo + rng.random((h, w, 3), dtype=np.float32) * 0.3
    mine = rng.random((H, W, 3), dtype=np.float32)
    coords = np.stack([rng.uniform(-2, w + 1, (H, W)), rng.uniform(-2, h + 1, (H, W))], -1).astype(np.float32)
    coords[0, :, 0] = np.arange(W) % w  # integer positions, the last row and column included
    overlap = rng.random((H, W)) < 0.7
    thr2 = 0.1 ** 2
    seen = np.full((H, W), 2, np.int32)
    disagree = np.ones((H, W), np.int32)
    _count_disagreements(coords, overlap, lo, hi, mine, thr2, seen, disagree)
    ys, xs = np.nonzero(overlap)
    c = coords[ys, xs].astype(np.float64)
    a, b = (bilinear(r.astype(np.float64), c[:, 0], c[:, 1], border="replicate") for r in (lo, hi))
    m = mine[ys, xs]
    d2 = (np.maximum(a - m, 0) ** 2 + np.maximum(m - b, 0) ** 2).sum(-1)
    want_seen = np.full((H, W), 2, np.int32)
    want_seen[ys, xs] += 1
    want = np.ones((H, W), np.int32)
    want[ys, xs] += d2 > thr2
    assert np.array_equal(seen, want_seen) and np.array_equal(disagree, want)
    assert 0 < (disagree > 1).sum() < overlap.sum()  # both outcomes occur
