"""SIFT Flow on the mask's window only (pair_flow): the same flow as on the whole frame."""

import numpy as np

from consistentex.align.known_flow import smooth_flow_field, warp_with_flow
from consistentex.align.pairs import FLOW_MARGIN_PX, flow_window
from consistentex.align.sift_flow import sift_flow
from consistentex.procedural import pattern_image


def test_window_is_the_grown_bounding_box():
    m = np.zeros((100, 120), bool)
    m[40:50, 30:35] = True
    assert flow_window(m, 10) == (30, 60, 20, 45)
    m[0, 119] = True
    assert flow_window(m, 10) == (0, 60, 20, 120)
    assert flow_window(np.zeros((5, 6), bool)) == (0, 5, 0, 6)


def test_windowed_flow_matches_the_whole_frame_on_the_mask():
    tgt = np.clip(np.rint(pattern_image(192, 192, seed=4, kind="noise") * 255), 0, 255).astype(np.uint8)
    flow_true = smooth_flow_field(192, 192, amp=2.5, seed=1)
    src, _ = warp_with_flow(tgt, flow_true)
    mask = np.zeros((192, 192), bool)
    mask[60:110, 80:150] = True
    full = sift_flow(src, tgt, mask=mask)
    y0, y1, x0, x1 = flow_window(mask)
    assert (y1 - y0) * (x1 - x0) < 0.4 * 192 * 192  # the point: far fewer pixels
    win = np.zeros_like(full)
    win[y0:y1, x0:x1] = sift_flow(src[y0:y1, x0:x1], tgt[y0:y1, x0:x1], mask=mask[y0:y1, x0:x1])
    epe = np.hypot(*(win - full)[mask].T)
    assert np.median(epe) < 0.1 and epe.mean() < 0.3, (np.median(epe), epe.mean())
    # and both find the known flow equally well
    e_full = np.hypot(*(full - flow_true)[mask].T).mean()
    e_win = np.hypot(*(win - flow_true)[mask].T).mean()
    assert e_win < e_full + 0.1
    assert FLOW_MARGIN_PX >= 16
