"""Prefect tasks, one per stage of ``texture_mesh``.

Each task takes the run store's path, reads its inputs from the store, calls library functions
of :mod:`consistentex`, writes its outputs and a completion marker, and returns a short string
(the stage's fingerprint). A task whose marker matches its config and inputs returns at once,
so a rerun redoes only what changed or what was killed half-way. The store is the cache, so
Prefect's own result caching is off (``NO_CACHE``): inputs are paths, never arrays.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from consistentex.correspond import face_visibility
from consistentex.errors import InputError
from consistentex.render import GBuffers, render_gbuffers
from consistentex.rig import default_rig

from .context import RunContext, as_index, thread_limits

log = logging.getLogger("consistentex")

RENDER_KEYS = ("face_id", "bary", "depth", "normal", "mask")
TASK_OPTS = dict(cache_policy=NO_CACHE, retries=1, retry_delay_seconds=2)


def _timed(ctx: RunContext, stage: str, seconds: float) -> None:
    """Record a stage's wall time, and the process's peak RSS so far, in the store."""
    import resource

    g = ctx.store.root.require_group("timings")
    g.attrs[stage] = round(seconds, 4)
    g.attrs[f"{stage}_peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def load_gbuffers(ctx: RunContext, views: np.ndarray | None = None) -> GBuffers:
    """The G-buffers of all views, or of ``views`` only (reading just their chunks)."""
    s = ctx.store
    if views is None:
        return GBuffers(*(s.read("render", k) for k in RENDER_KEYS), albedo=None)
    idx = as_index(views)  # orthogonal selection: zarr reads only those views' chunks
    return GBuffers(*(s.read("render", k, idx) for k in RENDER_KEYS), albedo=None)


def open_stage(store_path: str, stage: str, parts: tuple[str, ...], upstream: str = "", sources: bool = False):
    """The run context, this stage's hash (the named config sections, plus the run's texture and
    views files when ``sources``) and whether the store already holds the stage complete for
    this hash and ``upstream``."""
    ctx = RunContext.load(store_path)
    h = ctx.config.stage_hash(*parts) + (f"|{ctx.texture}|{ctx.views_path}" if sources else "")
    return ctx, h, ctx.store.is_complete(stage, h, upstream)


@task(name="cameras", **TASK_OPTS)
def cameras_task(store_path: str) -> str:
    """Candidate cameras: the default rig (synthetic runs) or the imported views' cameras."""
    ctx, h, done = open_stage(store_path, "cameras", ("rig",), sources=True)
    gen = ctx.config.generate
    if gen.prompt and not ctx.views_path and gen.candidates_per_pose > 1:
        h += f"|x{gen.candidates_per_pose}"
        done = ctx.store.is_complete("cameras", h, "")
    if done:
        return ctx.store.fingerprint("cameras")
    t0 = time.perf_counter()
    if ctx.views_path:
        from consistentex.views_io import load_transforms

        imported = load_transforms(ctx.views_path, ctx.mesh)
        cams = imported.cameras
        ctx.store.write_stage("imported", {"images": imported.images,
                                           **({"masks": imported.masks} if imported.masks is not None else {})}, h,
                              per_view=True)
    else:
        cams = default_rig(ctx.config.rig)
        if ctx.config.generate.prompt:  # Stage I by diffusion: the rig once per candidate set
            from consistentex.generate.stage import repeat_cameras

            cams = repeat_cameras(cams, ctx.config.generate.candidates_per_pose)
    ctx.write_cameras(cams, h)
    _timed(ctx, "cameras", time.perf_counter() - t0)
    return ctx.store.fingerprint("cameras")


@task(name="render", **TASK_OPTS)
def render_task(store_path: str, upstream: str) -> str:
    """G-buffers of every candidate camera -> ``render/``."""
    ctx, h, done = open_stage(store_path, "render", ("rig",), upstream)
    if done:
        return ctx.store.fingerprint("render")
    t0 = time.perf_counter()
    thread_limits()
    gb = render_gbuffers(ctx.mesh, ctx.cameras(), albedo=None)
    ctx.store.write_stage("render", {k: getattr(gb, k) for k in RENDER_KEYS}, h, upstream, per_view=True)
    _timed(ctx, "render", time.perf_counter() - t0)
    return ctx.store.fingerprint("render")


