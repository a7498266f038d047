"""Pictures of dense flows: colour coding and a contact sheet of aligned view pairs."""

from __future__ import annotations

import cv2
import numpy as np

from consistentex.align.known_flow import warp_with_flow
from consistentex.errors import InputError

OUTSIDE = (40, 40, 40)


def flow_to_rgb(flow: np.ndarray, mask: np.ndarray | None = None, max_magnitude: float | None = None) -> np.ndarray:
    """Colour-code a ``(H, W, 2)`` flow: hue = direction (right red, down yellow-green, left
    cyan, up violet; OpenCV's HSV wheel), brightness = magnitude / ``max_magnitude`` (the
    flow's largest inside ``mask`` when None), dark grey outside ``mask``. Returns uint8 sRGB."""
    f = np.asarray(flow, dtype=np.float32)
    if f.ndim != 3 or f.shape[2] != 2:
        raise InputError(f"flow must be (H, W, 2), got {f.shape}")
    m = np.ones(f.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    mag, ang = cv2.cartToPolar(np.ascontiguousarray(f[..., 0]), np.ascontiguousarray(f[..., 1]), angleInDegrees=True)
    top = float(max_magnitude) if max_magnitude else float(mag[m].max()) if m.any() else 0.0
    hsv = np.zeros(f.shape[:2] + (3,), np.uint8)
    hsv[..., 0] = (ang / 2).astype(np.uint8)  # OpenCV hue is 0..180
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(mag / max(top, 1e-6) * 255, 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    rgb[~m] = OUTSIDE
    return rgb


def _caption(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (out.shape[1], 18), (0, 0, 0), thickness=-1)
    cv2.putText(out, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def pair_row(image_i: np.ndarray, warped_j: np.ndarray, flow: np.ndarray, mask: np.ndarray, label: str,
             tile: int = 320) -> tuple[np.ndarray, tuple[float, float]]:
    """One row of the contact sheet: view i | view j through the geometry | f_ij | view j
    through the geometry and f_ij, with the mean absolute difference to view i inside ``mask``
    before and after the flow in the captions (lower after: the flow aligned the details).
    Returns the row and those two differences (uint8 levels)."""
    aligned, _ = warp_with_flow(warped_j, flow)
    aligned = np.where(mask[..., None], aligned, warped_j)

    def err(x):
        return float(np.abs(x.astype(np.float32) - image_i.astype(np.float32))[mask].mean()) if mask.any() else 0.0

    before, after = err(warped_j), err(aligned)
    mag = np.linalg.norm(flow[mask], axis=1) if mask.any() else np.zeros(1)
    images = [(image_i, f"{label}: view i"),
              (warped_j, f"view j via geometry, err {before:.1f}"),
              (flow_to_rgb(flow, mask), f"f_ij: mean {mag.mean():.1f} px, max {mag.max():.1f} px"),
              (aligned, f"j via geometry + f_ij, err {after:.1f}")]
    return np.concatenate([_caption(_fit(im, tile), text) for im, text in images], axis=1), (before, after)


def _fit(img: np.ndarray, tile: int) -> np.ndarray:
    h, w = img.shape[:2]
    s = tile / max(h, w)
    return cv2.resize(img, (max(1, int(round(w * s))), max(1, int(round(h * s)))), interpolation=cv2.INTER_AREA)


def contact_sheet(rows: list[np.ndarray]) -> np.ndarray:
    """Stack rows of tiles (uint8 sRGB), padded to the widest."""
    if not rows:
        raise InputError("contact_sheet needs at least one row")
    w = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, w - r.shape[1]), (0, 0))) for r in rows], axis=0)
