"""Synthetic multi-view inconsistencies: the three kinds of Stage I's figure "View Generation".

Clean rendered views of a textured mesh are consistent by construction. To exercise view
selection (Stage II), alignment (Stage III) and stitching (Stage IV) without a diffusion model,
this module corrupts them with the three inconsistencies that the paper observes in the outputs
of text-to-image models (Sec. 4.1, Fig. "View Generation"):

(a) content: in some views the appearance of a region changes significantly
    (:func:`change_content`: hue rotation, channel swap or a foreign pattern over a smooth blob);
(b) illumination: overlapping regions differ by a smooth, low-frequency, per-channel gain and
    offset (:func:`illumination_fields`, :func:`apply_illumination`);
(c) drift: details move by a few pixels between views (:func:`drift_fields`,
    :func:`apply_drift`).

:func:`perturb_views` applies them in the order drift -> content -> illumination, so every
recorded field and region is in the coordinates of the output pixels: the generator "draws" a
drifted image, paints wrong content into some of it, and the whole view is lit differently.
Only object pixels (``masks``) change; the silhouette and the background are kept bit for bit.

Randomness: each kind has its own seed (``PerturbConfig.<kind>_seed``, derived from ``seed``
when None), and each view draws from ``SeedSequence([kind_seed, kind_id, view])``, so a view's
illumination and drift fields (and its content change, once picked) do not depend on how many
other views there are; which views get changed content depends on the kind seed and n. Same inputs and
config give bit-identical outputs on the CPU.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .errors import ConfigError, InputError
from .sampling import remap

ContentMode = Literal["hue", "swap", "pattern"]

_KIND_CONTENT, _KIND_ILLUM, _KIND_DRIFT = 1, 2, 3


class PerturbConfig(BaseModel):
    """Severity and randomness of the three synthetic inconsistencies (0 severity = off)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    seed: int = Field(0, ge=0, description="Master seed; each kind's seed is derived from it unless set explicitly.")

    # (a) content
    content_fraction: float = Field(
        0.25, ge=0.0, le=1.0,
        description="Fraction of the views whose content is changed; round(content_fraction * n) views are picked.",
    )
    content_severity: float = Field(
        0.9, ge=0.0, le=1.0,
        description="Opacity of the changed content over its region (0 = off, 1 = fully replaced inside the feather).",
    )
    content_region_fraction: float = Field(
        0.15, gt=0.0, le=1.0,
        description="Area of the changed region relative to the area of the view's object mask.",
    )
    content_modes: tuple[ContentMode, ...] = Field(
        ("hue", "swap", "pattern"), min_length=1,
        description="Kinds of change drawn per view: 'hue' rotates hue by 90-180 degrees, 'swap' permutes the "
                    "colour channels, 'pattern' pastes a procedural stripes/checker/noise/glyph pattern.",
    )
    content_feather_px: float = Field(
        4.0, ge=0.0,
        description="Width in pixels of the soft edge, measured inward from the region's border (nothing "
                    "outside the region changes).",
    )
    content_seed: int | None = Field(None, ge=0, description="Seed of kind (a); None derives it from seed.")

    # (b) illumination
    illumination_severity: float = Field(
        0.25, ge=0.0, le=1.0,
        description="Largest |gain - 1| of the per-channel gain field over the object (0 = off). Each view's "
                    "amplitude is drawn uniformly in [0.5, 1] times this value.",
    )
    illumination_offset_ratio: float = Field(
        0.2, ge=0.0, le=1.0,
        description="Largest |offset| (in [0, 1] intensity units) relative to illumination_severity.",
    )
    illumination_chroma: float = Field(
        0.3, ge=0.0, le=1.0,
        description="How much the three channels' fields differ: 0 = the same field for R, G, B (grey light), "
                    "1 = independent fields per channel.",
    )
    illumination_scale: int = Field(
        3, ge=2, le=64,
        description="Control points of the coarse random grid across the image's longer side; the field is "
                    "its bicubic upsampling (fewer = smoother, lower frequency).",
    )
    illumination_seed: int | None = Field(None, ge=0, description="Seed of kind (b); None derives it from seed.")

    # (c) drift
    drift_px: float = Field(
        3.0, ge=0.0, le=64.0,
        description="Max displacement magnitude in pixels over the object mask, reached exactly in every "
                    "drifted view (0 = off).",
    )
    drift_scale: int = Field(
        4, ge=2, le=64,
        description="Control points of the coarse random displacement grid across the image's longer side "
                    "(fewer = smoother drift).",
    )
    drift_seed: int | None = Field(None, ge=0, description="Seed of kind (c); None derives it from seed.")

    def __init__(self, **data):
        # One-line ConfigError (an InputError) instead of pydantic's multi-line ValidationError.
        try:
            super().__init__(**data)
        except ValidationError as e:
            parts = [
                f"{'.'.join(str(p) for p in err['loc']) or 'config'}: {err['msg']}, got {err.get('input')!r}"
                for err in e.errors()
            ]
            raise ConfigError("PerturbConfig " + "; ".join(parts)) from None

    def kind_seeds(self) -> dict[str, int]:
        """The effective seed of each kind."""
        derived = np.random.SeedSequence(self.seed).generate_state(3)
        own = (self.content_seed, self.illumination_seed, self.drift_seed)
        names = ("content", "illumination", "drift")
        return {k: int(o) if o is not None else int(d) for k, o, d in zip(names, own, derived)}


