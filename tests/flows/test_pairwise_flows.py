"""Stage III b on Dask: pairwise_flows on a tiny run store equals the serial pair_flow loop."""

from __future__ import annotations

import os

import numpy as np
import pytest
from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from ..conftest import mesh_path

pytestmark = [pytest.mark.slow, pytest.mark.gl]

RIG = {"width": 96, "height": 96, "n_azimuth": 4, "elevations_deg": [10.0], "top": False, "bottom": False}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A run store through Stage II (cameras, render, synthetic perturbed views, all 4 views
    selected), built with the stage tasks' functions directly (no flow needed)."""
    from consistentex.config import RunConfig
    from consistentex.mesh import load_mesh
    from consistentex.tasks.context import RunContext
    from consistentex.tasks.stages import cameras_task, render_task, select_task, views_task

    out = tmp_path_factory.mktemp("pairs")
    mesh = mesh_path("spot", "spot_triangulated.obj")
    tex = mesh_path("spot", "spot_texture.png")
    # two pairs per task: 4 pairs make 2 tasks, one per worker
    cfg = RunConfig.model_validate({"rig": RIG, "runtime": {"pairs_per_task": 2}})
    ctx = RunContext.create(out / "run.zarr", load_mesh(mesh), str(mesh), cfg, out, texture=str(tex))
    sp = str(ctx.store.path)
    fp = cameras_task.fn(sp)
    for stage in (render_task, views_task, select_task):
        fp = stage.fn(sp, fp)
    return sp


@pytest.fixture(scope="module")
def serial(store):
    """The reference: pair_flow on every overlapping pair, one process, from the same store."""
    from consistentex.align.pairs import overlapping_pairs, pair_flow
    from consistentex.tasks.context import RunContext
    from consistentex.tasks.stages import load_gbuffers

    ctx = RunContext.load(store)
    gb, cams = load_gbuffers(ctx), ctx.cameras()
    images = ctx.store.read("views", "images")
    sel = ctx.store.read("select", "indices")
    pairs = overlapping_pairs(ctx.mesh, gb, cams, sel, min_fraction=ctx.config.align.min_overlap)
    acfg = ctx.config.align  # the run's SIFT Flow parameters, as the fan-out uses them
    return pairs, [pair_flow(ctx.mesh, gb, cams, images, i, j, config=acfg.sift_flow, erode_px=acfg.erode_px)
                   for i, j in pairs]


@pytest.fixture(scope="module")
def dask_run(store):
    from consistentex.flows.sift_pairs import pairwise_flows

    return pairwise_flows(store, 0, n_workers=2)


def test_fan_out_stores_every_pair_equal_to_serial(store, serial, dask_run):
    from consistentex.tasks.store import RunStore

    pairs, ref = serial
    s = RunStore.open_existing(store)
    st = "iter/0/flow"
    assert dask_run == s.fingerprint(st)
    assert s.attrs(st)["marker"]["complete"] is True
    assert [tuple(p) for p in s.read(st, "pairs").tolist()] == pairs
    assert len(pairs) == 4  # a ring of 4: neighbours overlap, opposite views do not
    assert s.read(st, "done").all()
    for k, pf in enumerate(ref):
        np.testing.assert_array_equal(s.read(st, "mask_i", k), pf.mask_i)
        np.testing.assert_array_equal(s.read(st, "mask_j", k), pf.mask_j)
        np.testing.assert_allclose(s.read(st, "f_ij", k), pf.f_ij, atol=1e-5)
        np.testing.assert_allclose(s.read(st, "f_ji", k), pf.f_ji, atol=1e-5)
        assert pf.mask_i.any() and s.read(st, "seconds", k) > 0
    # One chunk per pair along the first axis.
    assert s.root[f"{st}/f_ij"].chunks == (1, 96, 96, 2)
    # The stage's time is its wall time: the union of the pairs' spans, by hand, plus the
    # listing of the pairs; with 2 workers less than the sum of the pairs' own times.
    a = s.attrs(st)
    span = sorted(map(tuple, np.asarray(s.read(st, "task_span")).tolist()))
    union, lo, hi = 0.0, *span[0]
    for x, y in span[1:]:
        if x > hi:
            union, lo, hi = union + hi - lo, x, y
        else:
            hi = max(hi, y)
    union += hi - lo
    assert a["wall_seconds"] == pytest.approx(union + a["prepare_seconds"], abs=1e-3)
    assert s.root["timings"].attrs[st] == pytest.approx(a["wall_seconds"])
    # (No check that the items overlapped in time: with 4 short pairs on 2 workers that depends on
    # the scheduler and failed once in CI-like runs, 0.8681 against 0.8681 s; the speed-up of the
    # fan-out is measured by benchmarks/bench_pairwise_flows.py.)


