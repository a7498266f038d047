"""One declarative stage spec and one runner for every stage of a run.

A :class:`StageSpec` names its store group (``render``, ``iter/{t}/color`` ...), the config
sections its result depends on, the store groups it reads (its upstream), and exactly one compute
function ``compute(ctx, t) -> StageOutput`` that calls one library function. :func:`run_stage`
does what every stage needs alike: open the run, hash (config sections + package version, via
``RunConfig.stage_hash``, plus the spec's ``salt``) and fingerprint the upstream groups' markers,
skip when the store already holds the stage complete for both (and its ``outputs`` files exist),
time it, write its arrays, then (last) its completion marker. A stage killed half-way has no
marker and is redone from scratch.

A spec with a :class:`FanOut` (an axis of items, e.g. the pairs of the pairwise flows, that
complete one by one, possibly in other processes) runs in three steps instead: :func:`fan_prepare`
plans the items and creates their arrays (one item per chunk) plus ``done``, ``seconds`` and
``task_span``; :func:`fan_items` computes some of them and writes each item's chunks, then its
``done`` flag, as soon as it is computed; :func:`fan_finish` checks every flag and writes the
marker. A stage killed half-way keeps its finished items: while the group's ``pending``
attribute matches the stage key, prepare keeps the arrays and hands out only the items not yet
done. :func:`run_stage` runs the three steps in this process; a flow fans the middle step out
over its task runner (:func:`consistentex.flows.sift_pairs.pairs_on_runner`).

Every stage of a run is a spec of the one ordered registry :mod:`consistentex.tasks.specs`; the
compute functions live in :mod:`consistentex.tasks.stages` (before the loop),
:mod:`consistentex.tasks.alternate` (the loop), :mod:`consistentex.tasks.sift_pairs` (the
pairwise flows, the one fan-out stage) and :mod:`consistentex.tasks.finish` (after the loop).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from consistentex.errors import StoreError
from consistentex.hashing import array_hash

from .context import RunContext, thread_limits
from .store import config_hash


@dataclass(frozen=True)
class StageOutput:
    """What a stage computed: arrays for its group (``per_view`` names those chunked one view or
    pair per chunk) and small JSON-able attributes."""

    arrays: dict
    attrs: dict = field(default_factory=dict)
    per_view: tuple = ()


@dataclass(frozen=True)
class FanPlan:
    """What a fan-out stage's planning decided.

    items : (P, ...) int array, one row per item (e.g. a pair ``(i, j)``), stored as the group's
        ``FanOut.key`` array; an item's slot is its row.
    arrays : ``{name: (item shape, dtype)}`` of the per-item arrays (``(P, *item shape)``, one
        item per chunk) that the items fill.
    order : slots in the order to compute them (e.g. the largest first); kept in the group's
        attrs, so a resumed stage hands out its missing items in the same order.
    extra : other arrays of the group, written at once (one chunk each).
    attrs : small JSON-able attributes of the group.
    """

    items: np.ndarray
    arrays: dict
    order: list
    extra: dict = field(default_factory=dict)
    attrs: dict = field(default_factory=dict)


@dataclass(frozen=True)
class FanOut:
    """The fan-out axis of a stage: items that complete one by one.

    key : the group's array of items (``pairs``).
    plan : ``fn(ctx, t) -> FanPlan``.
    compute : ``fn(ctx, t, slots, items) -> iterator of (arrays, line)``: the listed items (slots
        and their rows of ``items``), in that order, one at a time, each as ``{name: value}`` for
        every array of the plan and a short line saying what was done.
    """

    key: str
    plan: Callable[[RunContext, int], FanPlan]
    compute: Callable[[RunContext, int, list, list], Iterator[tuple[dict, str]]]


#: the arrays the runner adds to every fan-out group, one entry per item: its wall and CPU
#: seconds in the process that computed it, its epoch start and end, and whether it is done
FAN_ARRAYS = {"seconds": ((), np.float64), "cpu_seconds": ((), np.float64), "task_span": ((2,), np.float64),
              "done": ((), np.bool_)}

#: Keys of the store's ``timings`` attrs: ``<group>`` wall seconds of a stage, ``<group>_cpu_s``
#: its CPU seconds (``time.process_time`` of the process that computed it; a fan-out stage's:
#: its planning's plus the sum of its items', each measured where it was computed),
#: ``<group>_peak_rss_mb`` the peak RSS of that process when it ended.
CPU_SUFFIX, RSS_SUFFIX = "_cpu_s", "_peak_rss_mb"


@dataclass(frozen=True)
class StageSpec:
    """A stage of the run store.

    name : store group, may contain ``{t}`` (the alternation index) and ``{t1}`` (t + 1).
    sections : config sections (RunConfig field names) the result depends on, or
        ``fn(config) -> tuple`` when that depends on the config (e.g. on the method).
    upstream : ``fn(t) -> list of store groups`` whose completion markers are this stage's inputs
        (a group absent from the store counts as absent, which is part of the fingerprint too).
    compute : ``fn(ctx, t) -> StageOutput`` (None for a fan-out stage).
    fanout : the stage's :class:`FanOut` axis, whose items complete one by one (None: the stage
        is computed and written at once).
    salt : ``fn(ctx, t) -> str`` added to the hash: what else the result depends on (input files).
    outputs : ``fn(ctx) -> list of paths`` the stage writes outside the store; it is redone when
        one of them is missing.
    content : arrays of the group whose values, not the config that made them, are what the
        stages after it depend on: its fingerprint names their hash (and its inputs) instead of
        its config hash, so another config with the same result reruns nothing after it (Stage II
        with every candidate kept, and ``--no-select``).
    """

    name: str
    sections: tuple | Callable
    upstream: Callable[[int], list]
    compute: Callable[[RunContext, int], StageOutput] | None = None
    salt: Callable[[RunContext, int], str] | None = None
    outputs: Callable[[RunContext], list] | None = None
    fanout: FanOut | None = None
    content: tuple = ()

    def __post_init__(self):
        if (self.compute is None) == (self.fanout is None):
            raise ValueError(f"stage spec {self.name!r} needs exactly one of compute and fanout")

    def group(self, t: int) -> str:
        return self.name.format(t=int(t), t1=int(t) + 1)


def registry():
    """The ordered stage registry, :mod:`consistentex.tasks.specs` (imported on first use: it
    imports the stage modules' compute functions, which name their specs through this)."""
    from . import specs

    return specs


def result_groups(ctx: RunContext, start=None) -> set[str]:
    """The store groups that the run's result depends on: the upstream closure of ``start`` (default
    the metrics stage's upstream), the final labels' iteration read from the store. Groups of
    another config left in the store (an earlier run into the same folder, a sweep's donor) are
    not among them."""
    sp = registry()
    cfg = ctx.config
    final = sp.FINAL_LABELS if cfg.method == "full" else sp.BASELINE_LABELS
    where: dict[str, tuple] = {}
    for spec in sp.STAGES:
        if spec in (sp.FINAL_LABELS, sp.BASELINE_LABELS):
            continue
        for t in range(max(1, int(cfg.alternation.iterations))):
            where.setdefault(spec.group(t), (spec, t))
    last = int(ctx.store.attrs(sp.FINAL_LABELS_GROUP).get("iterations_run") or 1) - 1
    where[sp.FINAL_LABELS_GROUP] = (final, max(0, last))
    seen: set[str] = set()
    todo = list(start if start is not None else sp.METRICS.upstream(0))
    while todo:
        g = todo.pop()
        if g in seen or g not in where or not ctx.store.has(g):
            continue
        seen.add(g)
        spec, t = where[g]
        todo.extend(spec.upstream(t))
    return seen


def stage_key(ctx: RunContext, spec: StageSpec, t: int) -> tuple[str, str]:
    """``(config hash, inputs fingerprint)`` of ``spec`` at alternation ``t`` for this run."""
    s = ctx.store
    ups = [s.fingerprint(g) if s.has(g) else f"{g}:absent" for g in spec.upstream(int(t))]
    sections = spec.sections(ctx.config) if callable(spec.sections) else spec.sections
    h = ctx.config.stage_hash(*sections) + (spec.salt(ctx, int(t)) if spec.salt is not None else "")
    return h, config_hash(ups)


def is_done(ctx: RunContext, spec: StageSpec, t: int, key: tuple[str, str] | None = None) -> bool:
    """Whether the store holds ``spec`` at ``t`` complete (``key``: its :func:`stage_key`, when
    the caller has it already) and the files it writes exist."""
    h, inputs = key if key is not None else stage_key(ctx, spec, t)
    if spec.outputs is not None and not all(p.exists() for p in spec.outputs(ctx)):
        return False
    return ctx.store.is_complete(spec.group(t), h, inputs)


def run_stage(store_path: str, spec: StageSpec, t: int = 0) -> str:
    """Run ``spec`` at alternation ``t`` unless the store holds it complete; returns its fingerprint.
    A fan-out stage computes its missing items here, one after another."""
    import resource

    if spec.fanout is not None:
        prep = fan_prepare(store_path, spec, t)
        if not prep["complete"]:
            fan_items(store_path, spec, t, prep["todo"])
        return fan_finish(store_path, spec, t)
    ctx = RunContext.load(store_path)
    s = ctx.store
    group = spec.group(t)
    h, inputs = stage_key(ctx, spec, t)
    if is_done(ctx, spec, t, (h, inputs)):
        return s.fingerprint(group)
    t0, c0 = time.perf_counter(), time.process_time()
    thread_limits()
    out = spec.compute(ctx, int(t))
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    attrs = {**out.attrs, "seconds": round(seconds, 4)}
    content = array_hash({k: out.arrays[k] for k in spec.content}) if spec.content else None
    s.write_stage(group, out.arrays, h, inputs, _jsonable(attrs), per_view=out.per_view, content=content)
    g = s.root.require_group("timings")
    g.attrs.update({group: round(seconds, 4), f"{group}{CPU_SUFFIX}": round(cpu, 4),
                    f"{group}{RSS_SUFFIX}": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)})
    return s.fingerprint(group)