@dataclass(frozen=True, eq=False)
class PerturbResult:
    """Perturbed views and what was done to them.

    Attributes
    ----------
    images : (n, H, W, 3) uint8 sRGB
        The perturbed views.
    content_views : list of int
        Views whose content was changed (sorted).
    content_masks : (n, H, W) bool
        Region of changed content per view (all False for the others).
    gain, offset : (n, H, W, 3) float32
        Illumination fields applied: ``I' = clip(gain * I + offset)`` in float sRGB [0, 1]. Gain is
        1 and offset 0 outside the object mask and in views without illumination change.
    drift : (n, H, W, 2) float32
        Displacement (dx, dy) in pixels: ``output(x) = input(x + drift(x))``; 0 outside the mask.
    info : dict
        Per-kind details (see :meth:`record`).
    """

    images: np.ndarray
    content_views: list[int]
    content_masks: np.ndarray
    gain: np.ndarray
    offset: np.ndarray
    drift: np.ndarray
    config: PerturbConfig
    info: dict = field(default_factory=dict)

    def record(self) -> dict:
        """A small JSON-able summary for the run's metadata: config, seeds, per-view amplitudes."""
        return {
            "config": self.config.model_dump(mode="json"),
            "seeds": self.config.kind_seeds(),
            **self.info,
        }


# --------------------------------------------------------------------------------------------
# validation


def _check_views(images, masks) -> tuple[np.ndarray, np.ndarray]:
    images = np.asarray(images)
    masks = np.asarray(masks)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise InputError(f"images must have shape (n, H, W, 3), got {images.shape}")
    if images.dtype != np.uint8:
        raise InputError(f"images must be uint8 sRGB, got dtype {images.dtype}")
    if masks.dtype != np.bool_:
        raise InputError(f"masks must be bool, got dtype {masks.dtype}")
    if masks.shape != images.shape[:3]:
        raise InputError(f"masks must have shape {images.shape[:3]} (n, H, W of images), got {masks.shape}")
    if images.shape[0] < 1 or images.shape[1] < 2 or images.shape[2] < 2:
        raise InputError(f"images must hold at least one view of at least 2x2 pixels, got {images.shape}")
    return images, masks


def _check_masks(masks) -> np.ndarray:
    masks = np.asarray(masks)
    if masks.dtype != np.bool_:
        raise InputError(f"masks must be bool, got dtype {masks.dtype}")
    if masks.ndim != 3 or masks.shape[0] < 1 or masks.shape[1] < 2 or masks.shape[2] < 2:
        raise InputError(f"masks must have shape (n, H, W) with n >= 1, H, W >= 2, got {masks.shape}")
    return masks


def _check_config(config) -> PerturbConfig:
    if config is None:
        return PerturbConfig()
    if isinstance(config, dict):
        return PerturbConfig(**config)
    if not isinstance(config, PerturbConfig):
        raise InputError(f"config must be a PerturbConfig, a dict of its fields or None, got {type(config).__name__}")
    return config


def _select_views(views, n: int) -> list[int]:
    if views is None:
        return list(range(n))
    try:
        sel = [int(v) for v in views]
    except (TypeError, ValueError):
        raise InputError(f"views must be a sequence of view indices, got {views!r}") from None
    if len(set(sel)) != len(sel) or any(not 0 <= v < n for v in sel):
        raise InputError(f"views must be distinct indices in [0, {n}), got {sel}")
    return sorted(sel)