def _through_geometry(gb, cams, images, i: int, j: int) -> np.ndarray:
    """View j's colours brought into view i by the surface, without the library's maps: each
    pixel's point from view i's depth (``origin + depth * ray``), projected into view j by hand,
    sampled by scipy's order-1 spline. ``(H, W, 3) float64``, uint8 levels."""
    from scipy import ndimage

    o, d = cams[i].pixel_rays()
    X = o + gb.depth[i][..., None].astype(np.float64) * d
    c = cams[j]
    xc = X @ c.R.T + c.t
    x = c.K[0, 0] * xc[..., 0] / xc[..., 2] + c.K[0, 2]
    y = c.K[1, 1] * xc[..., 1] / xc[..., 2] + c.K[1, 2]
    img = images[j].astype(np.float64)
    return np.stack([ndimage.map_coordinates(img[..., ch], [y, x], order=1, mode="nearest") for ch in range(3)], -1)


def _error_through(view_i: np.ndarray, warped: np.ndarray, f: np.ndarray, mask: np.ndarray) -> float:
    """Sum over ``mask`` of the mean |view i(p) - warped(p + f(p))| (scipy bilinear), uint8 levels."""
    from scipy import ndimage

    yy, xx = np.mgrid[0 : mask.shape[0], 0 : mask.shape[1]].astype(np.float64)
    at = [yy + f[..., 1], xx + f[..., 0]]
    s = np.stack([ndimage.map_coordinates(warped[..., ch], at, order=1, mode="nearest") for ch in range(3)], -1)
    return float(np.abs(view_i.astype(np.float64) - s).mean(-1)[mask].sum())


def test_stored_flows_bring_view_j_closer_to_view_i(store, dask_run):
    """An independent check of what the fan-out stored (the serial loop above is the same
    pair_flow): view j brought into view i by the geometry (by hand, scipy sampling) and then
    moved by the stored f_ij matches view i better than without it, on every pair, both ways.
    The views here are too small (62-px overlaps at 96 px) for drift_residual's ground truth,
    which needs eroded overlaps; measured: 14284 against 16912 levels over the 4 pairs (0.84),
    a flow stored in the other direction's slot or another pair's gives 1.0, a negated one 1.1."""
    from consistentex.tasks.context import RunContext
    from consistentex.tasks.stages import load_gbuffers

    ctx = RunContext.load(store)
    s = ctx.store
    gb, cams, images = load_gbuffers(ctx), ctx.cameras(), s.read("views", "images")
    st = "iter/0/flow"
    before = after = 0.0
    for k, (i, j) in enumerate(s.read(st, "pairs").tolist()):
        pair_before = pair_after = 0.0
        for a, b, f, m in ((i, j, "f_ij", "mask_i"), (j, i, "f_ji", "mask_j")):
            warped = _through_geometry(gb, cams, images, a, b)
            mask = np.asarray(s.read(st, m, k), dtype=bool)
            flow = np.asarray(s.read(st, f, k), dtype=np.float64)
            assert mask.any() and not flow[~mask].any()
            pair_before += _error_through(images[a], warped, np.zeros_like(flow), mask)
            pair_after += _error_through(images[a], warped, flow, mask)
        assert pair_after < pair_before, ((i, j), pair_after, pair_before)
        before, after = before + pair_before, after + pair_after
    assert after < 0.9 * before, (after, before)


