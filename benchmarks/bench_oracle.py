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
from consistentex.metrics import held_out_cameras  # noqa: E402
from consistentex.render import render_gbuffers  # noqa: E402
from consistentex.tasks.context import RunContext  # noqa: E402
from consistentex.tasks.stages import load_gbuffers, run_perturbation  # noqa: E402


def common_fields(run: Path, views: dict[str, list[int]], weighting: str = "equal", perturb_overrides: dict | None = None) -> dict:
    """The held-out renders of ``run`` and, per view subset, the common part of the views' fields
    at their pixels (:func:`consistentex.consensus.common_part`). ``perturb_overrides`` replace
    fields of the run's ``perturb`` config (other severities on the same rig: the truth and the
    geometry do not depend on them)."""
    ctx = RunContext.load(run / "run.zarr")
    cfg, s = ctx.config, ctx.store
    cams = ctx.cameras()
    gb = load_gbuffers(ctx)
    eval_cams = held_out_cameras(cfg.eval.held_out_views, cams[0].width, cams[0].height, seed=cfg.seed,
                                 fov_deg=cfg.rig.fov_deg, margin=cfg.rig.margin, up=cfg.rig.up)
    egb = render_gbuffers(ctx.mesh, eval_cams, albedo=None)
    out = {"truth": s.read("metrics", "truth"), "mask": s.read("metrics", "mask"), "fields": {}}
    for name, subset in views.items():
        out["fields"][name] = common_part(ctx.mesh, cams, gb, run_perturbation(cfg, perturb_overrides), subset, eval_cams, egb,
                                          weighting)
    return out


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
    for run, level in [(r, lv) for r in a.runs for lv in a.levels]:
        over = {}
        for kv in filter(None, level.split(",")):
            k, _, v = kv.partition("=")
            over[k.strip()] = float(v)
        m = json.loads((run / "metrics.json").read_text())
        ctx = RunContext.load(run / "run.zarr")
        n = len(ctx.cameras())
        p = run_perturbation(ctx.config, over)
        views = {"selected": [int(v) for v in m["selected_views"]], "candidates": list(range(n))}
        f = common_fields(run, views, a.weights, over)
        row = {"run": str(run), "level": level, "selected": len(views["selected"]), "candidates": n,
               "weights": a.weights, "drift_px": p.drift_px, "illumination_severity": p.illumination_severity,
               "content_severity": p.content_severity}
        if not over:
            row["psnr"] = round(m["psnr"], 2)
        if clean is not None:
            row["clean_psnr"] = round(clean[1], 2)
        for name, fields in f["fields"].items():
            row[f"truth_with_common_{name}"] = bounds(f["truth"], fields, f["truth"], f["mask"])
            if clean is not None:
                row[f"clean_with_common_{name}"] = bounds(clean[0], fields, f["truth"], f["mask"])
        rows.append(row)
        print(json.dumps(row), flush=True)
    write_results(a.name, {"rows": rows})


if __name__ == "__main__":
    main()