def _view_rng(kind_seed: int, kind: int, view: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([kind_seed, kind, view]))


# --------------------------------------------------------------------------------------------
# smooth random fields


def smooth_random_field(
    height: int, width: int, control_points: int, channels: int, rng: np.random.Generator
) -> np.ndarray:
    """A smooth random field: bicubic upsampling of a coarse grid of standard normal values.

    The coarse grid has ``control_points`` cells across the longer side (at least 2 along the
    shorter one), and is upsampled so that its cell centres map to evenly spaced image points;
    the result has no frequency above about ``control_points / 2`` cycles per image.

    Returns
    -------
    (height, width, channels) float64
    """
    import cv2

    longer = max(height, width)
    gh = max(2, int(round(control_points * height / longer)))
    gw = max(2, int(round(control_points * width / longer)))
    coarse = rng.standard_normal(size=(gh, gw, channels)).astype(np.float32)
    out = np.empty((height, width, channels), dtype=np.float64)
    for c in range(channels):  # cv2.resize handles at most 4 channels; keep it general
        out[..., c] = cv2.resize(coarse[..., c], (width, height), interpolation=cv2.INTER_CUBIC)
    return out


def _normalize_over(f: np.ndarray, mask: np.ndarray, magnitude: np.ndarray | None = None) -> np.ndarray:
    """Scale ``f`` so that max over ``mask`` (whole image when empty) of ``magnitude`` is 1."""
    region = mask if mask.any() else np.ones_like(mask)
    m = np.abs(f) if magnitude is None else magnitude
    if m.ndim == 3:
        m = m.max(axis=-1)
    peak = float(m[region].max())
    return f / peak if peak > 0 else f


# --------------------------------------------------------------------------------------------
# (c) drift


def drift_fields(masks, config: PerturbConfig | None = None, views=None) -> tuple[np.ndarray, dict]:
    """Smooth random displacement fields whose max magnitude over each mask is ``drift_px``.

    Parameters
    ----------
    masks : (n, H, W) bool
        Object pixels per view.
    config : PerturbConfig
        Uses ``drift_px``, ``drift_scale`` and the drift seed.
    views : sequence of int or None
        Views to drift (default all); the others get a zero field.

    Returns
    -------
    drift : (n, H, W, 2) float32
        (dx, dy) in pixels, zero outside the mask; ``max |drift|`` over a non-empty mask equals
        ``drift_px`` (up to float32 rounding). Where a mask is empty the field is normalized over
        the whole image and then zeroed.
    info : dict
        ``{"views": [...], "max_px": [...], "mean_px": [...]}`` measured over the masks.
    """
    masks = _check_masks(masks)
    config = _check_config(config)
    n, H, W = masks.shape
    sel = _select_views(views, n)
    drift = np.zeros((n, H, W, 2), dtype=np.float32)
    info = {"views": [], "max_px": [], "mean_px": []}
    if config.drift_px == 0:
        return drift, info
    seed = config.kind_seeds()["drift"]
    for v in sel:
        f = smooth_random_field(H, W, config.drift_scale, 2, _view_rng(seed, _KIND_DRIFT, v))
        f = _normalize_over(f, masks[v], np.hypot(f[..., 0], f[..., 1])) * config.drift_px
        d = (f * masks[v][..., None]).astype(np.float32)
        drift[v] = d
        mag = np.hypot(d[..., 0], d[..., 1])[masks[v]]
        info["views"].append(v)
        info["max_px"].append(float(mag.max()) if mag.size else 0.0)
        info["mean_px"].append(float(mag.mean()) if mag.size else 0.0)
    return drift, info