def test_rerun_skips_and_resumes_half_done_stage(store, dask_run):
    from consistentex.errors import StoreError
    from consistentex.tasks.sift_pairs import finish_pairs_task, pair_flow_task, pair_flows_task, prepare_pairs_task
    from consistentex.tasks.store import RunStore

    assert prepare_pairs_task.fn(store, 0)["complete"] is True
    s = RunStore.open_existing(store)
    st = "iter/0/flow"
    g = s.root[st]
    before = np.asarray(g["f_ij"][2])
    # Simulate a run killed after 3 of 4 pairs: marker gone, one done flag cleared.
    marker = dict(g.attrs)["marker"]
    del g.attrs["marker"]
    g["done"][2] = False
    g["f_ij"][2] = np.zeros_like(before)
    prep = prepare_pairs_task.fn(store, 0)
    assert prep["complete"] is False and prep["todo"] == [prep["pairs"][2]]
    with pytest.raises(StoreError, match="1 of 4 pairs"):
        finish_pairs_task.fn(store, 0)
    i, j = prep["todo"][0]
    assert "already done" in pair_flow_task.fn(store, 0, *prep["pairs"][0])
    # a batch with a finished pair and the missing one computes only the missing one
    lines = pair_flows_task.fn(store, 0, [prep["pairs"][0], [i, j]])
    assert "already done" in lines[0] and "already done" not in lines[1] and f"({i},{j})" in lines[1]
    np.testing.assert_allclose(np.asarray(g["f_ij"][2]), before, atol=1e-5)
    finish_pairs_task.fn(store, 0)
    assert dict(RunStore.open_existing(store).root[st].attrs)["marker"] == marker
    with pytest.raises(StoreError, match="not among"):
        pair_flow_task.fn(store, 0, 0, 2)


def test_complete_stage_returns_without_a_cluster(store, dask_run, monkeypatch):
    import consistentex.flows.sift_pairs as fa

    def no_cluster(*a, **k):
        raise AssertionError("a complete stage must not start a cluster")

    monkeypatch.setattr(fa, "dask_task_runner", no_cluster)
    assert fa.pairwise_flows(store, 0) == dask_run


def test_pairs_are_submitted_largest_overlap_first(store, dask_run):
    from consistentex.tasks.store import RunStore

    s = RunStore.open_existing(store)
    area = np.asarray(s.read("iter/0/flow", "overlap_px"))
    masks = [int(s.read("iter/0/flow", "mask_i", k).sum() + s.read("iter/0/flow", "mask_j", k).sum())
             for k in range(len(area))]
    assert np.all(area > 0)
    # the estimate (overlap fractions on a pixel grid) tracks the flows' masks (minus the bands)
    assert np.corrcoef(area, masks)[0, 1] > 0.8
    # what prepare hands to the fan-out (the order pairs_on_runner submits them in), for a fresh
    # stage and for a half-done one, against a plain sort of the stored estimates
    from consistentex.tasks.sift_pairs import prepare_pairs_task

    t = 7  # an alternation index no other test uses
    prep = prepare_pairs_task.fn(store, t)
    stage = prep["stage"]
    pairs = [tuple(p) for p in np.asarray(s.read(stage, "pairs")).reshape(-1, 2).tolist()]
    est = np.asarray(s.read(stage, "overlap_px"), dtype=np.float64)
    reference = [pairs[k] for k in sorted(range(len(pairs)), key=lambda k: (-est[k], k))]
    assert [tuple(p) for p in prep["todo"]] == reference
    assert len(set(est.tolist())) > 1  # distinct estimates: the order is not the identity by accident
    first = pairs.index(reference[0])
    s.root[stage]["done"][first] = True  # as a finished pair task leaves it
    again = prepare_pairs_task.fn(store, t)
    assert [tuple(p) for p in again["todo"]] == reference[1:]
    assert [tuple(p) for p in again["pairs"]] == pairs
    # the fan-out's batches (runtime.pairs_per_task) keep that order
    from consistentex.tasks.sift_pairs import batches

    assert batches(reference, 3) == [reference[:3], reference[3:]]
    assert sum(batches(list(range(10)), 4), []) == list(range(10)) and batches([], 4) == []


def test_warm_worker_caches_the_runs_mesh(store):
    from consistentex.tasks.context import RunContext, _cached_mesh
    from consistentex.flows.runtime import warm_worker

    _cached_mesh.cache_clear()
    done = warm_worker(store)
    assert {"imports_s", "kernels_s", "mesh_s"} <= set(done)
    hits = _cached_mesh.cache_info().hits
    RunContext.load(store).mesh
    assert _cached_mesh.cache_info().hits == hits + 1


@task(cache_policy=NO_CACHE)
def _probe(k: int) -> dict:
    from consistentex.flows.runtime import worker_report

    return worker_report()


