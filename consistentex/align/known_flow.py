"""Image pairs with a known flow, for checking dense correspondence against ground truth."""

from __future__ import annotations

import cv2
import numpy as np


def smooth_flow_field(h: int, w: int, amp: float, seed: int, cells: int = 3) -> np.ndarray:
    """A random low-frequency ``(H, W, 2) float32`` displacement field with max |component| = amp."""
    rng = np.random.default_rng(seed)
    g = rng.standard_normal((cells, cells, 2)).astype(np.float32)
    f = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    return f * np.float32(amp / max(float(np.abs(f).max()), 1e-6))


def warp_with_flow(target: np.ndarray, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``source(x) = target(x + flow(x))``, so ``flow`` is the exact source->target ground truth
    in the SIFT Flow convention. Returns the source and the ``(H, W) bool`` pixels whose match
    lies inside the target."""
    h, w = target.shape[:2]
    xx, yy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    mx, my = xx + flow[..., 0], yy + flow[..., 1]
    source = cv2.remap(target, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    valid = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    return source, valid