def extend_beyond_mask(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Copy of ``image`` whose background pixels take the value of the nearest object pixel."""
    from scipy.ndimage import distance_transform_edt

    if mask.all() or not mask.any():
        return image
    _, (iy, ix) = distance_transform_edt(~mask, return_indices=True)
    return image[iy, ix]


def apply_drift(image: np.ndarray, drift: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Warp one image by a displacement field: ``output(x) = image(x + drift(x))``.

    Bilinear ``cv2.remap`` (:func:`consistentex.sampling.remap`) with replicated borders. OpenCV
    quantizes sample positions to 1/32 pixel, so a sub-pixel shift is exact only to that precision.

    Parameters
    ----------
    image : (H, W, C) uint8 or float32
    drift : (H, W, 2) float32
        (dx, dy) in pixels.
    mask : (H, W) bool or None
        When given, only object pixels move: background pixels of the output are copied from
        ``image``, and samples that land in the background read the nearest object pixel instead
        (so background colour never bleeds into the object at the silhouette).

    Returns
    -------
    (H, W, C) array of the dtype of ``image``
    """
    import cv2

    image = np.asarray(image)
    drift = np.asarray(drift)
    if image.ndim not in (2, 3) or drift.shape != image.shape[:2] + (2,):
        raise InputError(f"drift must have shape {image.shape[:2] + (2,)} (H, W, 2 of image), got {drift.shape}")
    if image.dtype not in (np.uint8, np.float32):
        raise InputError(f"image must be uint8 or float32, got dtype {image.dtype}")
    H, W = image.shape[:2]
    source = image
    if mask is not None:
        mask = np.asarray(mask)
        if mask.dtype != np.bool_ or mask.shape != (H, W):
            raise InputError(f"mask must be a ({H}, {W}) bool array, got {mask.shape} {mask.dtype}")
        source = extend_beyond_mask(image, mask)
    gy, gx = np.mgrid[0:H, 0:W].astype(np.float32)
    map_x = gx + drift[..., 0].astype(np.float32)
    map_y = gy + drift[..., 1].astype(np.float32)
    out = remap(source, map_x, map_y, cv2.BORDER_REPLICATE)
    out = out.reshape(image.shape)
    if mask is not None:
        out = np.where(mask.reshape(H, W, *([1] * (image.ndim - 2))), out, image)
    return out


# --------------------------------------------------------------------------------------------
# (b) illumination


def illumination_fields(masks, config: PerturbConfig | None = None, views=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Smooth low-frequency per-channel gain and offset fields, one pair per view.

    ``gain = 1 + a_g * G`` and ``offset = a_o * O`` with G, O bicubic upsamplings of coarse random
    grids (``illumination_scale`` control points across the image), each channel a mix of a field
    shared by R, G, B and its own (weight ``illumination_chroma``), normalized so that
    ``max |G| = max |O| = 1`` over the object mask. Per view, ``a_g = u * illumination_severity``
    and ``a_o = u' * illumination_severity * illumination_offset_ratio`` with u, u' uniform in
    [0.5, 1].

    Parameters
    ----------
    masks : (n, H, W) bool
    config : PerturbConfig
    views : sequence of int or None
        Views to relight (default all).

    Returns
    -------
    gain, offset : (n, H, W, 3) float32
        1 and 0 outside the mask and in views not relit.
    info : dict
        ``{"views", "gain_amplitude", "offset_amplitude"}``: the max of ``|gain - 1|`` and
        ``|offset|`` actually reached over each mask.
    """
    masks = _check_masks(masks)
    config = _check_config(config)
    n, H, W = masks.shape
    sel = _select_views(views, n)
    gain = np.ones((n, H, W, 3), dtype=np.float32)
    offset = np.zeros((n, H, W, 3), dtype=np.float32)
    info = {"views": [], "gain_amplitude": [], "offset_amplitude": []}
    s = config.illumination_severity
    if s == 0:
        return gain, offset, info
    seed = config.kind_seeds()["illumination"]
    c = config.illumination_chroma
    for v in sel:
        rng = _view_rng(seed, _KIND_ILLUM, v)
        a_g = rng.uniform(0.5, 1.0) * s
        a_o = rng.uniform(0.5, 1.0) * s * config.illumination_offset_ratio
        fields = []
        for _ in range(2):
            f = smooth_random_field(H, W, config.illumination_scale, 4, rng)
            f = (1.0 - c) * f[..., :1] + c * f[..., 1:]  # shared part + per-channel part
            fields.append(_normalize_over(f, masks[v]))
        m = masks[v][..., None]
        g = np.where(m, 1.0 + a_g * fields[0], 1.0).astype(np.float32)
        o = np.where(m, a_o * fields[1], 0.0).astype(np.float32)
        gain[v], offset[v] = g, o
        info["views"].append(v)
        region = masks[v]
        info["gain_amplitude"].append(float(np.abs(g[region] - 1.0).max()) if region.any() else 0.0)
        info["offset_amplitude"].append(float(np.abs(o[region]).max()) if region.any() else 0.0)
    return gain, offset, info


def apply_illumination(image: np.ndarray, gain: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """``clip(gain * image + offset, 0, 1)`` on a (H, W, 3) float32 sRGB image in [0, 1]."""
    return np.clip(gain * image + offset, 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------------------------
# (a) content


def content_region(mask: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A random smooth blob inside ``mask`` covering ``fraction`` of its area.

    The score ``exp(-|x - c|^2 / 2 sigma^2) + 0.35 * noise`` (c a random object pixel, sigma the
    radius of a disc of the target area, noise a smooth random field) is thresholded at the
    quantile that keeps ``max(1, round(fraction * area))`` object pixels, so the area is
    exact and the shape is one irregular blob (occasionally with a detached fragment).

    Returns
    -------
    (H, W) bool, a subset of ``mask``
    """
    H, W = mask.shape
    area = int(mask.sum())
    target = max(1, int(round(fraction * area))) if area else 0
    if target == 0:
        return np.zeros_like(mask)
    ys, xs = np.nonzero(mask)
    i = int(rng.integers(area))
    cy, cx = ys[i], xs[i]
    sigma = max(np.sqrt(target / np.pi), 1.0)
    yy, xx = np.mgrid[0:H, 0:W]
    score = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * sigma**2))
    noise = smooth_random_field(H, W, max(2, int(round(max(H, W) / sigma))), 1, rng)[..., 0]
    score = score + 0.35 * noise / max(np.abs(noise).max(), 1e-12)
    values = score[mask]
    order = np.argsort(-values, kind="stable")
    keep = np.zeros(area, dtype=bool)
    keep[order[:target]] = True
    region = np.zeros_like(mask)
    region[ys[keep], xs[keep]] = True
    return region


