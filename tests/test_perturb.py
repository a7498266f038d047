"""Tests of consistentex.perturb: declared magnitudes, an independent warp reference, identity
at severity 0, determinism and input validation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage

from consistentex.errors import InputError
from consistentex.perturb import (
    PerturbConfig,
    apply_drift,
    change_content,
    drift_fields,
    illumination_fields,
    perturb_views,
)

H, W, N = 80, 96, 8
OFF = dict(content_severity=0.0, illumination_severity=0.0, drift_px=0.0)


def _views(n=N, h=H, w=W):
    """Colourful textured discs (different per view) on a white background."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    images, masks = [], []
    for v in range(n):
        cx, cy = w / 2 + 3 * np.cos(v), h / 2 + 2 * np.sin(v)
        m = (xx - cx) ** 2 + (yy - cy) ** 2 < (0.42 * h) ** 2
        r = 0.5 + 0.4 * np.sin(0.45 * xx + v)
        g = 0.5 + 0.4 * np.cos(0.37 * yy - v)
        b = ((np.floor(xx / 6) + np.floor(yy / 6)) % 2) * 0.7 + 0.15
        img = np.rint(np.stack([r, g, b], -1) * 255).astype(np.uint8)
        img[~m] = 255
        images.append(img)
        masks.append(m)
    return np.stack(images), np.stack(masks)


# ------------------------------------------------------------------------------ (c) drift


def test_drift_max_magnitude_over_mask_equals_drift_px():
    _, masks = _views()
    cfg = PerturbConfig(drift_px=3.5, drift_scale=4, seed=3)
    drift, info = drift_fields(masks, cfg)
    assert drift.shape == (N, H, W, 2) and drift.dtype == np.float32
    for v in range(N):
        mag = np.hypot(drift[v, ..., 0], drift[v, ..., 1])
        assert abs(mag[masks[v]].max() - 3.5) < 1e-3
        assert np.all(mag[~masks[v]] == 0)
        # smooth: neighbouring displacements differ by a small fraction of a pixel
        inner = ndimage.binary_erosion(masks[v], iterations=2)
        step = np.abs(np.diff(drift[v], axis=1))[inner[:, 1:] & inner[:, :-1]]
        assert step.max() < 0.5
    assert info["views"] == list(range(N))
    assert all(abs(m - 3.5) < 1e-3 for m in info["max_px"])


def _smooth_image(h=64, w=64):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack(
        [0.5 + 0.4 * np.sin(xx / 5.0), 0.5 + 0.4 * np.cos(yy / 7.0), 0.5 + 0.3 * np.sin((xx + yy) / 9.0)], -1
    ).astype(np.float32)


def test_constant_drift_matches_scipy_shift():
    img = _smooth_image()
    d = np.zeros(img.shape[:2] + (2,), np.float32)
    d[..., 0], d[..., 1] = 2.0, -1.0
    out = apply_drift(img, d)
    # output(x) = input(x + d)  <=>  scipy shift by -d (shift is (rows, cols) = (-dy, -dx))
    ref = ndimage.shift(img, (1.0, -2.0, 0.0), order=1, mode="nearest")
    assert np.abs(out[4:-4, 4:-4] - ref[4:-4, 4:-4]).max() < 1e-5
    # integer shift: identical to np.roll in the interior
    rolled = np.roll(img, shift=(1, -2), axis=(0, 1))
    assert np.abs(out[4:-4, 4:-4] - rolled[4:-4, 4:-4]).max() < 1e-5


def test_fractional_drift_matches_scipy_within_remap_precision():
    img = _smooth_image()
    d = np.zeros(img.shape[:2] + (2,), np.float32)
    d[..., 0], d[..., 1] = 0.5, 0.25
    out = apply_drift(img, d)
    ref = ndimage.shift(img, (-0.25, -0.5, 0.0), order=1, mode="nearest")
    # cv2.remap quantizes sample positions to 1/32 px; gradients here are below 0.1 per px
    assert np.abs(out[4:-4, 4:-4] - ref[4:-4, 4:-4]).max() < 5e-3


