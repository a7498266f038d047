"""The stages of the alternation loop of method 'full' (paper Sec. 3.3-3.4), as stage specs.

Iteration ``t`` works on the k selected views (``select/indices``, candidate indices) and writes
(layout in :mod:`consistentex.tasks.store`):

* ``iter/0/color``   Stage III a, once: colour adjustment of the selected views over their whole
  overlaps (colour is not what the cuts focus; later iterations reuse it);
* ``iter/<t>/flow``  Stage III b: pairwise SIFT flows of the adjusted views
  (:mod:`consistentex.tasks.sift_pairs`, one task per batch of `runtime.pairs_per_task` pairs): at t = 0 over the whole overlaps;
  for t >= 1 only with ``alternation.reflow``, restricted to ``iter/<t>/focus`` (with
  ``alternation.residual``: between the views as ``iter/<t-1>/warp`` warped them). By default the
  warp of t >= 1 reuses ``iter/0/flow`` (the images it aligns do not change between iterations)
  and restricts it to the focus itself;
* ``iter/<t>/warp``  Stage III c: the joint FFD warp of the adjusted views from those flows;
* ``iter/<t>/labels`` Stage IV: per-face labels of the warped views by TRW-S;
* ``iter/<t+1>/focus`` the cuts of those labels, dilated: the next iteration's O_ij.

Every iteration aligns the adjusted views afresh (deformations never compound); only the focus,
and the labels as TRW-S's start, carry over. With ``alternation.residual`` iteration t >= 1
refines t-1's warp instead (:func:`_refine_warp`). With ``alternation.align`` off (the 'no alignment'
ablation) only ``iter/0/labels`` runs, on the raw selected views.
"""

from __future__ import annotations

import numpy as np
from prefect import task

from .blocks import core_threads, view_blocks
from .context import RunContext, as_index
from .sift_pairs import (COLOR_STAGE, flow_source, flow_stage, focus_stage, regions_on, residual_source, source_images,
                         stage_gbuffers, usable_masks)
from .runner import StageOutput, registry, run_stage
from .stages import TASK_OPTS, load_gbuffers

COLOR, WARP, LABELS = COLOR_STAGE, "iter/{t}/warp", "iter/{t}/labels"


def labels_stage(t: int) -> str:
    return LABELS.format(t=int(t))


def warp_stage(t: int) -> str:
    return WARP.format(t=int(t))


def _selected(ctx: RunContext, whole: bool = False):
    """``(sel, gb, cams)`` of the selected views; ``gb`` without the regions Stage III a cut out
    (:func:`stage_gbuffers`) unless ``whole``."""
    sel = as_index(ctx.store.read("select", "indices"))
    cams = ctx.cameras()
    return sel, (load_gbuffers(ctx, sel) if whole else stage_gbuffers(ctx, sel)), [cams[i] for i in sel]