@flow(validate_parameters=False)
def _probe_flow(n: int) -> list[dict]:
    return [f.result() for f in _probe.map(list(range(n)))]


def test_workers_get_one_thread_and_the_harness_api():
    """On an existing cluster started without any env, the runner's worker plugin sets one
    thread per library and the harness's API URL, and caps numba's pool; a local cluster gets
    the same env through its nannies."""
    from distributed import LocalCluster

    from consistentex.flows.runtime import current_api_url, dask_task_runner

    url = current_api_url()
    assert url and url.startswith("http://")  # the harness's server
    local = dask_task_runner(n_workers=2)
    ck = local.cluster_kwargs
    assert ck["n_workers"] == 2 and ck["threads_per_worker"] == 1 and ck["processes"] is True
    assert ck["env"]["OMP_NUM_THREADS"] == "1" and ck["env"]["NUMBA_NUM_THREADS"] == "1"
    assert ck["env"]["PREFECT_API_URL"] == url
    # This process has one-thread env vars (tests/conftest.py) that workers would inherit: give
    # the cluster two threads, so that only the runner's plugin can bring them back to one.
    two = {"OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2", "NUMBA_NUM_THREADS": "2"}
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None, env=two) as cluster:
        reports = _probe_flow.with_options(task_runner=dask_task_runner(address=cluster.scheduler_address))(2)
    for rep in reports:
        assert rep["pid"] != os.getpid()
        assert rep["env"]["OMP_NUM_THREADS"] == "1" and rep["env"]["MKL_NUM_THREADS"] == "1"
        assert rep["env"]["PREFECT_API_URL"] == url and rep["api_url"] == url
        assert rep.get("numba_threads", 1) == 1


def _sum3(a, b, c):
    return a + b + c


@task(cache_policy=NO_CACHE)
def _blocks_probe() -> dict:
    """What the warp stage does inside the alternate subflow: a task called directly in a flow on
    a Dask runner opens view_blocks for runtime.warp_blocks='dask'."""
    from consistentex.config import RuntimeConfig
    from consistentex.tasks.blocks import view_blocks

    with view_blocks(RuntimeConfig(warp_blocks="dask")) as blocks:
        return {"kind": type(blocks).__name__, "address": blocks.client.scheduler.address,
                "values": blocks(_sum3, [1, 2], [10, 10], [100, 100]), "scattered": blocks.scattered}


@flow(validate_parameters=False)
def _blocks_flow() -> dict:
    return _blocks_probe()


def test_warp_blocks_find_the_flows_dask_cluster():
    """runtime.warp_blocks='dask' with no address: the blocks go to the cluster of the Dask
    runner of the flow the stage runs in (the alternate subflow's), one task per view, results
    in view order, each view's terms sent once."""
    from distributed import LocalCluster

    from consistentex.flows.runtime import dask_task_runner

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        got = _blocks_flow.with_options(task_runner=dask_task_runner(address=cluster.scheduler_address))()
        address = cluster.scheduler_address
    assert got == {"kind": "DaskViewBlocks", "address": address, "values": [111, 112], "scattered": 2}


def test_cli_flows_on_a_finished_run(store):
    """`consistentex flows RUN_DIR`: the flows of another alternation index, the one-line summary
    and the picture (one row of 4 tiles per pair shown)."""
    from pathlib import Path

    from PIL import Image
    from typer.testing import CliRunner

    from consistentex.flows.cli import app
    from consistentex.tasks.store import RunStore

    run_dir = Path(store).parent
    r = CliRunner().invoke(app, ["flows", str(run_dir), "--iteration", "1", "--workers", "2", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "4 pairs" in r.output and "flows_iter1.png" in r.output
    s = RunStore.open_existing(store)
    assert s.attrs("iter/1/flow")["marker"]["complete"] is True
    np.testing.assert_allclose(s.read("iter/1/flow", "f_ij"), s.read("iter/0/flow", "f_ij"), atol=1e-5)
    png = np.asarray(Image.open(run_dir / "flows_iter1.png"))
    assert png.shape[0] == 4 * 320 and png.shape[1] == 4 * 320 and png.std() > 10
    errs = s.attrs("iter/1/flow")["picture_error_before_after"]
    # the flow brings view j closer to view i than the geometry alone, on every pair shown
    assert len(errs) == 4 and all(after < before for before, after in errs.values()), errs
