"""Stage III b, the pairwise SIFT flows f_ij / f_ji (optical flows; "flow" alone is a Prefect flow): the run's one fan-out stage (each pair an item).

``iter/<t>/flow/`` (layout in :mod:`consistentex.tasks.store`) is the stage spec :data:`consistentex.tasks.registry().FLOWS`
with a pairs :class:`~consistentex.tasks.runner.FanOut`: the runner plans the pairs and creates
every array (one pair per chunk, so pair tasks in different processes write disjoint chunks),
the pair tasks fill one slot per pair and set its ``done`` flag, and the marker comes last
(:func:`~consistentex.tasks.runner.fan_prepare`, :func:`~consistentex.tasks.runner.fan_items`,
:func:`~consistentex.tasks.runner.fan_finish`). A run killed half-way keeps its finished pairs.

The Prefect tasks here wrap those three steps: ``prepare_pairs_task`` (in the parent process),
``pair_flows_task`` for a batch of ``runtime.pairs_per_task`` pairs (a Prefect task on a Dask
worker costs about 0.4 s of orchestration; submitted largest overlap first) and
``finish_pairs_task``; ``run_stage(store, registry().FLOWS, t)`` runs all three in one process.

Focus masks (later alternations, written by Stage IV of alternation t-1): when the store holds
``iter/<t>/focus/`` with ``pairs (P', 2)``, ``focus_i (P', H, W) bool`` and ``focus_j``, the
flows of a pair listed there are restricted to those masks; other pairs use the whole overlap.
"""

from __future__ import annotations

import numpy as np
from prefect import task

from consistentex.errors import StoreError
from consistentex.fileio import atomic_write, png_bytes
from consistentex.render import subset_gbuffers

from .context import RunContext, as_index
from .runner import FanPlan, fan_finish, fan_items, fan_prepare, is_done, registry
from .stages import TASK_OPTS, load_gbuffers

#: the per-pair arrays the flows fill (the runner adds ``seconds``, ``task_span`` and ``done``)
FLOW_ARRAYS = ("f_ij", "f_ji", "mask_i", "mask_j")


def flow_stage(t: int) -> str:
    return f"iter/{int(t)}/flow"


def focus_stage(t: int) -> str:
    return f"iter/{int(t)}/focus"


def flow_source(ctx: RunContext, t: int) -> str:
    """The flow group alternation ``t`` aligns with: its own ``iter/<t>/flow`` with
    ``alternation.reflow`` or ``alternation.residual``, else ``iter/0/flow`` (the focus then
    restricts it in the warp)."""
    return flow_stage(t if ctx.config.alternation.flows_each_iteration else 0)


def residual_salt(ctx: RunContext, t: int = 0) -> str:
    """Stage III b and c's hash salt at t >= 1: with ``alternation.residual`` the flows are of the
    warped views and the warp refines the last one (the flag is in no section these stages hash;
    iteration 0 is the same either way, so a run with it reuses one without)."""
    return ":residual" if t > 0 and ctx.config.alternation.residual else ""


def residual_source(ctx: RunContext, t: int) -> str | None:
    """The warp group whose images alternation ``t`` computes its flows on and refines
    (``alternation.residual``, t >= 1), else None (the colour-adjusted views)."""
    if t > 0 and ctx.config.alternation.residual and ctx.config.alternation.align:
        return f"iter/{int(t) - 1}/warp"
    return None


#: Stage III a's group (method 'full'): the colour-adjusted selected views the flows align.
COLOR_STAGE = "iter/0/color"


def colour_adjusted(ctx: RunContext) -> bool:
    """Whether the run has Stage III a's colour-adjusted views (what :func:`source_images` then
    returns for the selected views)."""
    return ctx.store.has(COLOR_STAGE, "images")


def colour_rows(ctx: RunContext) -> dict:
    """``{candidate index: row}`` of the views Stage III a adjusted (the rows of its arrays)."""
    return {int(v): k for k, v in enumerate(as_index(ctx.store.read(COLOR_STAGE, "views")))}


