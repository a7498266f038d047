"""Flow pictures: colour coding and the aligned-pair rows of flows_iter<t>.png."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import skimage.data

from consistentex import flow_to_rgb
from consistentex.align.known_flow import smooth_flow_field, warp_with_flow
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


def test_pair_row_error_drops_to_near_zero_with_the_true_flow():
    target = cv2.resize(skimage.data.astronaut(), (128, 128), interpolation=cv2.INTER_AREA)
    gt = smooth_flow_field(128, 128, 6.0, seed=1)
    source, valid = warp_with_flow(target, gt)
    mask = valid.copy()
    mask[:8], mask[-8:], mask[:, :8], mask[:, -8:] = False, False, False, False
    row, (before, after) = pair_row(source, target, gt, mask, "pair (0, 1)", tile=128)
    assert row.shape == (128, 4 * 128, 3)
    assert before > 10 and after < 0.01 * before  # the true flow aligns the pair exactly
    row0, (b0, a0) = pair_row(source, target, np.zeros_like(gt), mask, "zero flow", tile=128)
    assert a0 == pytest.approx(b0)
    sheet = contact_sheet([row, row[:, :256]])
    assert sheet.shape == (256, 512, 3) and not sheet[128:, 256:].any()
    with pytest.raises(InputError):
        contact_sheet([])
