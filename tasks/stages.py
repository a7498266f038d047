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
from pathlib import Path

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from consistentex.render import GBuffers, render_gbuffers
from consistentex.rig import default_rig

from .context import RunContext, as_index
from .runner import StageOutput, registry, run_stage

log = logging.getLogger("consistentex")

RENDER_KEYS = ("face_id", "bary", "depth", "normal", "mask")
TASK_OPTS = dict(cache_policy=NO_CACHE, retries=1, retry_delay_seconds=2)


def load_gbuffers(ctx: RunContext, views: np.ndarray | None = None) -> GBuffers:
    """The G-buffers of all views, or of ``views`` only (reading just their chunks)."""
    s = ctx.store
    if views is None:
        return GBuffers(*(s.read("render", k) for k in RENDER_KEYS), albedo=None)
    idx = as_index(views)  # RunStore.read: only the chunks those views span
    return GBuffers(*(s.read("render", k, idx) for k in RENDER_KEYS), albedo=None)


# --- the stages before the loop, as stage specs (run by tasks.runner.run_stage) -------------

def input_sources(ctx: RunContext, t: int = 0) -> str:
    """What a stage reading the run's input files depends on besides its config: their paths."""
    return f"|{ctx.texture}|{ctx.views_path}"


def cameras_salt(ctx: RunContext, t: int = 0) -> str:
    gen = ctx.config.generate
    many = gen.prompt and not ctx.views_path and gen.candidates_per_pose > 1
    return input_sources(ctx) + (f"|x{gen.candidates_per_pose}" if many else "")


def compute_imported(ctx: RunContext, t: int) -> StageOutput:
    """Views made elsewhere (``--views``): their images, masks (when any) and cameras."""
    from consistentex.cameras import stack_cameras
    from consistentex.views_io import load_transforms

    imported = load_transforms(ctx.views_path, ctx.mesh)
    arrays = {"images": imported.images, **({"masks": imported.masks} if imported.masks is not None else {})}
    per_view = tuple(arrays)
    arrays.update({f"camera_{k}": v for k, v in stack_cameras(imported.cameras).items()})
    return StageOutput(arrays, {"names": list(imported.names)}, per_view=per_view)


def compute_cameras(ctx: RunContext, t: int) -> StageOutput:
    from consistentex.cameras import stack_cameras

    if ctx.views_path:  # the imported views' cameras (the ``imported`` stage read them)
        return StageOutput({k: ctx.store.read("imported", f"camera_{k}") for k in ("K", "R", "t", "size")})
    cams = default_rig(ctx.config.rig)
    if ctx.config.generate.prompt:  # Stage I by diffusion: the rig once per candidate set
        from consistentex.generate.stage import repeat_cameras

        cams = repeat_cameras(cams, ctx.config.generate.candidates_per_pose)
    return StageOutput(stack_cameras(cams))


def compute_render(ctx: RunContext, t: int) -> StageOutput:
    gb = render_gbuffers(ctx.mesh, ctx.cameras(), albedo=None)
    return StageOutput({k: getattr(gb, k) for k in RENDER_KEYS}, per_view=RENDER_KEYS)


def run_perturbation(cfg, overrides: dict | None = None):
    """The ``PerturbConfig`` a synthetic run's views are made with: ``cfg.perturb`` (with
    ``overrides`` of its fields) seeded by the run's seed."""
    from consistentex.perturb import PerturbConfig

    p = cfg.perturb if not overrides else PerturbConfig.model_validate({**cfg.perturb.model_dump(), **overrides})
    return p.model_copy(update={"seed": p.seed + cfg.seed})


def compute_views(ctx: RunContext, t: int) -> StageOutput:
    cfg = ctx.config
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

        perturb = run_perturbation(cfg)
        gt = ground_truth(ctx.mesh, ctx.texture, seed=cfg.seed)
        sv = synthesize_views(gt, ctx.cameras(), gb, perturb)
        arrays = {"images": sv.images, "masks": sv.masks, "clean": sv.clean}
        attrs.update(source="synthetic", ground_truth=gt.kind, ground_truth_description=gt.description,
                     perturbation=json.loads(json.dumps(sv.record(), default=str)))
    # The candidates in nerfstudio's format, to edit in other tools and bring back with --views.
    from consistentex.views_io import save_transforms

    save_transforms(transforms_path(ctx), ctx.mesh, ctx.cameras(), arrays["images"], arrays["masks"])
    return StageOutput(arrays, attrs, per_view=tuple(arrays))


