"""Prefect tasks after labeling: bake and export, evaluate against ground truth, report."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from prefect import task

from consistentex.fileio import atomic_write
from consistentex.mesh import validate_mesh

from .alternate import bake_sources
from .context import RunContext, as_index
from .runner import CPU_SUFFIX, RSS_SUFFIX, StageOutput, registry, result_groups, run_stage
from .sift_pairs import stage_gbuffers
from .stages import TASK_OPTS, load_gbuffers

OUTPUT_FILES = ("textured.glb", "textured.obj", "textured.mtl", "textured.png")
#: Coverage (fraction of faces textured) below which the terminal and the report warn.
LOW_COVERAGE = 0.9


def _result_mesh(ctx: RunContext):
    s = ctx.store
    V, F, uv, tex = (s.read("bake", k) for k in ("vertices", "faces", "uv", "texture"))
    return validate_mesh(V, F, uv=uv, textures=(tex,), face_material=np.zeros(len(F), np.int32), source="result")


def compute_bake(ctx: RunContext, t: int) -> StageOutput:
    """The labelled views baked into a UV atlas (``consistentex.bake.bake.bake``), exported as
    GLB and OBJ (written before the marker: a bake killed after them is redone and rewrites them)."""
    from consistentex.bake.atlas import uv_atlas
    from consistentex.bake.bake import bake
    from consistentex.export import export_glb, export_obj

    cfg = ctx.config
    mesh = ctx.mesh.without_texture()
    atlas = uv_atlas(mesh, use_existing_uv=cfg.bake.use_existing_uv, size=cfg.bake.size, padding=cfg.bake.gutter)
    views, warp_fn, leveling_views = bake_sources(ctx)
    # method 'full' sees the selected views without the regions Stage III a cut out (selection.regions)
    res, attrs = bake(cfg.method, mesh, atlas, ctx.cameras(), views, stage_gbuffers(ctx),
                      as_index(ctx.store.read("labels", "labels")), selected=as_index(ctx.store.read("select", "indices")),
                      size=cfg.bake.size, gutter=cfg.bake.gutter, seam_leveling=bool(cfg.bake.seam_leveling),
                      blend_sigma=cfg.bake.blend_sigma or None, warp_fn=warp_fn, leveling_views=leveling_views)
    attrs["through_warp"] = warp_fn is not None
    attrs.update(atlas=atlas.source, n_unseen_texels=int(res.n_unseen_texels), n_texels=int(res.n_texels),
                 n_fallback_texels=int(res.n_fallback_texels))
    ctx.out_dir.mkdir(parents=True, exist_ok=True)
    export_glb(ctx.out_dir / "textured.glb", atlas.vertices, atlas.faces, atlas.uv, res.texture)
    export_obj(ctx.out_dir / "textured.obj", atlas.vertices, atlas.faces, atlas.uv, res.texture,
               texture_name="textured.png")
    return StageOutput({"texture": res.texture, "vertices": atlas.vertices, "faces": atlas.faces, "uv": atlas.uv},
                       attrs)




@task(name="bake-export", **TASK_OPTS)
def bake_task(store_path: str, upstream: str = "") -> str:
    """Bake the labelled views into a UV atlas, export GLB and OBJ -> ``bake/`` + files."""
    return run_stage(store_path, registry().BAKE)


def _consensus(ctx: RunContext, views: list[int], eval_cams: list, ev: dict) -> dict:
    """``consensus_psnr`` and ``consensus`` of metrics.json: the truth with the selected views'
    common illumination and drift (:mod:`consistentex.consensus`); nothing when the run's views
    have neither. An optional score: if it fails, the run records null and a warning instead."""
    from consistentex.consensus import common_part, consensus_psnr
    from consistentex.render import render_gbuffers

    from .stages import run_perturbation

    p = run_perturbation(ctx.config)
    if p.illumination_severity == 0 and p.drift_px == 0:
        return {}
    t0 = time.perf_counter()
    # stride round(side / 256): every pixel up to 383 px, every other one up to 639 px, ...
    # (the fields are smooth; the cost is per pixel scored)
    stride = max(1, round(max(eval_cams[0].width, eval_cams[0].height) / 256))
    try:
        cp = common_part(ctx.mesh, ctx.cameras(), load_gbuffers(ctx), p, views, eval_cams,
                         render_gbuffers(ctx.mesh, eval_cams, albedo=None), stride=stride)
        r = consensus_psnr(ev["truth"], ev["truth"], ev["mask"], cp)
    except Exception as e:  # noqa: BLE001 (a diagnostic must not fail the run's metrics)
        return {"consensus_psnr": None, "consensus": {"error": f"{type(e).__name__}: {e}"}}
    kinds = {"illumination": p.illumination_severity > 0, "drift": p.drift_px > 0}
    return {"consensus_psnr": r["both"],
            "consensus": {**{k: (r[k] if on else None) for k, on in kinds.items()}, "both": r["both"],
                          "views": len(views), "stride": stride, "seen_fraction": cp.seen_fraction(ev["mask"]),
                          "seconds": round(time.perf_counter() - t0, 2)}}


def compute_metrics(ctx: RunContext, t: int) -> StageOutput:
    """Metrics -> ``metrics/`` and ``metrics.json``: held-out PSNR/SSIM (when ground truth
    exists), seam error, coverage, stage times."""
    from consistentex.metrics import coverage, eval_cameras, evaluate_texture, seam_error
    from consistentex.synthetic import ground_truth

    cfg = ctx.config
    t0, c0 = time.perf_counter(), time.process_time()
    result = _result_mesh(ctx)
    mesh = ctx.mesh
    # The result lives in input coordinates with the input's own unit transform.
    result = type(result)(result.vertices, result.faces, result.uv, result.textures, result.face_material,
                          mesh.to_unit, "result")
    labels = as_index(ctx.store.read("labels", "labels"))
    cams = ctx.cameras()
    n_eval = cfg.eval.held_out_views
    metrics: dict = {"method": cfg.method, "select": cfg.select,
                     "selected_views": as_index(ctx.store.read("select", "indices")).tolist(),
                     "coverage": float(coverage(mesh, labels=labels)), **ctx.store.attrs("bake")}
    if cfg.select:  # candidates that disagreed with the others everywhere (SelectConfig.outlier_z)
        metrics["outlier_views"] = ctx.store.attrs("select").get("outliers", [])
    if metrics["coverage"] < LOW_COVERAGE:
        metrics["warnings"] = [f"low coverage: only {metrics['coverage']:.1%} of the faces are textured (seen by a "
                               "selected view); add views of the missing sides"]
    metrics.pop("marker", None)
    if cfg.method == "full":
        la = ctx.store.attrs("labels")
        metrics["ablation"] = {"no_select": not cfg.select, "no_align": not cfg.alternation.align,
                               "no_alternation": cfg.alternation.iterations == 1}
        metrics["iterations_run"] = la.get("iterations_run")
        metrics["alternation"] = la.get("alternation")
        metrics["color_residual_before"] = la.get("color_residual_before")
        metrics["color_residual_after"] = la.get("color_residual_after")
    arrays = {}
    synthetic = ctx.store.attrs("views").get("source") == "synthetic"
    if n_eval > 0:
        eval_cams = eval_cameras(cfg, cams)
        if synthetic:
            gt = ground_truth(mesh, ctx.texture, seed=cfg.seed)
            ev = evaluate_texture(result, gt.mesh if gt.albedo == "texture" else gt.albedo, eval_cams)
            metrics.update(psnr=float(ev["psnr"]), ssim=float(ev["ssim"]),
                           psnr_per_view=[float(x) for x in ev["psnr_per_view"]])
            arrays.update(result=ev["result"], truth=ev["truth"], mask=ev["mask"], face_id=ev["face_id"])
            seam = seam_error(ev["face_id"], labels, ev["result"])
            if cfg.eval.consensus:
                metrics.update(_consensus(ctx, metrics["selected_views"], eval_cams, ev))
                if "error" in metrics.get("consensus", {}):
                    metrics.setdefault("warnings", []).append(
                        f"consensus_psnr not computed: {metrics['consensus']['error']}")
        else:
            from consistentex.render import render_gbuffers

            gbr = render_gbuffers(result, eval_cams)
            arrays.update(result=gbr.albedo, mask=gbr.mask, face_id=gbr.face_id)
            seam = seam_error(gbr.face_id, labels, gbr.albedo)
        metrics["seam_error"] = seam.as_dict()
    recorded = dict(ctx.store.attrs("timings"))
    used = result_groups(ctx)  # not the stages of another config still in the store
    timings = {k: v for k, v in recorded.items() if k in used}
    timings["evaluate"] = round(time.perf_counter() - t0, 4)  # this stage (the runner records it as 'metrics')
    metrics["timings_s"] = timings
    metrics["peak_rss_mb"] = {k[: -len(RSS_SUFFIX)]: v for k, v in recorded.items()
                              if k.endswith(RSS_SUFFIX) and k[: -len(RSS_SUFFIX)] in used}
    # CPU seconds per stage (tasks.runner.CPU_SUFFIX): beside the wall seconds, what a busy
    # machine does not inflate; the pair flows' are their workers'
    cpu = {k[: -len(CPU_SUFFIX)]: v for k, v in recorded.items() if k.endswith(CPU_SUFFIX)}
    cpu["evaluate"] = round(time.process_time() - c0, 4)
    metrics["cpu_s"] = {k: cpu[k] for k in timings if k in cpu}
    _write_json(ctx.out_dir / "metrics.json", metrics)
    return StageOutput(arrays, {"metrics": json.loads(json.dumps(metrics, default=float))}, per_view=tuple(arrays))




@task(name="evaluate", **TASK_OPTS)
def evaluate_task(store_path: str, upstream: str = "") -> str:
    """Metrics -> ``metrics/`` and ``metrics.json`` (see :func:`compute_metrics`)."""
    return run_stage(store_path, registry().METRICS)


#: The flow's own timings (``{name: seconds}``, e.g. its total) for the report: attributes of
#: this group (apart from the stages' ``timings``), written by :func:`record_flow_timings`.
FLOW_TIMINGS = "flow_timings"


def record_flow_timings(store_path: str, timings: dict) -> None:
    """Keep the flow's own timings (not a stage's) for the report."""
    g = RunContext.load(store_path).store.root.require_group(FLOW_TIMINGS)
    g.attrs.update({k: round(float(v), 3) for k, v in timings.items()})


@task(name="report", **TASK_OPTS)
def report_task(store_path: str, upstream: str = "", extra_timings: dict | None = None) -> str:
    """``report.html`` (:func:`compute_report`); ``extra_timings`` (the flow's total) are
    recorded for it first. Returns its fingerprint."""
    if extra_timings:
        record_flow_timings(store_path, extra_timings)
    return run_stage(store_path, registry().REPORT)


def compute_report(ctx: RunContext, t: int) -> StageOutput:
    """``report.html``: candidates, labels on renders, result vs ground truth, metrics, timings."""
    from consistentex.report import write_report

    s = ctx.store
    metrics = dict(s.attrs("metrics").get("metrics", {}))
    cpu = metrics.get("cpu_s") or {}
    timings = {k: {"seconds": v, **({"CPU seconds": cpu[k]} if k in cpu else {})}
               for k, v in metrics.get("timings_s", {}).items()}
    flow_timings = s.attrs(FLOW_TIMINGS) if s.has(FLOW_TIMINGS) else {}
    for k, v in flow_timings.items():
        timings[k] = {"seconds": v}
    views_attrs = s.attrs("views")
    corrupted = views_attrs.get("perturbation", {}).get("content", {}).get("views")
    evaluation = None
    if s.has("metrics", "truth"):
        evaluation = {k: s.read("metrics", k) for k in ("result", "truth", "mask")}
        evaluation.update(psnr=metrics.get("psnr"), ssim=metrics.get("ssim"))
    label_views = None
    if s.has("metrics", "face_id"):
        label_views = (s.read("metrics", "face_id")[:4], as_index(s.read("labels", "labels")))
    table = {k: v for k, v in metrics.items() if not isinstance(v, (list, dict))}
    if "seam_error" in metrics:
        table.update({f"seam_{k}": v for k, v in metrics["seam_error"].items()})
    summary = {"mesh": ctx.mesh_path, "faces": ctx.mesh.n_faces, "views": ctx.views_path or (f"diffusion: {views_attrs['prompt']!r}" if views_attrs.get("prompt") else "synthetic"),
               "method": ctx.config.method, "view selection": ctx.config.select, "seed": ctx.config.seed,
               "config hash": ctx.config.hash()}
    from consistentex.mesh import describe_up_axis

    summary["up axis"] = describe_up_axis(ctx.mesh_path, ctx.config.rig.up).removeprefix("up axis: ")
    if views_attrs.get("ground_truth_description"):
        summary["ground truth"] = views_attrs["ground_truth_description"].removeprefix("ground truth: ")
    for k, w in enumerate(metrics.get("warnings") or []):
        summary[f"warning {k + 1}"] = w
    if ctx.config.method == "full":
        for k in ("no_select", "no_align", "no_alternation"):
            summary[f"ablation {k}"] = metrics.get("ablation", {}).get(k)
    write_report(ctx.out_dir / "report.html", f"consistentex: {Path(ctx.mesh_path).name}", summary=summary,
                 candidates=s.read("views", "images"), corrupted=corrupted,
                 selected=as_index(s.read("select", "indices")).tolist() if ctx.config.select else None,
                 label_views=label_views, evaluation=evaluation, metrics=table, timings=timings,
                 inputs_vs_result=_inputs_vs_result(ctx), **_alignment_pictures(ctx))
    return StageOutput({}, {"path": str(ctx.out_dir / "report.html")})


def _inputs_vs_result(ctx: RunContext, n: int = 4):
    """The result rendered from up to ``n`` of the selected input viewpoints, beside those views."""
    from consistentex.render import render_gbuffers

    sel = as_index(ctx.store.read("select", "indices"))[:n]
    cams = [ctx.cameras()[i] for i in sel]
    renders = render_gbuffers(_result_mesh(ctx), cams).albedo
    return ctx.store.read("views", "images", sel), renders, [f"view {i}" for i in sel]


def _alignment_pictures(ctx: RunContext, n_views: int = 6, n_pairs: int = 3) -> dict:
    """Report material of method 'full': colour before/after, aligned pairs before/after the warp
    of the last alternation, and the per-iteration table."""
    from consistentex.align.pairs import warped_into
    from consistentex.report import checker_composite

    from .alternate import COLOR, warp_stage
    from .sift_pairs import flow_stage

    s = ctx.store
    out: dict = {}
    attrs = s.attrs("labels")
    if ctx.config.method != "full":
        return out
    out["alternation"] = attrs.get("alternation")
    if not s.has(COLOR, "images"):
        return out
    sel = as_index(s.read("select", "indices"))
    k = min(n_views, len(sel))
    out["color"] = (s.read("views", "images", sel[:k]), s.read(COLOR, "images", np.arange(k)),
                    [f"view {i}" for i in sel[:k]])
    frac = np.asarray(s.attrs(COLOR).get("regions_fraction") or [], dtype=np.float64)
    if s.attrs(COLOR).get("regions_cut_px") and s.has(COLOR, "usable"):
        from consistentex.report import mark_regions

        most = [int(q) for q in np.argsort(-frac, kind="stable")[:n_views] if frac[q] > 0]
        usable = np.asarray(s.read(COLOR, "usable", np.asarray(most)), dtype=bool)
        masks = np.asarray(s.read("views", "masks", sel[most]), dtype=bool)
        images = s.read("views", "images", sel[most])
        out["regions"] = ([mark_regions(im, m & ~u) for im, m, u in zip(images, masks, usable)],
                          [f"view {sel[q]}: {100 * frac[q]:.0f} % cut" for q in most])
    t = int(attrs.get("iterations_run", 1)) - 1
    fg = flow_stage(0)  # every iteration aligns the same pairs
    if not (s.has(warp_stage(t), "images") and s.has(fg, "pairs")):
        return out
    pairs = as_index(s.read(fg, "pairs")).reshape(-1, 2)
    area = np.asarray(s.read(fg, "overlap_px")) if s.has(fg, "overlap_px") else np.zeros(len(pairs))
    pos = {int(v): q for q, v in enumerate(sel)}
    show = [pairs[q] for q in np.argsort(-area, kind="stable")[:n_pairs]]
    views = sorted({pos[int(v)] for p in show for v in p})
    gb = load_gbuffers(ctx, sel[views])
    cams = [ctx.cameras()[sel[v]] for v in views]
    before = s.read(COLOR, "images", np.asarray(views))
    after = s.read(warp_stage(t), "images", np.asarray(views))
    rows = []
    for i, j in show:
        a, b = views.index(pos[int(i)]), views.index(pos[int(j)])
        rows.append((checker_composite(before[a], warped_into(ctx.mesh, gb, cams, before, a, b)),
                     checker_composite(after[a], warped_into(ctx.mesh, gb, cams, after, a, b)), f"views {i}, {j}"))
    out["aligned_pairs"] = rows
    return out


def _strict(obj):
    """``obj`` with every non-finite float (NaN, Infinity) as None: strict JSON parsers reject them."""
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _write_json(path: Path, obj: dict) -> None:
    atomic_write(path, json.dumps(_strict(obj), indent=2, default=float, allow_nan=False))

