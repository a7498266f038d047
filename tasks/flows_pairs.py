"""Prefect tasks of Stage III b: the pairwise flows f_ij / f_ji, one task per batch of pairs (each pair its own slot).

``iter/<t>/flow/`` (layout in :mod:`consistentex.tasks.store`) is filled one pair at a time:
every array is chunked one pair per chunk, so pair tasks in different processes write disjoint
chunks.

``prepare_pairs_task`` (in the parent process) creates every array, the pair tasks (submitted
largest overlap first, ``runtime.pairs_per_task`` pairs each: a Prefect task on a Dask worker
costs about 0.4 s of orchestration) fill one slot per pair, ``finish_pairs_task`` checks every ``done`` flag and writes the completion marker. A run
killed half-way keeps its finished pairs: when the stage's ``pending`` attribute still matches
the config and inputs, prepare keeps the arrays and only the pairs not yet done run again.

Focus masks (later alternations, written by Stage IV of alternation t-1): when the store holds
``iter/<t>/focus/`` with ``pairs (P', 2)``, ``focus_i (P', H, W) bool`` and ``focus_j``, the
flows of a pair listed there are restricted to those masks; other pairs use the whole overlap.
"""

from __future__ import annotations

import time

import numpy as np
from prefect import task

from consistentex.align.pairs import flow_reduction, pair_flow, pair_overlaps, warped_into
from consistentex.errors import StoreError
from consistentex.fileio import atomic_write, png_bytes
from consistentex.render import subset_gbuffers

from .context import RunContext, as_index, thread_limits
from .stages import TASK_OPTS, load_gbuffers
from .store import config_hash

FLOW_ARRAYS = ("f_ij", "f_ji", "mask_i", "mask_j", "seconds", "task_span", "done")


def flow_stage(t: int) -> str:
    return f"iter/{int(t)}/flow"


def focus_stage(t: int) -> str:
    return f"iter/{int(t)}/focus"


def flow_source(ctx: RunContext, t: int) -> str:
    """The flow group alternation ``t`` aligns with: its own ``iter/<t>/flow`` with
    ``alternation.reflow``, else ``iter/0/flow`` (the focus then restricts it in the warp)."""
    return flow_stage(t if ctx.config.alternation.reflow else 0)


def _stage_hash(ctx: RunContext) -> str:
    return ctx.config.stage_hash("align")


#: Stage III a's group (method 'full'): the colour-adjusted selected views the flows align.
COLOR_STAGE = "iter/0/color"


def source_images(ctx: RunContext, views) -> np.ndarray:
    """(len(views), H, W, 3) uint8: the images of candidate ``views`` that Stage III b and c align:
    the colour-adjusted ones of ``iter/0/color`` when the run has them (method 'full'), else the
    candidates of ``views/``. ``views`` must be selected views in the first case."""
    s = ctx.store
    idx = as_index(views)
    if s.has(COLOR_STAGE, "images"):
        pos = {int(v): k for k, v in enumerate(as_index(s.read(COLOR_STAGE, "views")))}
        missing = [int(v) for v in idx if int(v) not in pos]
        if missing:
            raise StoreError(f"views {missing} are not among the colour-adjusted views of {s.path}/iter/0/color")
        return s.read(COLOR_STAGE, "images", np.array([pos[int(v)] for v in idx], dtype=np.int64))
    return s.read("views", "images", idx)


def _inputs(ctx: RunContext, t: int) -> str:
    s = ctx.store
    parts = [s.fingerprint(k) for k in ("render", "views", "select")]
    if s.has(COLOR_STAGE):
        parts.append(s.fingerprint(COLOR_STAGE))
    if s.has(focus_stage(t)):
        parts.append(s.fingerprint(focus_stage(t)))
    return config_hash(parts)  # short: the fingerprint travels as the flow's return value


def flow_stage_complete(ctx: RunContext, t: int) -> bool:
    """Whether ``iter/<t>/flow`` is complete for the run's current config and inputs."""
    return ctx.store.is_complete(flow_stage(t), _stage_hash(ctx), _inputs(ctx, t))


