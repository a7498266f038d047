"""One declarative stage spec and one runner for every stage of a run.

A :class:`StageSpec` names its store group (``render``, ``iter/{t}/color`` ...), the config
sections its result depends on, the store groups it reads (its upstream), and exactly one compute
function ``compute(ctx, t) -> StageOutput`` that calls one library function. :func:`run_stage`
does what every stage needs alike: open the run, hash (config sections + package version, via
``RunConfig.stage_hash``, plus the spec's ``salt``) and fingerprint the upstream groups' markers,
skip when the store already holds the stage complete for both (and its ``outputs`` files exist),
time it, write its arrays, then (last) its completion marker. A stage killed half-way has no
marker and is redone from scratch.

The stages before the loop (``cameras`` .. ``select``, a baseline's ``labels``) and after it
(``bake``, ``metrics``) are specs of :mod:`consistentex.tasks.stages` and
:mod:`consistentex.tasks.finish`, the loop's of :mod:`consistentex.tasks.alternate`. Only the
pairwise flows (:mod:`consistentex.tasks.flows_pairs`) keep their own per-pair protocol, because
their items complete one by one in other processes (a killed fan-out redoes only its missing
pairs).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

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
class StageSpec:
    """A stage of the run store.

    name : store group, may contain ``{t}`` (the alternation index) and ``{t1}`` (t + 1).
    sections : config sections (RunConfig field names) the result depends on, or
        ``fn(config) -> tuple`` when that depends on the config (e.g. on the method).
    upstream : ``fn(t) -> list of store groups`` whose completion markers are this stage's inputs
        (a group absent from the store counts as absent, which is part of the fingerprint too).
    compute : ``fn(ctx, t) -> StageOutput``.
    salt : ``fn(ctx) -> str`` added to the hash: what else the result depends on (input files).
    outputs : ``fn(ctx) -> list of paths`` the stage writes outside the store; it is redone when
        one of them is missing.
    """

    name: str
    sections: tuple | Callable
    upstream: Callable[[int], list]
    compute: Callable[[RunContext, int], StageOutput]
    salt: Callable[[RunContext], str] | None = None
    outputs: Callable[[RunContext], list] | None = None

    def group(self, t: int) -> str:
        return self.name.format(t=int(t), t1=int(t) + 1)


def stage_key(ctx: RunContext, spec: StageSpec, t: int) -> tuple[str, str]:
    """``(config hash, inputs fingerprint)`` of ``spec`` at alternation ``t`` for this run."""
    s = ctx.store
    ups = [s.fingerprint(g) if s.has(g) else f"{g}:absent" for g in spec.upstream(int(t))]
    sections = spec.sections(ctx.config) if callable(spec.sections) else spec.sections
    h = ctx.config.stage_hash(*sections) + (spec.salt(ctx) if spec.salt is not None else "")
    return h, config_hash(ups)


def is_done(ctx: RunContext, spec: StageSpec, t: int, key: tuple[str, str] | None = None) -> bool:
    """Whether the store holds ``spec`` at ``t`` complete (``key``: its :func:`stage_key`, when
    the caller has it already) and the files it writes exist."""
    h, inputs = key if key is not None else stage_key(ctx, spec, t)
    if spec.outputs is not None and not all(p.exists() for p in spec.outputs(ctx)):
        return False
    return ctx.store.is_complete(spec.group(t), h, inputs)


def run_stage(store_path: str, spec: StageSpec, t: int = 0) -> str:
    """Run ``spec`` at alternation ``t`` unless the store holds it complete; returns its fingerprint."""
    import resource

    ctx = RunContext.load(store_path)
    s = ctx.store
    group = spec.group(t)
    h, inputs = stage_key(ctx, spec, t)
    if is_done(ctx, spec, t, (h, inputs)):
        return s.fingerprint(group)
    t0 = time.perf_counter()
    thread_limits()
    out = spec.compute(ctx, int(t))
    seconds = time.perf_counter() - t0
    attrs = {**out.attrs, "seconds": round(seconds, 4)}
    s.write_stage(group, out.arrays, h, inputs, _jsonable(attrs), per_view=out.per_view)
    g = s.root.require_group("timings")
    g.attrs[group] = round(seconds, 4)
    g.attrs[f"{group}_peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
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
