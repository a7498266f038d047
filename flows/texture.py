"""The per-mesh flow ``texture_mesh``: composition of the stage tasks, no math."""

from __future__ import annotations

import time
from pathlib import Path

from prefect import flow

from consistentex.config import RunConfig
from consistentex.fileio import atomic_write
from consistentex.mesh import load_mesh
from consistentex.tasks.context import RunContext
from consistentex.tasks.alternate import (
    color_task,
    final_labels_task,
    focus_task,
    labels_stage,
    stitch_task,
    warp_task,
)
from consistentex.tasks.finish import bake_task, evaluate_task, report_task
from consistentex.tasks.sift_pairs import flow_stage_complete
from consistentex.tasks.stages import cameras_task, imported_task, label_task, render_task, select_task, views_task

from .sift_pairs import needs_server, pair_task_runner, pairs_on_runner, start_pair_cluster


def open_run(mesh: str, out: str, views: str | None, texture: str | None, cfg: RunConfig) -> RunContext:
    """The run store of ``out`` for these inputs (created, or reopened: its finished stages are
    kept), ``config.yaml`` written, the store marked as not finished until the run ends."""
    m = load_mesh(mesh, max_faces=cfg.max_faces, missing_texture="warn" if cfg.allow_missing_texture else "error")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    ctx = RunContext.create(out_dir / "run.zarr", m, str(Path(mesh).resolve()), cfg, out_dir.resolve(),
                            texture=str(Path(texture).resolve()) if texture else None,
                            views_path=str(Path(views).resolve()) if views else None)
    ctx.forget_finished()
    atomic_write(out_dir / "config.yaml", cfg.to_yaml())
    return ctx


def early_stages(cfg: RunConfig, views: str | None) -> list:
    """The stages :func:`stages_before_the_flow` may compute, in the flow's order: those that
    ``texture_mesh`` computes in its own process before the pair flows or the report (which
    records the flow's total time): up to Stage III a (colour) for method 'full', up to the
    metrics for a baseline."""
    from consistentex.tasks.runner import registry

    sp = registry()
    first = ([sp.IMPORTED] if views else []) + [sp.CAMERAS, sp.RENDER, sp.VIEWS, sp.SELECT]
    if cfg.method == "full":
        return first + ([sp.COLOR] if cfg.alternation.align else [])
    return first + [sp.BASELINE_LABELS, sp.BAKE, sp.METRICS]


#: Local Dask clusters started by :func:`stages_before_the_flow` for a run's pair flows, by the
#: run store's path; :func:`texture_mesh` takes its run's (:func:`close_clusters_ahead`: the rest).
_CLUSTERS_AHEAD: dict = {}


def close_clusters_ahead() -> None:
    """Close the clusters started ahead for flows that did not take them (a run that failed or
    was refused before its flow started)."""
    while _CLUSTERS_AHEAD:
        _CLUSTERS_AHEAD.popitem()[1].close()


def stages_before_the_flow(mesh: str, out: str, views: str | None = None, texture: str | None = None,
                           config: dict | None = None, until=lambda: False, api_env: dict | None = None) -> list[str]:
    """Compute the first stages of a run (:func:`early_stages`) in this process, without
    Prefect, one after another until ``until()`` is true (called between two stages: the
    command's temporary Prefect server answers), so that the server's start (5-9 s) overlaps
    work; :func:`texture_mesh` then finds them complete in the store and goes on from there.
    A run of method 'full' with pair flows to compute on a local cluster starts that cluster
    first, in the background (its workers' environment: ``api_env``, the server's API), for the
    flow to take. A stage that fails here is left to the flow (which retries it, and reports
    what it raises). Returns the groups computed."""
    import logging

    from consistentex.tasks.runner import run_stage

    cfg = RunConfig.model_validate(config or {})
    done: list[str] = []
    if until():
        return done
    ctx = open_run(mesh, out, views, texture, cfg)
    store = str(ctx.store.path)
    if cfg.method == "full" and cfg.alternation.align and store not in _CLUSTERS_AHEAD and pairs_to_compute(ctx):
        cluster = start_pair_cluster(ctx, env=api_env)
        if cluster is not None:
            _CLUSTERS_AHEAD[store] = cluster
    for spec in early_stages(cfg, views):
        if until():
            break
        try:
            run_stage(store, spec)
        except Exception as exc:  # noqa: BLE001 (the flow runs it again and says what is wrong)
            logging.getLogger("consistentex").info("stage %s before the flow failed (left to the flow): %s",
                                                   spec.group(0), exc)
            break
        done.append(spec.group(0))
    return done


def pairs_to_compute(ctx: RunContext) -> bool:
    """Whether the run's alternation will compute pair flows: False only when the stages up to
    and including ``iter/0/flow`` are complete for this config (and ``alternation.reflow``, which
    fans out again in later iterations, is off); then no Dask cluster is started."""
    from consistentex.tasks.runner import is_done, registry

    sp = registry()
    before = ([sp.IMPORTED] if ctx.views_path else []) + [sp.CAMERAS, sp.RENDER, sp.VIEWS, sp.SELECT, sp.COLOR]
    return ctx.config.alternation.flows_each_iteration or not (all(is_done(ctx, spec, 0) for spec in before)
                                                 and flow_stage_complete(ctx, 0))