def _pairs(ctx: RunContext, t: int) -> list[list[int]]:
    return as_index(ctx.store.read(flow_stage(t), "pairs")).reshape(-1, 2).tolist()


def _slot(pairs: np.ndarray, i: int, j: int, where: str) -> int:
    hit = np.flatnonzero((pairs[:, 0] == i) & (pairs[:, 1] == j))
    if not hit.size:
        raise StoreError(f"pair ({i}, {j}) is not among the {len(pairs)} pairs of {where}; expected one of {pairs.tolist()}")
    return int(hit[0])


def create_flow_arrays(s, stage: str, pairs, H: int, W: int) -> None:
    """``pairs`` and the empty per-pair arrays of ``stage`` (one pair per chunk), replacing any."""
    P = len(pairs)
    s.write_array(stage, "pairs", np.asarray(pairs, dtype=np.int64).reshape(P, 2), chunk_first=max(P, 1))
    for name, shape, dtype in (("f_ij", (P, H, W, 2), np.float32), ("f_ji", (P, H, W, 2), np.float32),
                               ("mask_i", (P, H, W), bool), ("mask_j", (P, H, W), bool),
                               ("seconds", (P,), np.float64), ("task_span", (P, 2), np.float64),
                               ("done", (P,), bool)):
        s.create_array(stage, name, shape, dtype, chunk_first=1)


@task(name="prepare-pairs", **TASK_OPTS)
def prepare_pairs_task(store_path: str, t: int = 0) -> dict:
    """List the overlapping pairs of the selected views and create ``iter/<t>/flow/``.

    Returns a small dict: ``{"stage", "complete", "pairs": [[i, j], ...], "todo": [[i, j], ...]}``
    (``todo``: the pairs not yet computed, largest estimated overlap first; empty when the stage
    is complete).
    """
    ctx = RunContext.load(store_path)
    s = ctx.store
    stage = flow_stage(t)
    h, inputs = _stage_hash(ctx), _inputs(ctx, t)
    if s.is_complete(stage, h, inputs):
        return {"stage": stage, "complete": True, "pairs": _pairs(ctx, t), "todo": []}
    pending = s.attrs(stage).get("pending") or {}
    if pending == {"config_hash": h, "inputs": inputs} and all(s.has(stage, k) for k in ("pairs",) + FLOW_ARRAYS):
        pairs = _pairs(ctx, t)
        done = np.asarray(s.read(stage, "done"), dtype=bool)
        todo = [pairs[k] for k in _largest_first(_overlap_px(ctx, t, len(pairs))) if not done[k]]
        return {"stage": stage, "complete": False, "pairs": pairs, "todo": todo}
    t0 = time.perf_counter()
    thread_limits()
    sel = as_index(s.read("select", "indices"))
    gb = load_gbuffers(ctx)
    acfg = ctx.config.align
    pairs, area = pair_overlaps(ctx.mesh, gb, ctx.cameras(), sel, min_fraction=acfg.min_overlap,
                                max_neighbours=acfg.max_neighbours)
    s.begin_stage(stage)
    n, H, W = gb.mask.shape
    create_flow_arrays(s, stage, pairs, H, W)
    s.write_array(stage, "overlap_px", area, chunk_first=max(len(pairs), 1))
    s.root[stage].attrs.update({"pending": {"config_hash": h, "inputs": inputs}, "n_pairs": len(pairs),
                                "selected": sel.tolist(), "min_overlap": acfg.min_overlap, "erode_px": acfg.erode_px,
                                "prepare_seconds": round(time.perf_counter() - t0, 4)})
    return {"stage": stage, "complete": False, "pairs": [list(p) for p in pairs],
            "todo": [[int(pairs[k][0]), int(pairs[k][1])] for k in _largest_first(area)]}


