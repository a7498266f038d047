"""The stage runner's fan-out protocol on a toy stage (no GL, no Prefect): items complete one by
one, a killed fan-out redoes only its missing items, a changed config replans them."""

from __future__ import annotations

import numpy as np
import pytest

from consistentex.config import RunConfig
from consistentex.errors import StoreError
from consistentex.mesh import load_mesh
from consistentex.tasks.context import RunContext
from consistentex.tasks.runner import (FanOut, FanPlan, StageOutput, StageSpec, fan_finish, fan_items, fan_prepare,
                                       is_done, run_stage)

COMPUTED: list[int] = []   # the items the toy compute was asked for, in order
FAIL_AT: list[int] = []    # an item whose compute raises (a killed task)


def _plan(ctx, t):
    n = 5 + int(ctx.config.align.max_neighbours)          # the plan depends on a config field
    return FanPlan(items=np.arange(n, dtype=np.int64).reshape(n, 1) * 10, arrays={"sq": ((3,), np.float64)},
                   order=list(range(n))[::-1], extra={"weight": np.arange(n, dtype=np.float64)}, attrs={"toy": True})


def _busy(seconds: float) -> None:
    """Spend about ``seconds`` of this thread's CPU time."""
    import time

    t0 = time.thread_time()
    while time.thread_time() - t0 < seconds:
        sum(range(1000))


def _compute(ctx, t, slots, items):
    for slot, (item,) in zip(slots, items):
        if item in FAIL_AT:
            raise RuntimeError(f"killed at {item}")
        COMPUTED.append(int(item))
        _busy(0.002 * (1 + item / 10))
        yield {"sq": np.full(3, float(item) ** 2 + t)}, f"item {item}"


TOY = StageSpec(name="iter/{t}/toy", sections=("align",), upstream=lambda t: ["select"],
                fanout=FanOut(key="items", plan=_plan, compute=_compute))


@pytest.fixture()
def store(tmp_path):
    obj = tmp_path / "tri.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    cfg = RunConfig.model_validate({"align": {"max_neighbours": 1}})
    ctx = RunContext.create(tmp_path / "run.zarr", load_mesh(obj, missing_texture="warn"), str(obj), cfg, tmp_path)
    COMPUTED.clear()
    FAIL_AT.clear()
    return str(ctx.store.path)


def _sq(store, t):
    s = RunContext.load(store).store
    return np.asarray(s.read(f"iter/{t}/toy", "sq"))


def test_run_stage_computes_every_item_in_plan_order_then_skips(store):
    fp = run_stage(store, TOY, 0)
    ctx = RunContext.load(store)
    s = ctx.store
    assert COMPUTED == [50, 40, 30, 20, 10, 0]          # the plan's order
    np.testing.assert_array_equal(_sq(store, 0), np.repeat((np.arange(6.0) * 10) ** 2, 3).reshape(6, 3))
    assert s.read("iter/0/toy", "done").all() and s.root["iter/0/toy/sq"].chunks == (1, 3)
    a = s.attrs("iter/0/toy")
    assert a["marker"]["complete"] and a["toy"] is True and a["order"] == [5, 4, 3, 2, 1, 0]
    assert set(a["marker"]["arrays"]) == {"items", "sq", "weight", "seconds", "cpu_seconds", "task_span", "done"}
    assert s.root["timings"].attrs["iter/0/toy"] == pytest.approx(a["wall_seconds"]) and a["wall_seconds"] > 0
    assert is_done(ctx, TOY, 0) and fp == s.fingerprint("iter/0/toy")
    assert run_stage(store, TOY, 0) == fp and len(COMPUTED) == 6   # complete: nothing recomputed
    prep = fan_prepare(store, TOY, 0)
    assert prep["complete"] is True and prep["todo"] == [] and prep["items"] == [[k * 10] for k in range(6)]


def test_a_killed_fan_out_redoes_only_its_missing_items(store):
    ref = None
    prep = fan_prepare(store, TOY, 1)
    assert prep["todo"] == [[50], [40], [30], [20], [10], [0]]
    FAIL_AT.append(20)
    with pytest.raises(RuntimeError, match="killed at 20"):
        fan_items(store, TOY, 1, prep["todo"])      # 50, 40, 30 written and done; then the kill
    assert COMPUTED == [50, 40, 30]
    with pytest.raises(StoreError, match="3 of 6 items are not done yet"):
        fan_finish(store, TOY, 1)
    FAIL_AT.clear()
    again = fan_prepare(store, TOY, 1)
    assert again["complete"] is False and again["todo"] == [[20], [10], [0]]
    lines = fan_items(store, TOY, 1, [[40], [20]])     # a finished item and a missing one
    assert "already done" in lines[0] and lines[1].endswith("item 20") and COMPUTED[-1] == 20
    fan_items(store, TOY, 1, [[10], [0]])
    fan_finish(store, TOY, 1)
    assert COMPUTED == [50, 40, 30, 20, 10, 0]        # each item computed once
    ref = np.repeat((np.arange(6.0) * 10) ** 2 + 1, 3).reshape(6, 3)
    np.testing.assert_array_equal(_sq(store, 1), ref)
    with pytest.raises(StoreError, match="not among"):
        fan_items(store, TOY, 1, [[7]])