class _StageBar:
    """One call per stage, in order, on a progress bar (each stage times itself in the store)."""

    def __init__(self, n: int, progress: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=n, desc="texture", unit="stage", disable=not progress, leave=False)

    def __call__(self, name: str, task, *args):
        self.bar.set_postfix_str(name)
        out = task(*args)
        self.bar.update()
        return out


@flow(name="alternate", validate_parameters=False)
def alternate(store_path: str, progress: bool = False) -> str:
    """The bounded alternation of method 'full' (paper Sec. 3.4): for t = 0 .. T-1, colour
    adjustment (once) -> pairwise flows (one task per batch of pairs on this flow's task runner; for t >= 1
    only with ``alternation.reflow``, else the warp reuses t = 0's on the focus) -> joint
    warp -> TRW-S labels -> focused overlaps of t + 1; stops at T = ``alternation.iterations`` or
    when the labels change on fewer than ``alternation.tol`` of the faces. Returns the
    fingerprint of the final ``labels/``."""
    from consistentex.tasks.context import RunContext
    from tqdm import tqdm

    ctx = RunContext.load(store_path)
    alt = ctx.config.alternation
    T = alt.iterations if alt.align else 1
    if alt.align:
        color_task(store_path)
    t = 0
    bar = tqdm(range(T), desc="alternation", unit="iter", disable=not progress, leave=False)
    for t in bar:
        if alt.align:
            if t == 0 or alt.flows_each_iteration:
                bar.set_postfix_str(f"flows {t}")
                pairs_on_runner(store_path, t, progress)
            bar.set_postfix_str(f"warp {t}")
            warp_task(store_path, t)
        bar.set_postfix_str(f"labels {t}")
        stitch_task(store_path, t)
        changed = ctx.store.attrs(labels_stage(t)).get("changed_fraction")
        if changed is not None and changed < alt.tol:
            break
        if t < T - 1:
            focus_task(store_path, t)
    return final_labels_task(store_path, t)


@flow(name="texture-mesh", validate_parameters=False)
def texture_mesh(mesh: str, out: str, views: str | None = None, texture: str | None = None,
                 config: dict | None = None, progress: bool = False) -> dict:
    """Texture one mesh: cameras -> render -> views (Stage I) -> selection (Stage II) ->
    labels (method 'full': the :func:`alternate` subflow of Stages III and IV; a baseline's
    labels otherwise) -> bake/export -> metrics -> report. Returns the metrics dict.

    With method 'full' and Dask workers (``runtime.workers`` > 1 or ``runtime.dask_address``) the
    pair tasks run in other processes, which need a shared Prefect API server: call it through
    :func:`run_texture_mesh`, which starts one on loopback when none is configured.

    Parameters
    ----------
    mesh : path of the mesh file
    out : output folder (``textured.glb``, ``textured.obj``, ``config.yaml``, ``metrics.json``,
        ``report.html``, ``run.zarr``)
    views : nerfstudio ``transforms.json`` of imported views; None = synthetic views
    texture : image applied through the mesh's UVs as the synthetic ground truth
    config : RunConfig fields (nested dicts); defaults are the paper's values
    """
    import json

    t_start = time.perf_counter()
    cfg = RunConfig.model_validate(config or {})
    ctx = open_run(mesh, out, views, texture, cfg)
    out_dir = Path(out)
    store = str(ctx.store.path)
    pairs = cfg.method == "full" and cfg.alternation.align and pairs_to_compute(ctx)
    # the pair tasks' local cluster: started before the flow, or now; its workers warm up while
    # Stages I-III a run
    cluster = _CLUSTERS_AHEAD.pop(store, None)
    if cluster is None and pairs:
        cluster = start_pair_cluster(ctx)
    try:
        stage = _StageBar(9 if views else 8, progress)
        if views:
            stage("import-views", imported_task, store)
        fp = stage("cameras", cameras_task, store)
        fp = stage("render", render_task, store, fp)
        fp = stage("generate-views", views_task, store, fp)                 # Stage I
        fp = stage("select-views", select_task, store, fp)                  # Stage II
        if cfg.method == "full":                                            # Stages III and IV, alternated
            runner = pair_task_runner(ctx, cluster=cluster) if pairs else None  # none: nothing to fan out
            fp = stage("alternate", alternate.with_options(task_runner=runner) if runner else alternate, store, progress)
            if cluster is not None:
                cluster.close(wait=False)  # its workers end while the bake runs
        else:
            fp = stage("label-faces", label_task, store, fp)                # a baseline's labels
        fp = stage("bake-export", bake_task, store, fp)
        fp = stage("evaluate", evaluate_task, store, fp)
        stage("report", report_task, store, fp, {"total (flow)": round(time.perf_counter() - t_start, 3)})
    finally:
        if cluster is not None:
            cluster.close()
    ctx.record_finished()
    return json.loads((out_dir / "metrics.json").read_text())


def run_texture_mesh(mesh: str, out: str, views: str | None = None, texture: str | None = None,
                     config: dict | None = None, progress: bool = False) -> dict:
    """:func:`texture_mesh`, inside a loopback Prefect server when its pair tasks run on Dask
    workers and no ``PREFECT_API_URL`` is configured."""
    from contextlib import nullcontext

    from consistentex.flows.runtime import ensure_prefect_server

    cfg = RunConfig.model_validate(config or {})
    dask = cfg.method == "full" and cfg.alternation.align and needs_server(cfg)
    with ensure_prefect_server() if dask else nullcontext():
        return texture_mesh(mesh, out, views=views, texture=texture, config=config, progress=progress)