def source_images(ctx: RunContext, views, group: str | None = None) -> np.ndarray:
    """(len(views), H, W, 3) uint8: the images of candidate ``views`` that Stage III b and c align:
    the colour-adjusted ones of ``iter/0/color`` when the run has them (method 'full'), else the
    candidates of ``views/``. ``views`` must be selected views in the first case. ``group``: a
    warp group instead (its rows in the same order, :func:`residual_source`)."""
    s = ctx.store
    idx = as_index(views)
    if colour_adjusted(ctx):
        pos = colour_rows(ctx)
        missing = [int(v) for v in idx if int(v) not in pos]
        if missing:
            raise StoreError(f"views {missing} are not among the colour-adjusted views of {s.path}/iter/0/color")
        return s.read(group or COLOR_STAGE, "images", np.array([pos[int(v)] for v in idx], dtype=np.int64))
    return s.read("views", "images", idx)


def plan_flows(ctx: RunContext, t: int) -> FanPlan:
    """The overlapping pairs of the selected views (each view with its ``align.max_neighbours``
    largest overlaps), largest estimated overlap first."""
    from consistentex.align.pairs import pair_overlaps  # (here: a baseline's run imports this module too)

    s = ctx.store
    sel = as_index(s.read("select", "indices"))
    gb = stage_gbuffers(ctx)
    acfg = ctx.config.align
    pairs, area = pair_overlaps(ctx.mesh, gb, ctx.cameras(), sel, min_fraction=acfg.min_overlap,
                                max_neighbours=acfg.max_neighbours)
    n, H, W = gb.mask.shape
    P = len(pairs)
    arrays = {"f_ij": ((H, W, 2), np.float32), "f_ji": ((H, W, 2), np.float32),
              "mask_i": ((H, W), np.bool_), "mask_j": ((H, W), np.bool_)}
    return FanPlan(items=np.asarray(pairs, dtype=np.int64).reshape(P, 2), arrays=arrays, order=_largest_first(area),
                   extra={"overlap_px": np.asarray(area, dtype=np.float64).reshape(P)},
                   attrs={"n_pairs": P, "selected": sel.tolist(), "min_overlap": acfg.min_overlap,
                          "erode_px": acfg.erode_px})


def _largest_first(area: np.ndarray) -> list[int]:
    """Pair indices, largest estimated overlap first: Dask starts independent tasks in
    submission order, so the small pairs fill the end and the workers finish together
    (longest-processing-time-first scheduling)."""
    return [int(k) for k in np.argsort(-np.asarray(area, dtype=np.float64), kind="stable")]


def _focus_masks(ctx: RunContext, t: int) -> dict:
    """``{(i, j): slot}`` of the focus group of alternation ``t`` (empty when it has none)."""
    s, g = ctx.store, focus_stage(t)
    if not s.has(g, "pairs"):
        return {}
    fp = as_index(s.read(g, "pairs")).reshape(-1, 2)
    return {(int(i), int(j)): k for k, (i, j) in enumerate(fp.tolist())}


def compute_flows(ctx: RunContext, t: int, slots: list, pairs: list):
    """The flows of ``pairs``, one pair at a time; the views' G-buffers, cameras and images are
    read once for the batch."""
    from consistentex.align.pairs import flow_reduction, pair_flow

    s = ctx.store
    views = sorted({int(v) for p in pairs for v in p})
    at = {v: k for k, v in enumerate(views)}
    cams = ctx.cameras()
    # with alternation.residual (t >= 1): the views as iteration t-1 warped them
    gb_all, cams_all = stage_gbuffers(ctx, views), [cams[v] for v in views]
    images_all = source_images(ctx, views, residual_source(ctx, t))
    acfg = ctx.config.align
    sf_config = acfg.flow_config(adjusted=colour_adjusted(ctx))
    focus = _focus_masks(ctx, t)
    for i, j in ((int(a), int(b)) for a, b in pairs):
        sub = [at[i], at[j]]
        k = focus.get((i, j))
        fi = fj = None
        if k is not None:
            fi = np.asarray(s.read(focus_stage(t), "focus_i", k), dtype=bool)
            fj = np.asarray(s.read(focus_stage(t), "focus_j", k), dtype=bool)
        pf = pair_flow(ctx.mesh, subset_gbuffers(gb_all, sub), [cams_all[at[i]], cams_all[at[j]]], images_all[sub], 0, 1,
                       focus_i=fi, focus_j=fj, config=sf_config, erode_px=acfg.erode_px,
                       reduce=flow_reduction(*gb_all.mask.shape[1:], acfg.flow_max_side))
        yield ({"f_ij": pf.f_ij, "f_ji": pf.f_ji, "mask_i": pf.mask_i, "mask_j": pf.mask_j},
               f"({i},{j}) {pf.seconds:.2f}s {int(pf.mask_i.sum())}+{int(pf.mask_j.sum())}px")