def _overlap_px(ctx: RunContext, t: int, n: int) -> np.ndarray:
    """The stage's per-pair overlap estimates (zeros for a stage prepared before they existed)."""
    s, stage = ctx.store, flow_stage(t)
    return np.asarray(s.read(stage, "overlap_px")) if s.has(stage, "overlap_px") else np.zeros(n)


def _largest_first(area: np.ndarray) -> list[int]:
    """Pair indices, largest estimated overlap first: Dask starts independent tasks in
    submission order, so the small pairs fill the end and the workers finish together
    (longest-processing-time-first scheduling)."""
    return [int(k) for k in np.argsort(-np.asarray(area, dtype=np.float64), kind="stable")]


def _read_views(ctx: RunContext, views) -> tuple:
    """G-buffers, cameras and images of candidate ``views`` only (their chunks of each array)."""
    cams = ctx.cameras()
    return load_gbuffers(ctx, views), [cams[v] for v in as_index(views)], source_images(ctx, views)


def _focus(ctx: RunContext, t: int, i: int, j: int):
    s = ctx.store
    g = focus_stage(t)
    if not s.has(g, "pairs"):
        return None, None
    fp = as_index(s.read(g, "pairs")).reshape(-1, 2)
    hit = np.flatnonzero((fp[:, 0] == i) & (fp[:, 1] == j))
    if not hit.size:
        return None, None
    k = int(hit[0])
    return np.asarray(s.read(g, "focus_i", k), dtype=bool), np.asarray(s.read(g, "focus_j", k), dtype=bool)


@task(name="pair-flow", task_run_name="pair-{i}-{j}", tags=["consistentex-pairs"], **TASK_OPTS)
def pair_flow_task(store_path: str, t: int, i: int, j: int) -> str:
    """f_ij / f_ji of views ``i < j`` -> their slot of ``iter/<t>/flow/``. Returns a short line."""
    return _pair_flows(store_path, t, [(i, j)])[0]


@task(name="pair-flows", task_run_name="pair-batch-from-{pairs[0][0]}-{pairs[0][1]}", tags=["consistentex-pairs"],
      **TASK_OPTS)
def pair_flows_task(store_path: str, t: int, pairs: list) -> list[str]:
    """:func:`pair_flow_task` for a batch of pairs in one task (``runtime.pairs_per_task``): the
    store opened and the views' inputs read once; each pair written, and marked done, as soon as
    it is computed. Returns one line per pair."""
    return _pair_flows(store_path, t, pairs)


def _pair_flows(store_path: str, t: int, pairs) -> list[str]:
    started = time.time()
    ctx = RunContext.load(store_path)
    s = ctx.store
    stage = flow_stage(t)
    if not s.has(stage, "pairs"):
        raise StoreError(f"run store {s.path} has no {stage}/pairs: run prepare_pairs_task(store, {t}) first")
    listed = as_index(s.read(stage, "pairs")).reshape(-1, 2)
    done = np.asarray(s.read(stage, "done"), dtype=bool)
    pairs = [(int(i), int(j)) for i, j in pairs]
    slots = [_slot(listed, i, j, f"{s.path}/{stage}") for i, j in pairs]
    out = [f"{stage}[{p}] ({i},{j}) already done" for (i, j), p in zip(pairs, slots)]
    todo = [k for k, p in enumerate(slots) if not done[p]]
    if not todo:
        return out
    thread_limits()
    views = sorted({v for k in todo for v in pairs[k]})
    at = {v: k for k, v in enumerate(views)}
    gb_all, cams_all, images_all = _read_views(ctx, views)
    acfg = ctx.config.align
    g = s.root[stage]
    for k in todo:
        (i, j), p = pairs[k], slots[k]
        sub = [at[i], at[j]]
        gb = subset_gbuffers(gb_all, sub)
        focus_i, focus_j = _focus(ctx, t, i, j)
        pf = pair_flow(ctx.mesh, gb, [cams_all[at[i]], cams_all[at[j]]], images_all[sub], 0, 1, focus_i=focus_i,
                       focus_j=focus_j, config=acfg.sift_flow, erode_px=acfg.erode_px,
                       reduce=flow_reduction(*gb.mask.shape[1:], acfg.flow_max_side))
        # Whole-chunk writes only (one pair per chunk): safe from several processes at once.
        g["f_ij"][p] = pf.f_ij
        g["f_ji"][p] = pf.f_ji
        g["mask_i"][p] = pf.mask_i
        g["mask_j"][p] = pf.mask_j
        g["seconds"][p] = pf.seconds
        g["task_span"][p] = [started, time.time()]
        g["done"][p] = True  # last: a pair killed before this line is recomputed
        out[k] = f"{stage}[{p}] ({i},{j}) {pf.seconds:.2f}s {int(pf.mask_i.sum())}+{int(pf.mask_j.sum())}px"
        started = time.time()
    return out


