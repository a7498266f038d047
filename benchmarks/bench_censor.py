"""Clipped colours as lower bounds in Stage III a (``color.saturated``), against the clean views.

A gain above 1 clips bright colours at 255, so a plain least-squares colour adjustment is pulled
dark there. With ``color.saturated=254`` a sample whose colour is clipped in one
view may pull the other view's colour up, never down; ``None`` (the default) is the plain sum. Views: clean
renders of bright meshes (the duck, the bell pepper; spot, 74 % of whose red channel is at or
above 250), relit by ``perturb.illumination_fields`` at three severities, 10 views
(``bench_color.py``'s rig). Per case and setting: the mean signed error of the adjusted
foregrounds against the clean ones per channel (uint8 levels; the bias the censoring removes), the
RMSE after one global per-channel gain/offset (what no colour adjustment can resolve), and the
share of samples that hold a clipped channel.

    python benchmarks/bench_censor.py [--size 256] [--severities 0.25 0.5 1.0]

Writes ``benchmarks/results/censor.json``.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402
from bench_color import fit_rmse, relight, render  # noqa: E402

from consistentex.align.color import ColorConfig, adjust_colors, color_problem  # noqa: E402

MESHES = ("duck", "bell_pepper", "spot")


def measure(mesh, cams, gb, images, saturated) -> dict:
    cfg = ColorConfig(saturated=saturated)
    res = adjust_colors(mesh, gb, cams, images, config=cfg)
    m = gb.mask
    bias = (res.images[m].astype(float) - gb.albedo[m].astype(float)).mean(0)
    return {"bias_rgb": [round(float(b), 2) for b in bias], "rmse_after": round(fit_rmse(res.images, gb.albedo, m), 3),
            "residual_after": round(res.residual_after, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--severities", nargs="+", type=float, default=[0.25, 0.5, 1.0])
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    rows = []
    for name in MESHES:
        mesh, cams, gb = render(name, a.size)
        for sev in a.severities:
            images = relight(gb, sev, a.seed)
            prob = color_problem(mesh, gb, cams, images, config=ColorConfig(saturated=254))
            m = gb.mask
            row = {"mesh": name, "severity": sev, "clipped_sample_share": round(float((prob.side != 0).any(1).mean()), 4),
                   "input_bias_rgb": [round(float(b), 2) for b in (images[m].astype(float) - gb.albedo[m].astype(float)).mean(0)],
                   "rmse_before": round(fit_rmse(images, gb.albedo, m), 3),
                   "plain": measure(mesh, cams, gb, images, None), "censored": measure(mesh, cams, gb, images, 254)}
            rows.append(row)
            print(f"  {name:<12s} severity {sev:4.2f}  clipped {row['clipped_sample_share']:.3f}  "
                  f"bias plain {row['plain']['bias_rgb']} censored {row['censored']['bias_rgb']}  "
                  f"rmse {row['plain']['rmse_after']:.2f} -> {row['censored']['rmse_after']:.2f}", flush=True)
    mean_abs = {k: round(float(np.mean([np.abs(r[k]["bias_rgb"]).mean() for r in rows])), 3) for k in ("plain", "censored")}
    write_results("censor", {"size": a.size, "seed": a.seed, "rows": rows, "mean_abs_bias": mean_abs,
                             "mean_rmse_after": {k: round(float(np.mean([r[k]["rmse_after"] for r in rows])), 3)
                                                 for k in ("plain", "censored")}})


if __name__ == "__main__":
    main()