def regions_on(ctx: RunContext) -> bool:
    """Whether Stage III a cuts the views' inconsistent regions out (``selection.regions``, with
    the selection and the alignment on: :mod:`consistentex.select.regions`)."""
    cfg = ctx.config
    return bool(cfg.select and cfg.selection.regions and cfg.alternation.align and cfg.method == "full")


def regions_salt(ctx: RunContext, t: int = 0) -> str:
    """Stage III a's hash salt: the region test's parameters when it runs (they live in the
    ``selection`` section, which Stage III a does not hash whole), else nothing (a store made
    before the region test keeps its colours)."""
    if not regions_on(ctx):
        return ""
    sel = ctx.config.selection
    return ":regions" + "".join(f"|{k}={getattr(sel, k)}" for k in sorted(type(sel).model_fields) if k.startswith("region_"))


def usable_masks(ctx: RunContext, views) -> np.ndarray | None:
    """(len(views), H, W) bool: where Stages III b-IV may use candidate ``views`` (their object
    pixels minus the regions Stage III a cut out; a view it did not adjust keeps all), or None
    when no region was cut."""
    s = ctx.store
    idx = as_index(views)
    if not regions_on(ctx) or not s.has(COLOR_STAGE, "usable") or not s.attrs(COLOR_STAGE).get("regions_cut_px"):
        return None
    pos = colour_rows(ctx)
    out = np.ones((len(idx),) + tuple(s.read("render", "mask", idx[:1]).shape[1:]), dtype=bool)
    mine = [k for k, v in enumerate(idx) if int(v) in pos]
    if mine:
        out[mine] = np.asarray(s.read(COLOR_STAGE, "usable", np.array([pos[int(idx[k])] for k in mine], np.int64)),
                               dtype=bool)
    return out


def stage_gbuffers(ctx: RunContext, views=None):
    """The G-buffers of candidate ``views`` (None: all) as Stages III b-IV and the bake of
    method 'full' see them: without the regions Stage III a cut out
    (:func:`consistentex.render.restrict_gbuffers`)."""
    from consistentex.render import restrict_gbuffers

    gb = load_gbuffers(ctx, views)
    usable = usable_masks(ctx, np.arange(gb.n_views) if views is None else views)
    return gb if usable is None else restrict_gbuffers(gb, usable)


def flow_stage_complete(ctx: RunContext, t: int) -> bool:
    """Whether ``iter/<t>/flow`` is complete for the run's current config and inputs."""
    return is_done(ctx, registry().FLOWS, t)


def _pairs(ctx: RunContext, t: int) -> list[list[int]]:
    return as_index(ctx.store.read(flow_stage(t), "pairs")).reshape(-1, 2).tolist()


def _overlap_px(ctx: RunContext, t: int) -> np.ndarray:
    """The stage's per-pair overlap estimates."""
    return np.asarray(ctx.store.read(flow_stage(t), "overlap_px"))


