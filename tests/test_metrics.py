import time
from dataclasses import replace

import numpy as np
import pytest
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from consistentex.errors import InputError
from consistentex.metrics import (
    StageTimer,
    coverage,
    eval_cameras,
    evaluate_texture,
    held_out_cameras,
    masked_psnr,
    masked_ssim,
    seam_error,
    view_angles_deg,
)
from consistentex.rig import RigConfig, default_rig


def _pair(seed=0, shape=(48, 56, 3), noise=20):
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0 : shape[0], 0 : shape[1]]
    base = np.stack([xs * 4, ys * 5, (xs + ys) * 2], -1) % 256
    a = base.astype(np.uint8)
    b = np.clip(base + rng.normal(0, noise, shape), 0, 255).astype(np.uint8)
    return a, b


def _disk(h, w, r):
    ys, xs = np.mgrid[0:h, 0:w]
    return (ys - h / 2) ** 2 + (xs - w / 2) ** 2 < r**2


# ----------------------------------------------------------------------------- PSNR / SSIM


def test_psnr_matches_references_on_full_mask():
    a, b = _pair()
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    direct = 10 * np.log10(255.0**2 / mse)
    got = masked_psnr(a, b, np.ones(a.shape[:2], bool))
    assert got == pytest.approx(direct, abs=1e-10)
    assert got == pytest.approx(peak_signal_noise_ratio(a, b, data_range=255), abs=1e-10)
    assert masked_psnr(a, b) == got
    assert masked_psnr(a, a) == float("inf")


def test_psnr_masked_matches_direct_formula_and_ignores_outside():
    a, b = _pair(1)
    m = _disk(*a.shape[:2], 17)
    d = a[m].astype(np.float64) - b[m].astype(np.float64)
    assert masked_psnr(a, b, m) == pytest.approx(10 * np.log10(255.0**2 / np.mean(d * d)), abs=1e-10)
    b2 = b.copy()
    b2[~m] = 255 - b2[~m]
    assert masked_psnr(a, b2, m) == masked_psnr(a, b, m)


def test_psnr_stack_pools_all_masked_pixels():
    a0, b0 = _pair(2, noise=5)
    a1, b1 = _pair(3, noise=30)
    m = np.stack([_disk(48, 56, 15), _disk(48, 56, 22)])
    d = np.concatenate([(a0[m[0]].astype(float) - b0[m[0]]), (a1[m[1]].astype(float) - b1[m[1]])])
    expect = 10 * np.log10(255.0**2 / np.mean(d * d))
    assert masked_psnr(np.stack([a0, a1]), np.stack([b0, b1]), m) == pytest.approx(expect, abs=1e-10)


def test_ssim_matches_skimage_mean_on_full_mask():
    a, b = _pair(4)
    ref = structural_similarity(a, b, channel_axis=-1, data_range=255, gaussian_weights=True, sigma=1.5, use_sample_covariance=False)
    assert masked_ssim(a, b, np.ones(a.shape[:2], bool)) == pytest.approx(ref, abs=1e-12)
    assert masked_ssim(a, a) == pytest.approx(1.0)
    # Two equal-size views pool to the mean of their means.
    a2, b2 = _pair(5, noise=40)
    ref2 = structural_similarity(a2, b2, channel_axis=-1, data_range=255, gaussian_weights=True, sigma=1.5, use_sample_covariance=False)
    assert masked_ssim(np.stack([a, a2]), np.stack([b, b2])) == pytest.approx((ref + ref2) / 2, abs=1e-12)


def test_ssim_masked_ignores_pixels_outside_mask():
    a, b = _pair(6)
    m = _disk(*a.shape[:2], 20)
    v = masked_ssim(a, b, m)
    rng = np.random.default_rng(0)
    a2, b2 = a.copy(), b.copy()
    a2[~m] = rng.integers(0, 256, (int((~m).sum()), 3))
    b2[~m] = 0
    assert masked_ssim(a2, b2, m) == v
    assert -1 <= v < 1


def test_metric_input_errors():
    a, b = _pair()
    with pytest.raises(InputError):
        masked_psnr(a, b[:-1])
    with pytest.raises(InputError):
        masked_psnr(a.astype(np.float32), b)
    with pytest.raises(InputError):
        masked_psnr(a, b, np.zeros(a.shape[:2], bool))
    with pytest.raises(InputError):
        masked_ssim(a, b, np.ones((3, 3), bool))