# --- fan-out stages -----------------------------------------------------------------------------

def _items(ctx: RunContext, spec: StageSpec, t: int) -> np.ndarray:
    a = np.asarray(ctx.store.read(spec.group(t), spec.fanout.key))
    return a.astype(np.int64)


def _rows(items: np.ndarray, slots) -> list:
    return [np.asarray(items[k]).tolist() for k in slots]


def _pending(ctx: RunContext, spec: StageSpec, t: int, key: tuple[str, str]) -> bool:
    """Whether the group holds the arrays of a fan-out prepared for ``key`` (its items may be
    half done)."""
    s, group = ctx.store, spec.group(t)
    a = s.attrs(group)
    if a.get("pending") != {"config_hash": key[0], "inputs": key[1]} or not s.has(group, spec.fanout.key):
        return False
    return all(s.has(group, name) for name in list(FAN_ARRAYS) + list(a.get("item_arrays", [])))


def fan_prepare(store_path: str, spec: StageSpec, t: int = 0) -> dict:
    """Plan the items of fan-out ``spec`` at ``t`` and create its group, unless it is complete or
    prepared for the same key already (then only the items not yet done are handed out).

    Returns ``{"stage", "complete", <fanout.key>: all items as lists, "todo": the items not done,
    in the plan's order}``.
    """
    ctx = RunContext.load(store_path)
    s, fan, group = ctx.store, spec.fanout, spec.group(t)
    key = stage_key(ctx, spec, t)
    if is_done(ctx, spec, t, key):
        items = _items(ctx, spec, t)
        return {"stage": group, "complete": True, fan.key: _rows(items, range(len(items))), "todo": []}
    if _pending(ctx, spec, t, key):
        items = _items(ctx, spec, t)
        done = np.asarray(s.read(group, "done"), dtype=bool)
        order = [int(k) for k in s.attrs(group).get("order", range(len(items)))]
        return {"stage": group, "complete": False, fan.key: _rows(items, range(len(items))),
                "todo": _rows(items, [k for k in order if not done[k]])}
    t0, c0 = time.perf_counter(), time.process_time()
    thread_limits()
    plan = fan.plan(ctx, int(t))
    items = np.asarray(plan.items, dtype=np.int64)
    P = len(items)
    order = [int(k) for k in plan.order]
    if sorted(order) != list(range(P)):
        raise StoreError(f"stage {group}: the plan's order {order} is not a permutation of its {P} items")
    s.begin_stage(group)
    s.write_array(group, fan.key, items, chunk_first=max(P, 1))
    for name, (shape, dtype) in {**plan.arrays, **FAN_ARRAYS}.items():
        s.create_array(group, name, (P,) + tuple(shape), dtype, chunk_first=1)
    for name, value in plan.extra.items():
        s.write_array(group, name, value, chunk_first=max(P, 1))
    s.root[group].attrs.update(_jsonable({**plan.attrs, "pending": {"config_hash": key[0], "inputs": key[1]},
                                          "order": order, "item_arrays": sorted(plan.arrays), "n_items": P,
                                          "prepare_seconds": round(time.perf_counter() - t0, 4),
                                          "prepare_cpu_seconds": round(time.process_time() - c0, 4)}))
    return {"stage": group, "complete": False, fan.key: _rows(items, range(P)), "todo": _rows(items, order)}