def test_a_changed_config_section_replans_and_recomputes(store):
    run_stage(store, TOY, 0)
    ctx = RunContext.load(store)
    cfg = ctx.config.model_dump(mode="json")
    cfg["align"]["max_neighbours"] = 2
    ctx.store.root.attrs["config"] = cfg
    assert not is_done(RunContext.load(store), TOY, 0)
    COMPUTED.clear()
    prep = fan_prepare(store, TOY, 0)
    assert len(prep["todo"]) == 7                        # a fresh plan, none of the old items kept
    run_stage(store, TOY, 0)
    assert sorted(COMPUTED) == [k * 10 for k in range(7)]
    cfg["runtime"]["pairs_per_task"] = 9                 # runtime fields are part of no hash
    ctx.store.root.attrs["config"] = cfg
    assert is_done(RunContext.load(store), TOY, 0)


def test_finish_and_items_refuse_an_unprepared_stage(store):
    with pytest.raises(StoreError, match="no prepared iter/3/toy"):
        fan_items(store, TOY, 3, [[0]])
    with pytest.raises(StoreError, match="prepared for other inputs"):
        fan_finish(store, TOY, 3)


def test_a_spec_needs_exactly_one_of_compute_and_fanout():
    with pytest.raises(ValueError, match="exactly one"):
        StageSpec(name="x", sections=(), upstream=lambda t: [])
    with pytest.raises(ValueError, match="exactly one"):
        StageSpec(name="x", sections=(), upstream=lambda t: [], compute=lambda c, t: None, fanout=TOY.fanout)


def test_cpu_seconds_of_a_stage_and_of_a_fan_out_are_recorded(store):
    """A stage's CPU seconds beside its wall seconds (timings/<group>_cpu_s); a fan-out stage's
    are its planning's plus the sum of its items', each measured where it was computed."""
    def busy(ctx, t):
        _busy(0.05)
        return StageOutput({"x": np.zeros(2)})

    run_stage(store, StageSpec(name="busy", sections=(), upstream=lambda t: [], compute=busy))
    run_stage(store, TOY, 0)
    s = RunContext.load(store).store
    tm = s.root["timings"].attrs
    assert 0.05 <= tm["busy_cpu_s"] < 5 and tm["busy"] >= 0.04
    per_item = np.asarray(s.read("iter/0/toy", "cpu_seconds"))
    assert per_item.shape == (6,) and (per_item >= 0.002).all()
    a = s.attrs("iter/0/toy")
    assert tm["iter/0/toy_cpu_s"] == pytest.approx(a["prepare_cpu_seconds"] + per_item.sum(), abs=1e-3)
    assert tm["iter/0/toy_cpu_s"] == pytest.approx(a["cpu_seconds"])
    assert per_item.sum() == pytest.approx(tm["iter/0/toy_cpu_s"], rel=0.5)  # the items' work is most of it


def test_a_stage_fingerprinted_by_its_content_reruns_nothing_after_it_for_the_same_result(store):
    """A spec with ``content``: another config that gives the same arrays leaves the stages after
    it complete (their inputs fingerprint is the content's hash); a different result does not."""
    calls = []

    def choose(ctx, t):
        calls.append("choose")
        keep = ctx.config.selection.redundancy  # a config field that changes the result or not
        return StageOutput({"indices": np.arange(3, dtype=np.int64)[: 2 if keep == 1 else 3]},
                           {"how": int(keep)})

    def after(ctx, t):
        calls.append("after")
        return StageOutput({"n": np.asarray([len(ctx.store.read("pick", "indices"))])})

    pick = StageSpec(name="pick", sections=("selection",), upstream=lambda t: [], compute=choose,
                     content=("indices",))
    nxt = StageSpec(name="next", sections=(), upstream=lambda t: ["pick"], compute=after)

    def run(redundancy):
        ctx = RunContext.load(store)
        cfg = ctx.config.model_dump(mode="json")
        cfg["selection"]["redundancy"] = redundancy
        ctx.store.root.attrs["config"] = cfg
        run_stage(store, pick)
        run_stage(store, nxt)

    run(3)
    run(2)     # Stage "pick" reruns (its config changed) but gives the same indices: "next" is kept
    assert calls == ["choose", "after", "choose"]
    run(1)     # another result: "next" reruns
    assert calls == ["choose", "after", "choose", "choose", "after"]
    assert RunContext.load(store).store.fingerprint("pick").startswith("pick:=")