def transforms_path(ctx: RunContext) -> Path:
    return ctx.out_dir / "candidates" / "transforms.json"


def compute_select(ctx: RunContext, t: int) -> StageOutput:
    from consistentex.select.stage import select_candidates

    n = len(ctx.cameras())
    if not ctx.config.select:
        return StageOutput({"indices": np.arange(n, dtype=np.int64)}, {"enabled": False})
    if not ctx.config.selection.views:  # every candidate kept; only their regions are selected (Stage III a)
        return StageOutput({"indices": np.arange(n, dtype=np.int64)}, {"enabled": True, "views": False})
    st = select_candidates(ctx.mesh, load_gbuffers(ctx), ctx.cameras(), ctx.store.read("views", "images"),
                           ctx.config.selection)
    res = st.selection
    return StageOutput({"indices": np.asarray(res.indices, dtype=np.int64), "scores": st.scores,
                        "consistency": st.consistency, "z_rounds": np.asarray(res.z_rounds, dtype=np.float64)},
                       {"enabled": True, "objective": float(res.objective), "seconds": st.seconds,
                        "outliers": np.flatnonzero(st.outliers).tolist()})


def compute_baseline_labels(ctx: RunContext, t: int) -> StageOutput:
    from consistentex.stitch.methods import label_faces

    sel = as_index(ctx.store.read("select", "indices"))
    res = label_faces(ctx.config.method, ctx.mesh, load_gbuffers(ctx, sel), [ctx.cameras()[i] for i in sel],
                      ctx.store.read("views", "images", sel), ctx.config.mvs)
    return StageOutput({"labels": np.where(res.labels >= 0, sel[np.clip(res.labels, 0, None)], -1)}, res.attrs)


def baseline_labels_sections(cfg) -> tuple:
    # 'average' labels by visibility alone: its labels do not depend on the mvs section
    return ("method",) + (("mvs",) if cfg.method != "average" else ())


# The tasks keep an ``upstream`` argument (the previous stage's fingerprint, which orders them in
# a flow); what a stage depends on is its spec's upstream groups.

@task(name="import-views", **TASK_OPTS)
def imported_task(store_path: str) -> str:
    """Views made elsewhere (``--views``): images, masks and cameras -> ``imported/``."""
    return run_stage(store_path, registry().IMPORTED)


@task(name="cameras", **TASK_OPTS)
def cameras_task(store_path: str) -> str:
    """Candidate cameras: the default rig (synthetic runs) or the imported views' cameras."""
    return run_stage(store_path, registry().CAMERAS)


@task(name="render", **TASK_OPTS)
def render_task(store_path: str, upstream: str = "") -> str:
    """G-buffers of every candidate camera -> ``render/``."""
    return run_stage(store_path, registry().RENDER)


@task(name="generate-views", **TASK_OPTS)
def views_task(store_path: str, upstream: str = "") -> str:
    """Stage I: the candidate RGB views -> ``views/`` (imported, generated from the prompt by
    diffusion, or synthetic with ground truth), and ``candidates/transforms.json``."""
    return run_stage(store_path, registry().VIEWS)


@task(name="select-views", **TASK_OPTS)
def select_task(store_path: str, upstream: str = "") -> str:
    """Stage II: sequential-SDP view selection -> ``select/`` (all views when selection is off)."""
    return run_stage(store_path, registry().SELECT)


@task(name="label-faces", **TASK_OPTS)
def label_task(store_path: str, upstream: str = "") -> str:
    """Per-face view labels of a baseline method -> ``labels/`` (labels index the candidates)."""
    return run_stage(store_path, registry().BASELINE_LABELS)

