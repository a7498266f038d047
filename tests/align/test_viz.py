"""Flow pictures: colour coding and the aligned-pair rows of flows_iter<t>.png."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from consistentex import flow_to_rgb
from consistentex.align.viz import OUTSIDE, contact_sheet, pair_row
from consistentex.errors import InputError


def test_flow_colours_follow_direction_and_length():
    f = np.zeros((4, 4, 2), np.float32)
    f[0, 0] = (2, 0)   # right
    f[0, 1] = (-2, 0)  # left
    f[0, 2] = (0, 2)   # down
    f[0, 3] = (1, 0)   # right, half as long
    mask = np.ones((4, 4), bool)
    mask[3, 3] = False
    rgb = flow_to_rgb(f, mask)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).astype(int)
    assert tuple(rgb[0, 0]) == (255, 0, 0)                      # right: red at full brightness
    assert abs(hsv[0, 1, 0] - 90) <= 1 and hsv[0, 1, 2] == 255  # left: opposite hue (cyan)
    assert abs(hsv[0, 2, 0] - 45) <= 1                           # down: a quarter turn
    assert abs(hsv[0, 3, 2] - 127) <= 1 and hsv[0, 3, 0] == 0    # half the length: half brightness
    assert tuple(rgb[1, 1]) == (0, 0, 0)                         # no motion: black
    assert tuple(rgb[3, 3]) == OUTSIDE
    with pytest.raises(InputError, match="flow must be"):
        flow_to_rgb(np.zeros((4, 4, 3)))


def _pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth RGB pattern defined everywhere (uint8 sRGB), to sample at exact positions."""
    r = 127.5 + 100 * np.sin(2 * np.pi * x / 23) * np.cos(2 * np.pi * y / 31)
    g = 127.5 + 100 * np.cos(2 * np.pi * (x + y) / 29)
    b = 127.5 + 100 * np.sin(2 * np.pi * (x - 0.5 * y) / 37)
    return np.clip(np.rint(np.stack([r, g, b], -1)), 0, 255).astype(np.uint8)


def test_pair_row_error_drops_to_near_zero_with_the_true_flow():
    # view i = the pattern seen through a known flow, computed in closed form (no warping code):
    # image_i(x) = pattern(x + f(x)), warped_j = pattern; so f is view i's exact flow to warped_j
    yy, xx = np.mgrid[0:128, 0:128].astype(np.float64)
    gt = np.stack([4.0 * np.sin(2 * np.pi * yy / 128), 3.0 * np.cos(2 * np.pi * xx / 128)], -1).astype(np.float32)
    target = _pattern(xx, yy)
    source = _pattern(xx + gt[..., 0], yy + gt[..., 1])
    mask = np.zeros((128, 128), bool)
    mask[8:-8, 8:-8] = True
    row, (before, after) = pair_row(source, target, gt, mask, "pair (0, 1)", tile=128)
    assert row.shape == (128, 4 * 128, 3)
    assert before > 10 and after < 0.05 * before  # the true flow aligns the pair up to interpolation
    # and pair_row's own number is the plain mean absolute difference before the flow
    assert before == pytest.approx(float(np.abs(source.astype(float) - target)[mask].mean()), rel=1e-6)
    row0, (b0, a0) = pair_row(source, target, np.zeros_like(gt), mask, "zero flow", tile=128)
    assert a0 == pytest.approx(b0)
    sheet = contact_sheet([row, row[:, :256]])
    assert sheet.shape == (256, 512, 3) and not sheet[128:, 256:].any()
    with pytest.raises(InputError):
        contact_sheet([])
