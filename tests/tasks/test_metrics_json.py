"""metrics.json is strict JSON: NaN and Infinity become null (issue 15)."""

import json
import math

import numpy as np


def test_non_finite_metrics_are_written_as_null(tmp_path):
    from consistentex.tasks.finish import _write_json

    metrics = {"coverage": 0.0, "psnr": float("nan"), "ssim": np.float32("nan"), "n": np.int64(3),
               "seam_error": {"seam": float("inf"), "interior": -float("inf"), "ok": 1.5},
               "psnr_per_view": [float("nan"), 12.0]}
    _write_json(tmp_path / "metrics.json", metrics)
    text = (tmp_path / "metrics.json").read_text()

    def refuse(c):
        raise ValueError(c)

    back = json.loads(text, parse_constant=refuse)  # a strict parser: NaN/Infinity would raise
    assert back == {"coverage": 0.0, "psnr": None, "ssim": None, "n": 3,
                    "seam_error": {"seam": None, "interior": None, "ok": 1.5}, "psnr_per_view": [None, 12.0]}
    assert "NaN" not in text and "Infinity" not in text
    assert not math.isnan(back["coverage"])