def fan_items(store_path: str, spec: StageSpec, t: int, items: list) -> list[str]:
    """Compute the listed ``items`` of a prepared fan-out stage (those already done are left
    alone) and write each one's chunks, then its ``done`` flag (last: an item killed before it
    is computed again). Safe from several processes at once: each writes whole chunks of its own
    items only. Each item's ``seconds`` and ``cpu_seconds`` are this process's, from the end of
    the item before (the first: from the call, which opens the store and reads the batch's
    inputs). Returns one line per item."""
    started, cpu0 = time.time(), time.process_time()
    ctx = RunContext.load(store_path)
    s, fan, group = ctx.store, spec.fanout, spec.group(t)
    if not s.has(group, fan.key) or "pending" not in s.attrs(group):
        raise StoreError(f"run store {s.path} has no prepared {group}: run fan_prepare (prepare_pairs_task) for t={t} first")
    listed = _items(ctx, spec, t)
    flat = listed.reshape(len(listed), -1)
    done = np.asarray(s.read(group, "done"), dtype=bool)
    slots = []
    for item in items:
        row = np.asarray(item, dtype=np.int64).reshape(-1)
        hit = np.flatnonzero((flat == row).all(axis=1)) if flat.shape[1] == row.size else np.zeros(0, int)
        if not hit.size:
            raise StoreError(f"{fan.key} item {row.tolist()} is not among the {len(listed)} of {s.path}/{group}; "
                             f"expected one of {flat.tolist()}")
        slots.append(int(hit[0]))
    out = [f"{group}[{p}] {listed[p].tolist()} already done" for p in slots]
    todo = [k for k, p in enumerate(slots) if not done[p]]
    if not todo:
        return out
    thread_limits()
    names = list(s.attrs(group).get("item_arrays", []))
    g = s.root[group]
    work = fan.compute(ctx, int(t), [slots[k] for k in todo], [items[k] for k in todo])
    for k, (arrays, line) in zip(todo, work):
        p = slots[k]
        missing = sorted(set(names) - set(arrays))
        if missing:
            raise StoreError(f"stage {group}: item {listed[p].tolist()} computed no {missing}")
        for name in names:
            g[name][p] = arrays[name]      # whole chunks (one item per chunk)
        now, cpu = time.time(), time.process_time()
        g["seconds"][p] = now - started
        g["cpu_seconds"][p] = cpu - cpu0
        g["task_span"][p] = [started, now]
        g["done"][p] = True                # last
        out[k] = f"{group}[{p}] {line}"
        started, cpu0 = time.time(), time.process_time()
    return out


