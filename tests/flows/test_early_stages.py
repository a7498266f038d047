"""The stages a CLI run computes while its temporary Prefect server starts
(:func:`consistentex.flows.texture.stages_before_the_flow`), and the set-up's warm-up, which must
call every stage a run calls (so that numba caches every kernel they use)."""

from __future__ import annotations

import pytest

from consistentex.config import load_config
from consistentex.flows import texture
from consistentex.tasks.context import RunContext
from consistentex.tasks.runner import is_done, registry

from ..conftest import mesh_path


def test_early_stages_stop_before_what_needs_the_flow():
    sp = registry()
    full = texture.early_stages(load_config(None, []), None)
    assert full == [sp.CAMERAS, sp.RENDER, sp.VIEWS, sp.SELECT, sp.COLOR]  # not the pair flows
    assert texture.early_stages(load_config(None, ["alternation.align=false"]), None)[-1] is sp.SELECT
    mvs = texture.early_stages(load_config(None, [], method="mvs"), "views.json")
    assert mvs[0] is sp.IMPORTED and mvs[-3:] == [sp.BASELINE_LABELS, sp.BAKE, sp.METRICS]
    assert sp.REPORT not in mvs  # it records the flow's total


def test_stages_before_the_flow_go_on_until_the_server_answers(tmp_path):
    spot = mesh_path("spot", "spot_triangulated.obj")
    cfg = load_config(None, ["rig.width=32", "rig.height=32"], method="average").model_dump(mode="json")
    answers = iter([False, False, True])  # answers after the first stage
    done = texture.stages_before_the_flow(str(spot), str(tmp_path / "run"), config=cfg, until=lambda: next(answers))
    assert done == ["cameras"]
    ctx = RunContext.load(tmp_path / "run" / "run.zarr")
    assert is_done(ctx, registry().CAMERAS, 0) and not ctx.store.has("render")
    assert (tmp_path / "run" / "config.yaml").is_file()
    # answered at once: nothing computed, nothing started
    assert texture.stages_before_the_flow(str(spot), str(tmp_path / "b"), config=cfg, until=lambda: True) == []
    assert not (tmp_path / "b").exists()


def test_the_warm_up_runs_every_stage_a_run_runs():
    from consistentex.flows import warmup

    sp = registry()
    ran = {spec.name for method in ("full", *warmup.BASELINES) for spec, _ in warmup._stages(method)}
    every = {spec.name for spec in sp.STAGES}
    # the imported views (no kernel: files only) and the report (pictures only) aside
    assert every - ran == {sp.IMPORTED.name, sp.REPORT.name}
    assert {"mvs", "best-view"} <= set(warmup.BASELINES)
    assert any(t == 1 for spec, t in warmup._stages("full") if spec is sp.WARP)  # the warm-started warp
