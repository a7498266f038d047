"""What a consistency-only method can reach on synthetic views: the views' common fields, per run.

Stage III makes the views agree with one another; what all the views that see a point share
(their mean gain and offset there, the tangent shift that best explains their drifts in their
own pixels) stays in the texture (:mod:`consistentex.consensus` says how it is computed and why
it is an estimate, not a strict bound). This applies that common part, for the run's selected
views and for all its candidates, to the true held-out renders (``truth_with_common``: what
``metrics.json`` records as ``consensus_psnr``, here at every pixel) and, with ``--clean RUN``, to a
clean-view run's held-out renders (``clean_with_common``: that pipeline's own errors plus the
common part), for each kind alone and both together, next to the run's own PSNR.

    python benchmarks/bench_oracle.py RUN_DIR [RUN_DIR ...] [--clean CLEAN_RUN_DIR] [--levels K=V[,K=V] ...]
                                      [--weights equal|cos2] [--name oracle]

RUN_DIR: a finished ``consistentex texture --synthetic`` run (``run.zarr`` and ``metrics.json``).
``--levels`` recomputes the fields at other severities on the same rig (the run's PSNR is then
not the level's). ``cos2`` weighs each view by cos^2 of its viewing angle instead of equally.
Writes ``benchmarks/results/<name>.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402

from consistentex.consensus import CommonPart, common_part, consensus_psnr  # noqa: E402
from consistentex.metrics import eval_cameras  # noqa: E402
from consistentex.render import render_gbuffers  # noqa: E402
from consistentex.tasks.context import RunContext  # noqa: E402
from consistentex.tasks.stages import load_gbuffers, run_perturbation  # noqa: E402


def held_out(ctx: RunContext) -> tuple[list, object]:
    """The run's held-out cameras (as its evaluate stage makes them) and their G-buffers."""
    cfg, cams = ctx.config, ctx.cameras()
    eval_cams = eval_cameras(cfg, cams)
    return eval_cams, render_gbuffers(ctx.mesh, eval_cams, albedo=None)


def bounds(img: np.ndarray, common: CommonPart, truth: np.ndarray, mask: np.ndarray) -> dict:
    """:func:`consensus_psnr` rounded, under this benchmark's short keys."""
    r = consensus_psnr(img, truth, mask, common)
    return {"illum": round(r["illumination"], 2), "drift": round(r["drift"], 2), "both": round(r["both"], 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="finished synthetic runs (perturbed views)")
    ap.add_argument("--clean", type=Path, default=None,
                    help="a run of the same mesh, rig and seed on clean views: its renders get the common fields")
    ap.add_argument("--weights", choices=["equal", "cos2"], default="equal")
    ap.add_argument("--levels", nargs="+", default=[""], metavar="K=V[,K=V]",
                    help="perturb fields to override, one row per level (e.g. drift_px=6 illumination_severity=0.5); "
                         "'' = the run's own. With an override the run's PSNR is not the level's")
    ap.add_argument("--name", default="oracle")
    a = ap.parse_args()
    clean = None
    if a.clean is not None:
        ctx = RunContext.load(a.clean / "run.zarr")
        clean = ctx.store.read("metrics", "result"), json.loads((a.clean / "metrics.json").read_text())["psnr"]
    rows = []
    for run in a.runs:
        m = json.loads((run / "metrics.json").read_text())
        ctx = RunContext.load(run / "run.zarr")
        cams, gb = ctx.cameras(), load_gbuffers(ctx)
        eval_cams, egb = held_out(ctx)
        truth, mask = ctx.store.read("metrics", "truth"), ctx.store.read("metrics", "mask")
        views = {"selected": [int(v) for v in m["selected_views"]], "candidates": list(range(len(cams)))}
        for level in a.levels:
            over = {}
            for kv in filter(None, level.split(",")):
                k, _, v = kv.partition("=")
                over[k.strip()] = float(v)
            p = run_perturbation(ctx.config, over)
            row = {"run": str(run), "level": level, "selected": len(views["selected"]), "candidates": len(cams),
                   "weights": a.weights, "drift_px": p.drift_px, "illumination_severity": p.illumination_severity,
                   "content_severity": p.content_severity}
            if not over:
                row["psnr"] = round(m["psnr"], 2)
            if clean is not None:
                row["clean_psnr"] = round(clean[1], 2)
            for name, subset in views.items():
                common = common_part(ctx.mesh, cams, gb, p, subset, eval_cams, egb, a.weights)
                row[f"truth_with_common_{name}"] = bounds(truth, common, truth, mask)
                if clean is not None:
                    row[f"clean_with_common_{name}"] = bounds(clean[0], common, truth, mask)
            rows.append(row)
            print(json.dumps(row), flush=True)
    write_results(a.name, {"rows": rows})


if __name__ == "__main__":
    main()