def _hue_rotation(angle: float) -> np.ndarray:
    """(3, 3) rotation of RGB about the grey axis (1, 1, 1) by ``angle`` radians."""
    k = np.ones(3) / np.sqrt(3.0)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def _feather(region: np.ndarray, width: float) -> np.ndarray:
    """(H, W) float32 alpha: 0 outside ``region``, rising smoothly to 1 at ``width`` px inside."""
    from scipy.ndimage import distance_transform_edt

    if width <= 0:
        return region.astype(np.float32)
    d = distance_transform_edt(region)  # distance to the nearest pixel outside the region
    t = np.clip(d / (width + 1.0), 0.0, 1.0)
    return (t * t * (3 - 2 * t)).astype(np.float32)


def _altered(image: np.ndarray, mode: str, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """The view with wrong content everywhere (to be blended in over the region)."""
    from .procedural import pattern_image

    if mode == "hue":
        angle = float(rng.uniform(np.pi / 2, np.pi) * rng.choice([-1.0, 1.0]))
        R = _hue_rotation(angle).astype(np.float32)
        return np.clip(image @ R.T, 0.0, 1.0), {"mode": mode, "hue_degrees": round(np.degrees(angle), 3)}
    if mode == "swap":
        perms = [(1, 2, 0), (2, 0, 1), (1, 0, 2), (2, 1, 0), (0, 2, 1)]  # every non-identity permutation
        p = perms[int(rng.integers(len(perms)))]
        return image[..., list(p)], {"mode": mode, "channels": list(p)}
    pat_seed = int(rng.integers(2**31))
    pattern = pattern_image(image.shape[0], image.shape[1], seed=pat_seed)
    return pattern, {"mode": mode, "pattern_seed": pat_seed}


def change_content(images, masks, config: PerturbConfig | None = None, views=None):
    """Change the appearance of a blob of the object in ``round(content_fraction * n)`` views.

    Only views with at least one object pixel are candidates (fewer views change when fewer
    than that many have any).

    In each picked view, over :func:`content_region` (``content_region_fraction`` of the object
    mask), the image is blended towards a wrong-content version (mode drawn from
    ``content_modes``) with opacity ``content_severity * feather``, the feather rising from 0 at
    the region's border to 1 at ``content_feather_px`` inside. Pixels outside the region are
    unchanged.

    Parameters
    ----------
    images : (n, H, W, 3) uint8 sRGB
    masks : (n, H, W) bool
    config : PerturbConfig
    views : sequence of int or None
        Candidate views (default all); ``round(content_fraction * len(views))`` are picked.

    Returns
    -------
    images : (n, H, W, 3) uint8 sRGB
    content_views : list of int
    content_masks : (n, H, W) bool
    info : dict
        ``{"views", "per_view": [{"mode", ..., "area_fraction", "bbox"}]}``.
    """
    images, masks = _check_views(images, masks)
    config = _check_config(config)
    f = images.astype(np.float32) / 255.0
    out, content_views, regions, info = _change_content_float(f, masks, config, _select_views(views, len(images)))
    result = images.copy()
    for v in content_views:
        result[v] = np.where(regions[v][..., None], np.rint(out[v] * 255.0).astype(np.uint8), images[v])
    return result, content_views, regions, info


def _change_content_float(f, masks, config, sel):
    n = len(f)
    regions = np.zeros(masks.shape, dtype=bool)
    info = {"views": [], "per_view": []}
    if config.content_severity == 0 or not sel:
        return f, [], regions, info
    # Views without object pixels cannot show changed content; they are never picked.
    candidates = [v for v in sel if masks[v].any()]
    k = min(int(round(config.content_fraction * len(sel))), len(candidates))
    if k == 0:
        return f, [], regions, info
    seed = config.kind_seeds()["content"]
    pick_rng = np.random.default_rng(np.random.SeedSequence([seed, _KIND_CONTENT, n]))
    picked = sorted(int(v) for v in pick_rng.choice(candidates, size=k, replace=False))
    out = f.copy()
    for v in picked:
        rng = _view_rng(seed, _KIND_CONTENT, v)
        region = content_region(masks[v], config.content_region_fraction, rng)
        mode = config.content_modes[int(rng.integers(len(config.content_modes)))]
        alt, details = _altered(f[v], mode, rng)
        alpha = (config.content_severity * _feather(region, config.content_feather_px))[..., None]
        out[v] = np.where(region[..., None], (1 - alpha) * f[v] + alpha * alt, f[v])
        regions[v] = region
        area = int(masks[v].sum())
        ys, xs = np.nonzero(region)
        details["view"] = v
        details["area_fraction"] = float(region.sum() / area) if area else 0.0
        details["bbox"] = [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())] if len(xs) else None
        info["per_view"].append(details)
    info["views"] = picked
    return out, picked, regions, info