# ----------------------------------------------------------------------------- seams, coverage


def test_seam_error_recovers_known_jump():
    H, W = 20, 30
    fid = np.zeros((H, W), np.int32)
    # Faces: a 3x3 grid of blocks in each half; left half faces 0..8 label 0, right 9..17 label 1.
    for y in range(H):
        for x in range(W):
            half = x >= W // 2
            fid[y, x] = 9 * half + 3 * (y * 3 // H) + ((x % (W // 2)) * 3 // (W // 2))
    fid[:2] = -1  # background rows are ignored
    labels = np.array([0] * 9 + [1] * 9)
    img = np.zeros((H, W, 3), np.uint8)
    img[:, : W // 2] = (100, 100, 100)
    img[:, W // 2 :] = (100, 130, 140)  # jump sqrt(30^2 + 40^2) = 50
    s = seam_error(fid[None], labels, img[None])
    assert s.seam == pytest.approx(50.0)
    assert s.interior == pytest.approx(0.0)
    assert s.n_seam_pairs == H - 2  # one horizontal pair per foreground row
    assert s.n_interior_pairs > 0
    assert s.excess == pytest.approx(50.0)
    # A colour change inside a label shows in the baseline, not in the seam value.
    img2 = img.copy()
    img2[:, :5] = (100, 100, 110)  # x = 5 is a face boundary inside label 0
    s2 = seam_error(fid, labels, img2)
    assert s2.seam == pytest.approx(50.0) and s2.interior > 0


def test_seam_error_without_seams_is_nan_and_validates():
    fid = np.array([[0, 1], [0, 1]], np.int32)
    img = np.zeros((2, 2, 3), np.uint8)
    s = seam_error(fid, np.array([3, 3]), img)
    assert np.isnan(s.seam) and s.n_seam_pairs == 0 and s.n_interior_pairs == 2
    with pytest.raises(InputError):
        seam_error(fid, np.array([0]), img)
    with pytest.raises(InputError):
        seam_error(fid, np.array([0, 1]), img[:1])


def test_coverage_area_weighted():
    areas = np.array([1.0, 2.0, 3.0, 4.0])
    assert coverage(areas, labels=np.array([0, -1, 2, -1])) == pytest.approx(0.4)
    fid = np.full((2, 3, 3), -1, np.int32)
    fid[0, 1, 1] = 3
    fid[1, 0, 0] = 1
    assert coverage(areas, face_id=fid) == pytest.approx(0.6)
    with pytest.raises(InputError):
        coverage(areas)
    with pytest.raises(InputError):
        coverage(areas, labels=np.zeros(3, int))


# ----------------------------------------------------------------------------- cameras


@pytest.mark.parametrize("seed", [None, 0, 7])
def test_held_out_cameras_are_not_rig_views_and_frame_unit_sphere(seed):
    cams = held_out_cameras(8, 64, 48, seed=seed)
    assert len(cams) == 8
    rig = default_rig(RigConfig(width=64, height=48))
    assert view_angles_deg(cams, rig).min() > 5.0
    rng = np.random.default_rng(1)
    p = rng.normal(size=(4000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    for c in cams:
        uv, z = c.project(p)
        assert (z > 0).all()
        assert (uv[:, 0] > -0.5).all() and (uv[:, 0] < c.width - 0.5).all()
        assert (uv[:, 1] > -0.5).all() and (uv[:, 1] < c.height - 0.5).all()
        # Framed tightly: the sphere spans most of the smaller image side.
        assert np.ptp(uv[:, 1]) > 0.8 * c.height
        # Same distance as the rig's cameras.
        assert np.linalg.norm(c.center) == pytest.approx(np.linalg.norm(rig[0].center))
    assert held_out_cameras(5, 32, 32)[0].width == 32 and len(held_out_cameras(5, 32, 32)) == 5
    with pytest.raises(InputError):
        held_out_cameras(0)


def test_eval_cameras_take_the_runs_image_size_seed_and_framing():
    """The metrics stage's cameras: the candidate cameras' size (imported views may differ from
    config.rig), the run's seed, fov, margin and up axis, eval.held_out_views of them."""
    from consistentex.config import RunConfig

    cfg = RunConfig.model_validate({"seed": 3, "rig": {"width": 512, "height": 512, "fov_deg": 30.0, "margin": 1.3,
                                                        "up": "+z"}, "eval": {"held_out_views": 5}})
    cams = default_rig(RigConfig(width=80, height=60))  # not the config's size
    got = eval_cameras(cfg, cams)
    assert len(got) == 5 and {(c.width, c.height) for c in got} == {(80, 60)}
    want = held_out_cameras(5, 80, 60, seed=3, fov_deg=30.0, margin=1.3, up="+z")
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g.K, w.K)
        np.testing.assert_array_equal(g.R, w.R)
        np.testing.assert_array_equal(g.t, w.t)
    # the seed rotates the rings: another seed, other cameras
    other = eval_cameras(cfg.model_copy(update={"seed": 4}), cams)
    assert not np.allclose(other[0].R, got[0].R)
    assert len(eval_cameras(cfg, cams, n=2)) == 2
    with pytest.raises(InputError, match="candidate cameras"):
        eval_cameras(cfg, [])


# ----------------------------------------------------------------------------- timer


def test_stage_timer_records_time_and_memory():
    t = StageTimer()
    with t.stage("outer"):
        time.sleep(0.02)
        with t.stage("alloc"):
            x = np.ones(4 * 2**20 // 8)  # 4 MiB
            del x
    with t.stage("alloc"):
        pass
    d = t.as_dict()
    assert list(d) == ["outer", "alloc"]
    assert d["outer"]["seconds"] >= 0.02
    assert d["alloc"]["calls"] == 2
    assert 3.9 < d["alloc"]["peak_traced_mb"] < 6
    assert d["outer"]["peak_traced_mb"] >= d["alloc"]["peak_traced_mb"]
    assert d["outer"]["peak_rss_mb"] > 10
    with pytest.raises(RuntimeError):
        with t.stage("boom"):
            raise RuntimeError("x")
    assert t.as_dict()["boom"]["calls"] == 1
    t2 = StageTimer(trace_memory=False)
    with t2.stage("a"):
        pass
    assert t2.as_dict()["a"]["peak_traced_mb"] is None


# ----------------------------------------------------------------------------- evaluation (GL)


@pytest.mark.gl
def test_evaluate_texture_identity_and_degraded(spot):
    cams = held_out_cameras(4, 64, 64)
    ev = evaluate_texture(spot, spot, cams)
    assert ev["psnr"] == float("inf") and ev["ssim"] == pytest.approx(1.0)
    assert ev["result"].shape == (4, 64, 64, 3) and ev["result"].dtype == np.uint8
    assert ev["mask"].any(axis=(1, 2)).all()
    dark = replace(spot, textures=tuple((t // 2).astype(np.uint8) for t in spot.textures))
    ev2 = evaluate_texture(dark, spot, cams)
    # halving the texture halves every rendered colour (texture lookups are linear in the texels,
    # up to one rounding each): the PSNR is that of truth against truth / 2, known in advance
    m = ev2["mask"]
    truth = ev2["truth"][m].astype(np.float64)
    assert np.abs(ev2["result"][m].astype(np.float64) - truth / 2).max() <= 1.5
    expect = 10 * np.log10(255.0**2 / np.mean((truth - truth / 2) ** 2))
    assert ev2["psnr"] == pytest.approx(expect, abs=0.25) and ev2["ssim"] < 1
    assert ev2["psnr"] == pytest.approx(masked_psnr(ev2["result"], ev2["truth"], ev2["mask"]))


@pytest.mark.gl
def test_evaluate_texture_solid_ground_truth(spot):
    cams = held_out_cameras(2, 48, 48)

    def grey(points):
        return np.full((len(points), 3), 0.5, np.float32)

    ev = evaluate_texture(spot, grey, cams)
    assert (ev["truth"][ev["mask"]] == 128).all()
    assert np.isfinite(ev["psnr"]) and len(ev["psnr_per_view"]) == 2
    with pytest.raises(InputError):
        evaluate_texture(spot.without_texture(), grey, cams)