@task(name="generate-views", **TASK_OPTS)
def views_task(store_path: str, upstream: str) -> str:
    """Stage I: the candidate RGB views -> ``views/`` (imported, generated from the prompt by
    diffusion, or synthetic with ground truth)."""
    ctx, h, done = open_stage(store_path, "views", ("perturb", "seed", "generate"), upstream, sources=True)
    cfg = ctx.config
    if done:
        return ctx.store.fingerprint("views")
    t0 = time.perf_counter()
    gb = load_gbuffers(ctx)
    attrs = {}
    if ctx.views_path:
        images = ctx.store.read("imported", "images")
        masks = ctx.store.read("imported", "masks") if ctx.store.has("imported", "masks") else gb.mask
        arrays = {"images": images, "masks": masks & gb.mask}
        attrs["source"] = "imported"
    elif cfg.generate.prompt:
        from consistentex.generate.stage import generate_candidates

        gv = generate_candidates(ctx.mesh, ctx.cameras(), gb, cfg.generate, seed=cfg.seed,
                                 use_existing_uv=cfg.bake.use_existing_uv)
        arrays = {"images": gv.images, "masks": gv.masks}
        attrs.update(source="diffusion", prompt=cfg.generate.prompt, negative_prompt=cfg.generate.negative_prompt,
                     model_dir=cfg.generate.model_dir, generate=gv.record())
    else:
        from consistentex.synthetic import ground_truth, synthesize_views

        perturb = cfg.perturb.model_copy(update={"seed": cfg.perturb.seed + cfg.seed})
        gt = ground_truth(ctx.mesh, ctx.texture, seed=cfg.seed)
        sv = synthesize_views(gt, ctx.cameras(), gb, perturb)
        arrays = {"images": sv.images, "masks": sv.masks, "clean": sv.clean}
        attrs.update(source="synthetic", ground_truth=gt.kind, ground_truth_description=gt.description, perturbation=json.loads(json.dumps(sv.record(), default=str)))
    ctx.store.write_stage("views", arrays, h, upstream, attrs, per_view=True)
    # The candidates in nerfstudio's format, to edit in other tools and bring back with --views.
    from consistentex.views_io import save_transforms

    save_transforms(ctx.out_dir / "candidates" / "transforms.json", ctx.mesh, ctx.cameras(), arrays["images"],
                    arrays["masks"])
    _timed(ctx, "views", time.perf_counter() - t0)
    return ctx.store.fingerprint("views")


@task(name="select-views", **TASK_OPTS)
def select_task(store_path: str, upstream: str) -> str:
    """Stage II: sequential-SDP view selection -> ``select/`` (all views when selection is off)."""
    from consistentex.select.stage import select_candidates

    ctx, h, done = open_stage(store_path, "select", ("selection", "select"), upstream)
    cfg = ctx.config
    if done:
        return ctx.store.fingerprint("select")
    t0 = time.perf_counter()
    n = len(ctx.cameras())
    if not cfg.select:
        ctx.store.write_stage("select", {"indices": np.arange(n)}, h, upstream, {"enabled": False})
        return ctx.store.fingerprint("select")
    images = ctx.store.read("views", "images")
    st = select_candidates(ctx.mesh, load_gbuffers(ctx), ctx.cameras(), images, cfg.selection)
    res = st.selection
    ctx.store.write_stage("select", {"indices": np.asarray(res.indices, dtype=np.int64), "scores": st.scores,
                                     "consistency": st.consistency, "z_rounds": np.asarray(res.z_rounds, dtype=np.float64)},
                          h, upstream, {"enabled": True, "objective": float(res.objective), "seconds": st.seconds})
    _timed(ctx, "select", time.perf_counter() - t0)
    return ctx.store.fingerprint("select")


@task(name="label-faces", **TASK_OPTS)
def label_task(store_path: str, upstream: str) -> str:
    """Per-face view labels of the chosen method -> ``labels/`` (labels index the candidates)."""
    from consistentex.stitch.mvs import best_view_labels, mvs_data_terms, mvs_labels

    ctx, h, done = open_stage(store_path, "labels", ("method", "mvs"), upstream)
    cfg = ctx.config
    if done:
        return ctx.store.fingerprint("labels")
    t0 = time.perf_counter()
    sel = as_index(ctx.store.read("select", "indices"))
    mesh = ctx.mesh
    cams = [ctx.cameras()[i] for i in sel]
    gb = load_gbuffers(ctx, sel)
    images = ctx.store.read("views", "images")[sel]
    attrs: dict = {"method": cfg.method}
    if cfg.method == "average":
        local = np.full(mesh.n_faces, -1, dtype=np.int64)
        fv = face_visibility(mesh, gb, cams)
        seen = fv.area_px > 0
        local[seen.any(1)] = (fv.area_px * np.clip(fv.cos_angle, 0, None))[seen.any(1)].argmax(1)  # for the report only
    elif cfg.method == "best-view":
        cost = mvs_data_terms(mesh, gb, images, mode=cfg.mvs.data_term)
        local = best_view_labels(cost)
    elif cfg.method == "mvs":
        res = mvs_labels(mesh, gb, images, cfg.mvs, cameras=cams)
        local = res.labels
        attrs.update(energy=float(res.energy), outliers_removed=int(res.n_outliers_removed))
    else:  # RunConfig validates method; this guards library callers
        raise InputError(f"unknown method {cfg.method!r}")
    local = np.asarray(local, dtype=np.int64)
    labels = np.where(local >= 0, sel[np.clip(local, 0, None)], -1)
    ctx.store.write_stage("labels", {"labels": labels}, h, upstream, attrs)
    _timed(ctx, "labels", time.perf_counter() - t0)
    return ctx.store.fingerprint("labels")