def test_drift_keeps_background_and_does_not_bleed_it_in():
    images, masks = _views(n=2)
    res = perturb_views(images, masks, PerturbConfig(**{**OFF, "drift_px": 4.0}))
    for v in range(2):
        assert np.array_equal(res.images[v][~masks[v]], images[v][~masks[v]])
        # no white background colour sampled into the object
        obj = res.images[v][masks[v]].astype(int)
        assert not np.any(np.all(obj == 255, axis=-1))
        assert not np.array_equal(res.images[v], images[v])
    assert np.all(res.gain == 1) and np.all(res.offset == 0) and not res.content_views


# ------------------------------------------------------------------------------ (b) illumination


def test_illumination_amplitudes_within_and_near_severity():
    _, masks = _views()
    cfg = PerturbConfig(illumination_severity=0.3, illumination_offset_ratio=0.2, seed=1)
    gain, offset, info = illumination_fields(masks, cfg)
    assert gain.shape == offset.shape == (N, H, W, 3) and gain.dtype == np.float32
    for v in range(N):
        m = masks[v]
        ag = np.abs(gain[v][m] - 1).max()
        ao = np.abs(offset[v][m]).max()
        assert 0.5 * 0.3 - 1e-6 <= ag <= 0.3 + 1e-6
        assert 0.5 * 0.06 - 1e-6 <= ao <= 0.06 + 1e-6
        assert np.all(gain[v][~m] == 1) and np.all(offset[v][~m] == 0)
        assert abs(info["gain_amplitude"][v] - ag) < 1e-6
        # low frequency: the field varies slowly across the image
        assert np.abs(np.diff(gain[v], axis=1))[m[:, 1:] & m[:, :-1]].max() < 0.05
        # per-channel: channels differ (chroma > 0)
        assert np.abs(gain[v][..., 0] - gain[v][..., 1])[m].max() > 1e-3


def test_illumination_applied_as_gain_and_offset():
    images, masks = _views(n=3)
    res = perturb_views(images, masks, PerturbConfig(**{**OFF, "illumination_severity": 0.4}))
    ref = np.clip(res.gain * (images / 255.0) + res.offset, 0, 1)
    ref = np.where(masks[..., None], np.rint(ref * 255), images)
    assert np.abs(res.images.astype(int) - ref.astype(int)).max() <= 1


# ------------------------------------------------------------------------------ (a) content


@pytest.mark.parametrize("fraction,region", [(0.25, 0.15), (0.5, 0.3), (0.4, 0.05)])
def test_content_changed_in_exact_views_and_only_in_region(fraction, region):
    images, masks = _views()
    cfg = PerturbConfig(**{**OFF, "content_severity": 1.0}, content_fraction=fraction,
                        content_region_fraction=region, seed=7)
    res = perturb_views(images, masks, cfg)
    k = round(fraction * N)
    assert len(res.content_views) == k == len(set(res.content_views))
    changed = np.any(res.images != images, axis=-1)
    for v in range(N):
        if v in res.content_views:
            assert np.any(changed[v])
            assert not np.any(changed[v] & ~res.content_masks[v])
            assert not np.any(res.content_masks[v] & ~masks[v])
            frac = res.content_masks[v].sum() / masks[v].sum()
            assert abs(frac - region) < 0.01
            # the change is significant where the feather is complete
            core = ndimage.binary_erosion(res.content_masks[v], iterations=6)
            if core.any():
                diff = np.abs(res.images[v].astype(int) - images[v].astype(int)).max(-1)
                assert np.mean(diff[core] > 20) > 0.5
        else:
            assert not np.any(changed[v]) and not np.any(res.content_masks[v])
    rec = res.record()
    json.dumps(rec)
    assert rec["content"]["views"] == res.content_views


@pytest.mark.parametrize("mode", ["hue", "swap", "pattern"])
def test_each_content_mode_changes_content(mode):
    images, masks = _views(n=4)
    cfg = PerturbConfig(**{**OFF, "content_severity": 1.0}, content_fraction=1.0, content_modes=(mode,))
    out, views, regions, info = change_content(images, masks, cfg)
    assert views == [0, 1, 2, 3]
    assert all(p["mode"] == mode for p in info["per_view"])
    for v in views:
        assert np.any(out[v][regions[v]] != images[v][regions[v]])
        assert np.array_equal(out[v][~regions[v]], images[v][~regions[v]])


def test_views_subset_restricts_every_kind():
    images, masks = _views()
    res = perturb_views(images, masks, PerturbConfig(content_fraction=0.5), views=[1, 4, 6, 7])
    for v in (0, 2, 3, 5):
        assert np.array_equal(res.images[v], images[v])
    assert set(res.content_views) <= {1, 4, 6, 7} and len(res.content_views) == 2
    assert res.record()["drift"]["views"] == [1, 4, 6, 7]