def batches(todo: list, size: int) -> list[list]:
    """``todo`` (largest overlap first) in consecutive batches of ``size``: the batches keep the
    largest-first order, so the small ones still fill the end."""
    size = max(1, int(size))
    return [todo[k:k + size] for k in range(0, len(todo), size)]


@task(name="finish-pairs", **TASK_OPTS)
def finish_pairs_task(store_path: str, t: int = 0, results: list[str] | None = None) -> str:
    """Check every pair of ``iter/<t>/flow/`` is done, then write the completion marker."""
    ctx = RunContext.load(store_path)
    s = ctx.store
    stage = flow_stage(t)
    h, inputs = _stage_hash(ctx), _inputs(ctx, t)
    if s.is_complete(stage, h, inputs):
        return s.fingerprint(stage)
    pending = s.attrs(stage).get("pending") or {}
    if pending != {"config_hash": h, "inputs": inputs}:
        raise StoreError(f"{s.path}/{stage} was prepared for other inputs or config; run prepare_pairs_task again")
    done = np.asarray(s.read(stage, "done"), dtype=bool)
    if not done.all():
        missing = np.asarray(s.read(stage, "pairs")).reshape(-1, 2)[~done].tolist()
        raise StoreError(f"{s.path}/{stage}: {len(missing)} of {len(done)} pairs have no flow yet: {missing}")
    secs = np.asarray(s.read(stage, "seconds"), dtype=np.float64)
    span = np.asarray(s.read(stage, "task_span"), dtype=np.float64).reshape(-1, 2)
    # the stage's time is its wall time (the pairs run side by side), not the sum of its pairs':
    # the length of the union of the pairs' spans (a stage resumed later leaves out the pause)
    wall = float(s.attrs(stage).get("prepare_seconds", 0.0))
    end = -np.inf
    for a, b in span[np.argsort(span[:, 0], kind="stable")]:
        if b > end:
            wall += b - max(a, end)
            end = b
    s.root[stage].attrs.update({"pair_seconds_sum": round(float(secs.sum()), 4),
                                "pair_seconds_max": round(float(secs.max()) if secs.size else 0.0, 4),
                                "wall_seconds": round(wall, 4)})
    s.mark_complete(stage, h, inputs)
    s.root.require_group("timings").attrs[stage] = round(wall, 4)
    return s.fingerprint(stage)


@task(name="flows-picture", **TASK_OPTS)
def flows_picture_task(store_path: str, t: int = 0, max_pairs: int = 6) -> str:
    """``<out>/flows_iter<t>.png``: for the ``max_pairs`` pairs of largest overlap, view i, view
    j brought into view i by the geometry, f_ij colour-coded, and view j through geometry and
    f_ij, with the mean colour difference to view i before and after the flow. Returns its path."""
    from consistentex.align.viz import contact_sheet, pair_row

    ctx = RunContext.load(store_path)
    s = ctx.store
    stage = flow_stage(t)
    if not flow_stage_complete(ctx, t):
        raise StoreError(f"{s.path}/{stage} is not complete: run the pairwise flows first")
    pairs = _pairs(ctx, t)
    show = _largest_first(_overlap_px(ctx, t, len(pairs)))[: max(1, int(max_pairs))]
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