@task(name="prepare-pairs", **TASK_OPTS)
def prepare_pairs_task(store_path: str, t: int = 0) -> dict:
    """List the overlapping pairs of the selected views and create ``iter/<t>/flow/``
    (:func:`~consistentex.tasks.runner.fan_prepare` of :data:`consistentex.tasks.registry().FLOWS`).

    Returns a small dict: ``{"stage", "complete", "pairs": [[i, j], ...], "todo": [[i, j], ...]}``
    (``todo``: the pairs not yet computed, largest estimated overlap first; empty when the stage
    is complete).
    """
    return fan_prepare(store_path, registry().FLOWS, t)


@task(name="pair-flow", task_run_name="pair-{i}-{j}", tags=["consistentex-pairs"], **TASK_OPTS)
def pair_flow_task(store_path: str, t: int, i: int, j: int) -> str:
    """f_ij / f_ji of views ``i < j`` -> their slot of ``iter/<t>/flow/``. Returns a short line."""
    return fan_items(store_path, registry().FLOWS, t, [[i, j]])[0]


@task(name="pair-flows", task_run_name="pair-batch-from-{pairs[0][0]}-{pairs[0][1]}", tags=["consistentex-pairs"],
      **TASK_OPTS)
def pair_flows_task(store_path: str, t: int, pairs: list) -> list[str]:
    """:func:`pair_flow_task` for a batch of pairs in one task (``runtime.pairs_per_task``): the
    store opened and the views' inputs read once; each pair written, and marked done, as soon as
    it is computed. Returns one line per pair."""
    return fan_items(store_path, registry().FLOWS, t, pairs)


def batches(todo: list, size: int) -> list[list]:
    """``todo`` (largest overlap first) in consecutive batches of ``size``: the batches keep the
    largest-first order, so the small ones still fill the end."""
    size = max(1, int(size))
    return [todo[k:k + size] for k in range(0, len(todo), size)]


@task(name="finish-pairs", **TASK_OPTS)
def finish_pairs_task(store_path: str, t: int = 0, results: list[str] | None = None) -> str:
    """Check every pair of ``iter/<t>/flow/`` is done, then write the completion marker."""
    return fan_finish(store_path, registry().FLOWS, t)


@task(name="flows-picture", **TASK_OPTS)
def flows_picture_task(store_path: str, t: int = 0, max_pairs: int = 6) -> str:
    """``<out>/flows_iter<t>.png``: for the ``max_pairs`` pairs of largest overlap, view i, view
    j brought into view i by the geometry, f_ij colour-coded, and view j through geometry and
    f_ij, with the mean colour difference to view i before and after the flow. Returns its path."""
    from consistentex.align.pairs import warped_into
    from consistentex.align.viz import contact_sheet, pair_row

    ctx = RunContext.load(store_path)
    s = ctx.store
    stage = flow_stage(t)
    if not flow_stage_complete(ctx, t):
        raise StoreError(f"{s.path}/{stage} is not complete: run the pairwise flows first")
    pairs = _pairs(ctx, t)
    show = _largest_first(_overlap_px(ctx, t))[: max(1, int(max_pairs))]
    views = sorted({v for k in show for v in pairs[k]})
    gb = load_gbuffers(ctx, views)
    cams = [ctx.cameras()[v] for v in views]
    images = source_images(ctx, views)
    rows, errors = [], {}
    for k in show:
        i, j = pairs[k]
        a, b = views.index(i), views.index(j)
        warped = warped_into(ctx.mesh, gb, cams, images, a, b)
        row, err = pair_row(images[a], warped, np.asarray(s.read(stage, "f_ij", k)),
                            np.asarray(s.read(stage, "mask_i", k), dtype=bool), f"pair ({i}, {j})")
        rows.append(row)
        errors[f"{i},{j}"] = [round(e, 3) for e in err]
    path = ctx.out_dir / f"flows_iter{int(t)}.png"
    atomic_write(path, png_bytes(contact_sheet(rows)))
    # mean |view i - view j| in O_ij, uint8 levels: through the geometry, then also the flow
    s.root[stage].attrs["picture_error_before_after"] = errors
    return str(path)