# --------------------------------------------------------------------------------------------
# all three


def perturb_views(images, masks, config: PerturbConfig | None = None, views=None) -> PerturbResult:
    """Corrupt clean views with drift, changed content and illumination, in that order.

    Parameters
    ----------
    images : (n, H, W, 3) uint8 sRGB
        Clean rendered views.
    masks : (n, H, W) bool
        Object pixels of each view; background pixels are returned unchanged.
    config : PerturbConfig, dict or None
        None: the defaults; a dict is validated into a PerturbConfig.
    views : sequence of int or None
        Restrict all three kinds to these views (default all).

    Returns
    -------
    PerturbResult
        Images are computed in float32 [0, 1] and rounded to uint8 once; views and pixels that
        no kind touched are copied from the input bit for bit.
    """
    images, masks = _check_views(images, masks)
    config = _check_config(config)
    n = len(images)
    sel = _select_views(views, n)
    drift, drift_info = drift_fields(masks, config, sel)
    f = images.astype(np.float32) / 255.0
    for v in drift_info["views"]:
        f[v] = apply_drift(f[v], drift[v], masks[v])

    f, content_views, content_masks, content_info = _change_content_float(f, masks, config, sel)

    gain, offset, illum_info = illumination_fields(masks, config, sel)
    for v in illum_info["views"]:
        f[v] = apply_illumination(f[v], gain[v], offset[v])

    touched = sorted(set(drift_info["views"]) | set(content_views) | set(illum_info["views"]))
    out = images.copy()
    for v in touched:
        out[v] = np.where(masks[v][..., None], np.rint(f[v] * 255.0).astype(np.uint8), images[v])

    info = {
        "n_views": n,
        "image_size": [int(images.shape[2]), int(images.shape[1])],
        "order": ["drift", "content", "illumination"],
        "content": content_info,
        "illumination": illum_info,
        "drift": drift_info,
    }
    return PerturbResult(
        images=out,
        content_views=content_views,
        content_masks=content_masks,
        gain=gain,
        offset=offset,
        drift=drift,
        config=config,
        info=info,
    )