def _to_local(labels: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """Candidate-index labels -> positions in ``sel`` (-1 for -1 or a view not selected)."""
    labels = as_index(labels)
    lut = np.full(max(int(labels.max(initial=-1)), int(sel.max(initial=-1))) + 2, -1, dtype=np.int64)
    lut[sel] = np.arange(len(sel))
    return lut[labels]  # -1 indexes the last entry, which is -1


def _view_masks(ctx: RunContext, sel: np.ndarray) -> np.ndarray:
    return np.asarray(ctx.store.read("views", "masks", sel), dtype=bool)


def _masks(ctx: RunContext, sel: np.ndarray) -> np.ndarray:
    """The selected views' masks as Stages III b-IV use them: without the cut-out regions."""
    masks = _view_masks(ctx, sel)
    usable = usable_masks(ctx, sel)
    return masks if usable is None else masks & usable


# --- Stage III a ------------------------------------------------------------------------------

def compute_color(ctx: RunContext, t: int) -> StageOutput:
    from consistentex.align.color import adjust_colors
    from consistentex.align.pairs import overlapping_pairs

    sel, gb, cams = _selected(ctx, whole=True)
    images = ctx.store.read("views", "images", sel)
    if len(sel) < 2 or not overlapping_pairs(ctx.mesh, gb, cams, None, min_fraction=ctx.config.color.min_overlap):
        # nothing to agree with: the views stay as they are
        L = ctx.config.color.L
        zero = np.zeros((len(sel), 3, L, L))
        return StageOutput({"images": images, "c0": zero, "c1": zero, "views": sel, "usable": _view_masks(ctx, sel)},
                           {"skipped": f"{len(sel)} selected view(s), no overlapping pair: nothing to adjust"},
                           per_view=("images", "c0", "c1", "usable"))
    masks = _view_masks(ctx, sel)
    res = adjust_colors(ctx.mesh, gb, cams, images, masks=masks, config=ctx.config.color)
    usable, attrs = masks, {}
    if regions_on(ctx):
        # the selection of view regions: cut out what the other views contradict, adjust again without it
        from consistentex.render import restrict_gbuffers
        from consistentex.select.regions import inconsistent_regions

        with core_threads() as map_fn:
            reg = inconsistent_regions(ctx.mesh, gb, cams, res.images, masks=masks, config=ctx.config.selection,
                                       map_fn=map_fn)
        usable = reg.usable
        cut = reg.regions.reshape(len(sel), -1).sum(1)
        attrs.update(regions_cut_px=int(cut.sum()), regions_fraction=[round(float(f), 4) for f in reg.fraction()],
                     regions_first_residual_after=res.residual_after)
        if cut.any():  # one solve more of the first fit's reweighting, without the regions
            res = adjust_colors(ctx.mesh, restrict_gbuffers(gb, usable), cams, images, masks=usable,
                                config=ctx.config.color, start=(res.c0, res.c1), rounds=0, weights_at_start=True)
    attrs.update(residual_before=res.residual_before, residual_after=res.residual_after)
    return StageOutput({"images": res.images, "c0": res.c0, "c1": res.c1, "views": sel, "usable": usable}, attrs,
                       per_view=("images", "c0", "c1", "usable"))




# --- Stage III c ------------------------------------------------------------------------------

def stored_flows(ctx: RunContext, t: int, sel: np.ndarray, focus_only: bool = False) -> tuple[dict, dict]:
    """The flows alternation ``t`` aligns with (:func:`flow_source`) and the focus of
    ``iter/<t>/focus``, keyed by pairs of positions in ``sel`` (what :func:`align_views` takes);
    ``focus_only``: no flows read (an empty dict)."""
    from consistentex.align.pairs import PairFlow  # (not at import: a baseline's run needs no alignment code)

    s = ctx.store
    pos = {int(v): k for k, v in enumerate(sel)}
    flows, focus = {}, {}
    g = flow_source(ctx, t)
    pairs = np.zeros((0, 2), np.int64) if focus_only else as_index(s.read(g, "pairs")).reshape(-1, 2)
    # each array read whole, once (one zarr call per pair and array cost 2.4 s of a 512-px warp)
    arrays = {} if focus_only else {k: s.read(g, k) for k in ("f_ij", "f_ji", "mask_i", "mask_j")}
    seconds = None if focus_only else np.asarray(s.read(g, "seconds"), dtype=np.float64).reshape(-1)
    for p, (i, j) in enumerate(pairs):
        a, b = pos[int(i)], pos[int(j)]
        f_ij, f_ji, m_i, m_j = (arrays[k][p] for k in ("f_ij", "f_ji", "mask_i", "mask_j"))
        secs = float(seconds[p])
        # keys are (a, b) with a < b in selection order: swap the two directions when needed
        flows[(a, b) if a < b else (b, a)] = (PairFlow(f_ij, f_ji, m_i, m_j, secs) if a < b
                                              else PairFlow(f_ji, f_ij, m_j, m_i, secs))
    fg = focus_stage(t)
    if s.has(fg, "pairs"):
        fi, fj = (np.asarray(s.read(fg, k), dtype=bool) for k in ("focus_i", "focus_j"))
        for p, (i, j) in enumerate(as_index(s.read(fg, "pairs")).reshape(-1, 2)):
            a, b = pos[int(i)], pos[int(j)]
            focus[(a, b)] = fi[p]
            focus[(b, a)] = fj[p]
    return flows, focus


#: Iteration 0's warp terms, kept in this process for the iterations after it (one run at a
#: time): ``(key, terms)``, the key naming everything they depend on.
_TERMS: dict = {}


def _terms_key(ctx: RunContext, sel: np.ndarray) -> tuple:
    s = ctx.store
    return (str(s.path), s.fingerprint(flow_stage(0)), s.fingerprint(COLOR), ctx.config.stage_hash("warp"),
            tuple(int(v) for v in sel))


def _warp_terms(ctx: RunContext, t: int, sel, gb, cams, flows, focus):
    """The terms of alternation ``t``'s warp. Without ``alternation.reflow`` every iteration
    aligns with iteration 0's flows, so its terms are iteration 0's restricted to its focus
    (:func:`~consistentex.align.warp.restrict_terms`: the same terms, no correspondence
    recomputed); iteration 0's are kept in this process for that. ``flows`` None: read them here
    when needed."""
    from consistentex.align.warp import restrict_terms, warp_terms

    if ctx.config.alternation.flows_each_iteration:
        return None
    key = _terms_key(ctx, sel)
    if _TERMS.get("key") != key:
        _TERMS.clear()
        if flows is None:
            flows, _ = stored_flows(ctx, 0, sel)
        with core_threads(serial=ctx.config.runtime.warp_blocks == "serial") as map_fn:
            base = warp_terms(ctx.mesh, gb, cams, source_images(ctx, sel), masks=_masks(ctx, sel), flows=flows,
                              config=ctx.config.warp, map_fn=map_fn)
        _TERMS.update(key=key, terms=base)
    return _TERMS["terms"] if t == 0 else restrict_terms(_TERMS["terms"], focus)


def forget_warp_terms() -> None:
    """Drop the kept terms (after the last warp of a run)."""
    _TERMS.clear()


def compute_warp(ctx: RunContext, t: int) -> StageOutput:
    from consistentex.align.warp import align_views

    sel, gb, cams = _selected(ctx)
    refine = residual_source(ctx, t)
    if refine is not None:
        return _refine_warp(ctx, t, sel, gb, cams, refine)
    reuse = not ctx.config.alternation.flows_each_iteration and t > 0 and _TERMS.get("key") == _terms_key(ctx, sel)
    if reuse:  # the flows are in the kept terms already; only the focus is read
        flows, focus = {}, stored_flows(ctx, t, sel, focus_only=True)[1]
    else:
        flows, focus = stored_flows(ctx, t, sel)
    if not flows and not reuse:  # no overlapping pair: nothing to align
        images, masks = source_images(ctx, sel), _masks(ctx, sel)
        return StageOutput({"images": images, "masks": masks,
                            "displacement": np.zeros(masks.shape + (2,), np.float32)},
                           {"skipped": "no overlapping pair of selected views", "residual_before": 0.0,
                            "residual_after": 0.0}, per_view=("images", "masks", "displacement"))
    prior = None
    if t > 0 and ctx.config.warp.warm_start and ctx.store.has(warp_stage(t - 1), "controls"):
        prior = np.asarray(ctx.store.read(warp_stage(t - 1), "controls"))
    terms = _warp_terms(ctx, t, sel, gb, cams, flows or None, focus)
    if terms is not None:  # the flows are in the terms now: free their full-size fields before the solve
        flows = {}
    with view_blocks(ctx.config.runtime) as map_fn:
        res = align_views(ctx.mesh, gb, cams, source_images(ctx, sel), masks=_masks(ctx, sel), flows=flows or None,
                          focus=focus or None, config=ctx.config.warp, prior=prior, map_fn=map_fn, terms=terms)
    attrs = {"residual_before": res.residual_before, "residual_after": res.residual_after,
             "blocks_on": "serial" if map_fn is map else ctx.config.runtime.warp_blocks,
             "terms_kept_from_t0": reuse}
    for k in ("objective", "iterations", "seconds"):
        if hasattr(res, k):
            attrs[k] = getattr(res, k)
    attrs["warm_start"] = prior is not None
    return StageOutput({"images": res.images, "masks": res.masks, "displacement": res.displacement,
                        "controls": res.controls}, attrs, per_view=("images", "masks", "displacement"))


def _refine_warp(ctx: RunContext, t: int, sel, gb, cams, previous: str) -> StageOutput:
    """Iteration ``t`` of ``alternation.residual``: the joint warp solved on the views as
    iteration t-1 warped them (``previous``), from the flows between them on the focus (what
    misalignment is left at the cuts), gives a correction ``c``; the displacement of t is
    t-1's composed with it, ``D_t(p) = c(p) + D_{t-1}(p + c(p))``, and the adjusted views are
    resampled once through it. ``residual_before`` / ``after`` are the correction's: the
    misalignment on the focus before and after this iteration."""
    from consistentex.align.warp import align_views, compose_displacement, warp_by_displacement

    s = ctx.store
    flows, focus = stored_flows(ctx, t, sel)
    prev_images = np.asarray(s.read(previous, "images"))
    prev_masks = np.asarray(s.read(previous, "masks"), dtype=bool)
    prev_disp = np.asarray(s.read(previous, "displacement"), dtype=np.float32)
    if not flows:
        res = None
        disp = prev_disp
    else:
        with view_blocks(ctx.config.runtime) as map_fn:
            res = align_views(ctx.mesh, gb, cams, prev_images, masks=prev_masks, flows=flows, focus=focus or None,
                              config=ctx.config.warp, map_fn=map_fn)
        disp = compose_displacement(res.displacement, prev_disp)
    images, masks = warp_by_displacement(source_images(ctx, sel), _masks(ctx, sel), disp)
    attrs = {"refines": previous, "terms_kept_from_t0": False, "warm_start": False,
             "residual_before": res.residual_before if res else 0.0,
             "residual_after": res.residual_after if res else 0.0}
    if res is not None:
        for k in ("objective", "iterations", "seconds"):
            attrs[k] = getattr(res, k)
        controls = res.controls
    else:
        attrs["skipped"] = "no overlapping pair of selected views"
        controls = np.asarray(s.read(previous, "controls"))
    return StageOutput({"images": images, "masks": masks, "displacement": disp, "controls": controls}, attrs,
                       per_view=("images", "masks", "displacement"))


# --- Stage IV ---------------------------------------------------------------------------------

def stitch_images(ctx: RunContext, t: int, sel: np.ndarray) -> np.ndarray:
    """The k images Stage IV of iteration ``t`` labels (and the bake uses)."""
    if ctx.config.alternation.align:
        return np.asarray(ctx.store.read(warp_stage(t), "images"))
    return ctx.store.read("views", "images", sel)


def labels_upstream(t: int) -> list:
    return ["render", "views", "select", COLOR, warp_stage(t)] + ([labels_stage(t - 1)] if t > 0 else [])


def compute_labels(ctx: RunContext, t: int) -> StageOutput:
    from consistentex.stitch.labels import stitch_labels

    sel, gb, cams = _selected(ctx)
    s = ctx.store
    prev = None
    if t > 0:
        prev = _to_local(s.read(labels_stage(t - 1), "labels"), sel)
    res = stitch_labels(ctx.mesh, gb, cams, stitch_images(ctx, t, sel), ctx.config.stitch, init=prev)
    local = np.asarray(res.labels, dtype=np.int64)
    labels = np.where(local >= 0, sel[np.clip(local, 0, None)], -1)
    attrs = {"energy": res.energy, "lower_bound": res.lower_bound, "energies": res.energies,
             "lower_bounds": res.lower_bounds, "trws_iterations": res.iterations, "converged": res.converged,
             "solve_seconds": res.seconds}
    if prev is not None:
        lab = local >= 0
        attrs["changed_fraction"] = float((local[lab] != prev[lab]).mean()) if lab.any() else 0.0
    return StageOutput({"labels": labels}, attrs)




def compute_focus(ctx: RunContext, t: int) -> StageOutput:
    from consistentex.stitch.labels import focus_masks

    sel, gb, _ = _selected(ctx)
    pairs = as_index(ctx.store.read(flow_stage(0), "pairs")).reshape(-1, 2)  # every iteration's pairs
    local = _to_local(ctx.store.read(labels_stage(t), "labels"), sel)
    lp = _to_local(pairs.ravel(), sel).reshape(-1, 2)
    fi, fj = focus_masks(gb, ctx.mesh.faces, local, lp, ctx.config.stitch.cut_dilation_px)
    return StageOutput({"pairs": pairs, "focus_i": fi, "focus_j": fj},
                       {"focus_px": [int(a.sum() + b.sum()) for a, b in zip(fi, fj)]}, per_view=("focus_i", "focus_j"))




# --- Prefect tasks ----------------------------------------------------------------------------

@task(name="color-adjust", task_run_name="color", **TASK_OPTS)
def color_task(store_path: str) -> str:
    """Stage III a -> ``iter/0/color``."""
    return run_stage(store_path, registry().COLOR, 0)


@task(name="joint-warp", task_run_name="warp-{t}", **TASK_OPTS)
def warp_task(store_path: str, t: int) -> str:
    """Stage III c -> ``iter/<t>/warp``."""
    return run_stage(store_path, registry().WARP, t)


@task(name="stitch-labels", task_run_name="labels-{t}", **TASK_OPTS)
def stitch_task(store_path: str, t: int) -> str:
    """Stage IV -> ``iter/<t>/labels``."""
    return run_stage(store_path, registry().LABELS, t)


@task(name="focus", task_run_name="focus-{t}", **TASK_OPTS)
def focus_task(store_path: str, t: int) -> str:
    """The cuts of ``iter/<t>/labels`` dilated -> ``iter/<t+1>/focus``."""
    return run_stage(store_path, registry().FOCUS, t)


# --- after the loop ---------------------------------------------------------------------------

def bake_images(ctx: RunContext) -> np.ndarray:
    """(n, H, W, 3) uint8: the candidates, with the selected views replaced by the images the
    final labels were chosen on (the adjusted, warped views of method 'full')."""
    images = ctx.store.read("views", "images")
    src = ctx.store.attrs("labels").get("images_from")
    if src and src != "views":
        sel = as_index(ctx.store.read("select", "indices"))
        images[sel] = np.asarray(ctx.store.read(src, "images"))
    return images


def bake_sources(ctx: RunContext):
    """What the bake samples: ``(views, warp_fn, leveling_views)``. With ``bake.through_warp``
    and labels chosen on warped views, the selected views are their colour-adjusted images,
    sampled through the final warp's displacement fields (one resampling; ``warp_fn`` maps
    candidate indices), and the seam leveling (when on) sees the warped images; otherwise
    ``(bake_images(ctx), None, None)``."""
    from consistentex.bake.bake import displacement_warp

    warped = bake_images(ctx)
    src = ctx.store.attrs("labels").get("images_from")
    if not (ctx.config.bake.through_warp and src and src != "views" and ctx.store.has(src, "displacement")):
        return warped, None, None
    sel = as_index(ctx.store.read("select", "indices"))
    leveling_views = warped.copy() if ctx.config.bake.seam_leveling else None  # only the leveling needs them
    views = warped
    views[sel] = source_images(ctx, sel)
    disp = ctx.store.read(src, "displacement")
    return views, displacement_warp({int(v): disp[k] for k, v in enumerate(sel)}), leveling_views


def compute_final_labels(ctx: RunContext, t: int) -> StageOutput:
    """The labels of the last alternation ``t`` -> ``labels/``, with the per-iteration record
    and where the images they label are."""
    forget_warp_terms()  # the loop is over
    s = ctx.store
    per_iter = []
    for k in range(t + 1):
        a = s.attrs(labels_stage(k))
        row = {"iteration": k, "energy": a.get("energy"), "lower_bound": a.get("lower_bound"),
               "trws_iterations": a.get("trws_iterations"), "changed_fraction": a.get("changed_fraction")}
        if ctx.config.alternation.align:
            w = s.attrs(warp_stage(k))
            row.update(alignment_residual_before=w.get("residual_before"), alignment_residual_after=w.get("residual_after"))
        per_iter.append(row)
    c = s.attrs(COLOR)
    attrs = {"method": "full", "iterations_run": t + 1, "alternation": per_iter,
             "images_from": warp_stage(t) if ctx.config.alternation.align else "views",
             "color_residual_before": c.get("residual_before"), "color_residual_after": c.get("residual_after")}
    return StageOutput({"labels": s.read(labels_stage(t), "labels")}, attrs)


@task(name="final-labels", task_run_name="final-labels-{t}", **TASK_OPTS)
def final_labels_task(store_path: str, t: int) -> str:
    """The labels of the last alternation ``t`` -> ``labels/`` (with where their images are)."""
    return run_stage(store_path, registry().FINAL_LABELS, t)