def fan_finish(store_path: str, spec: StageSpec, t: int = 0) -> str:
    """Check that every item of fan-out ``spec`` at ``t`` is done, then write its marker and its
    wall time (the union of the items' spans plus the planning: a stage resumed later leaves the
    pause out). Returns its fingerprint."""
    ctx = RunContext.load(store_path)
    s, group = ctx.store, spec.group(t)
    key = stage_key(ctx, spec, t)
    if is_done(ctx, spec, t, key):
        return s.fingerprint(group)
    if not _pending(ctx, spec, t, key):
        raise StoreError(f"{s.path}/{group} was prepared for other inputs or config (or not at all); prepare it again")
    done = np.asarray(s.read(group, "done"), dtype=bool)
    if not done.all():
        missing = _rows(_items(ctx, spec, t), np.flatnonzero(~done))
        raise StoreError(f"{s.path}/{group}: {len(missing)} of {len(done)} {spec.fanout.key} are not done yet: {missing}")
    secs = np.asarray(s.read(group, "seconds"), dtype=np.float64)
    cpu = float(s.attrs(group).get("prepare_cpu_seconds", 0.0)) + float(np.sum(s.read(group, "cpu_seconds")))
    span = np.asarray(s.read(group, "task_span"), dtype=np.float64).reshape(-1, 2)
    wall = float(s.attrs(group).get("prepare_seconds", 0.0))
    end = -np.inf
    for a, b in span[np.argsort(span[:, 0], kind="stable")]:
        if b > end:
            wall += b - max(a, end)
            end = b
    s.root[group].attrs.update({"item_seconds_sum": round(float(secs.sum()), 4),
                                "item_seconds_max": round(float(secs.max()) if secs.size else 0.0, 4),
                                "wall_seconds": round(wall, 4), "cpu_seconds": round(cpu, 4)})
    s.mark_complete(group, *key)
    s.root.require_group("timings").attrs.update({group: round(wall, 4), f"{group}{CPU_SUFFIX}": round(cpu, 4)})
    return s.fingerprint(group)


def _jsonable(obj):
    """Attributes as strict JSON values: numpy scalars to Python, NaN/inf to None."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if np.isfinite(v) else None
    return obj