# ------------------------------------------------------------------------------ identity, determinism


def test_severity_zero_is_identity():
    images, masks = _views()
    res = perturb_views(images, masks, PerturbConfig(**OFF))
    assert np.array_equal(res.images, images)
    assert not res.content_views and not res.content_masks.any()
    assert np.all(res.drift == 0) and np.all(res.gain == 1) and np.all(res.offset == 0)


def test_deterministic_and_seed_dependent():
    images, masks = _views()
    cfg = PerturbConfig(content_fraction=0.5, seed=5)
    a = perturb_views(images, masks, cfg)
    b = perturb_views(images, masks, cfg)
    for name in ("images", "content_masks", "gain", "offset", "drift"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert a.content_views == b.content_views and a.record() == b.record()
    c = perturb_views(images, masks, PerturbConfig(content_fraction=0.5, seed=6))
    assert not np.array_equal(a.images, c.images)
    assert not np.array_equal(a.drift, c.drift) and not np.array_equal(a.gain, c.gain)
    # per-kind seed: changing only the drift seed leaves illumination as it was
    d = perturb_views(images, masks, PerturbConfig(content_fraction=0.5, seed=5, drift_seed=123))
    assert np.array_equal(a.gain, d.gain) and not np.array_equal(a.drift, d.drift)


def test_record_is_json_and_complete():
    images, masks = _views()
    rec = perturb_views(images, masks, PerturbConfig()).record()
    text = json.dumps(rec)
    assert json.loads(text) == rec
    assert set(rec) >= {"config", "seeds", "content", "illumination", "drift"}
    assert len(rec["illumination"]["gain_amplitude"]) == N


# ------------------------------------------------------------------------------ bad inputs


def test_bad_inputs_raise_clear_errors():
    images, masks = _views(n=2)
    with pytest.raises(InputError, match=r"masks must have shape \(2, 80, 96\).*got \(2, 80, 95\)"):
        perturb_views(images, masks[:, :, :95])
    with pytest.raises(InputError, match="images must be uint8 sRGB, got dtype float32"):
        perturb_views(images.astype(np.float32), masks)
    with pytest.raises(InputError, match="masks must be bool, got dtype uint8"):
        perturb_views(images, masks.astype(np.uint8))
    with pytest.raises(InputError, match=r"images must have shape \(n, H, W, 3\)"):
        perturb_views(images[0], masks[0])
    with pytest.raises(InputError, match="views must be distinct indices in"):
        perturb_views(images, masks, views=[0, 5])
    with pytest.raises(InputError, match="config must be a PerturbConfig"):
        perturb_views(images, masks, config=[("drift_px", 2)])
    with pytest.raises(InputError, match="PerturbConfig drift_px: Input should be greater than or equal to 0"):
        perturb_views(images, masks, config={"drift_px": -2})
    with pytest.raises(InputError, match="drift must have shape"):
        apply_drift(images[0], np.zeros((3, 3, 2), np.float32))


@pytest.mark.parametrize("name", ["content_severity", "illumination_severity", "content_fraction"])
@pytest.mark.parametrize("value", [-0.1, 1.5])
def test_severity_out_of_range_rejected(name, value):
    with pytest.raises(InputError, match=rf"^PerturbConfig {name}: Input should be .* got {value}$") as e:
        PerturbConfig(**{name: value})
    assert "\n" not in str(e.value)


def test_config_is_frozen_and_documented():
    cfg = PerturbConfig()
    with pytest.raises(Exception):
        cfg.drift_px = 1.0
    for name, f in PerturbConfig.model_fields.items():
        assert f.description, name


def test_all_kinds_on_keep_background_and_skip_empty_views():
    images, masks = _views(n=4)
    masks = masks.copy()
    masks[2] = False  # a view that misses the object
    res = perturb_views(images, masks, PerturbConfig(content_fraction=1.0, seed=11))
    assert res.content_views == [0, 1, 3]
    assert np.array_equal(res.images[2], images[2])
    for v in range(4):
        assert np.array_equal(res.images[v][~masks[v]], images[v][~masks[v]])
    assert res.record()["drift"]["max_px"][2] == 0.0
