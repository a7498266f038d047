"""End-to-end: method 'full' (Stages II-IV with the alternation) through texture_mesh, small sizes,
pair tasks in-process (runtime.workers = 1)."""

import json

import numpy as np
import pytest
import zarr

from consistentex.config import load_config
from consistentex.flows.texture import texture_mesh

from ..conftest import mesh_path

pytestmark = [pytest.mark.slow, pytest.mark.gl]

TINY = ["rig.width=96", "rig.height=96", "rig.n_azimuth=6", "rig.elevations_deg=[0, 40]", "bake.size=256",
        "eval.held_out_views=3", "runtime.workers=1", "alternation.iterations=2", "alternation.tol=0"]


def _run(out, extra: list[str] = ()) -> dict:
    cfg = load_config(None, TINY + list(extra))
    return texture_mesh(str(mesh_path("spot", "spot_triangulated.obj")), str(out),
                        texture=str(mesh_path("spot", "spot_texture.png")), config=cfg.model_dump(mode="json"))


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "spot"
    return out, _run(out)


@pytest.fixture(scope="module")
def noalign_run(tmp_path_factory):
    """The 'no alignment' ablation of the same case (colour adjustment and labels, no warp)."""
    out = tmp_path_factory.mktemp("noalign") / "spot"
    return out, _run(out, ["alternation.align=false"])


@pytest.fixture(scope="module")
def average_run(tmp_path_factory):
    """The 'average' baseline on the same views."""
    out = tmp_path_factory.mktemp("average") / "spot"
    return out, _run(out, ["method=average"])


def test_full_runs_the_alternation_and_records_it(full_run):
    out, m = full_run
    assert m["method"] == "full" and m["select"] is True
    assert m["ablation"] == {"no_select": False, "no_align": False, "no_alternation": False}
    assert m["iterations_run"] == 2 and len(m["alternation"]) == 2
    for row in m["alternation"]:
        assert row["energy"] >= row["lower_bound"] - 1e-6
        assert row["alignment_residual_after"] <= row["alignment_residual_before"]
    assert m["alternation"][1]["changed_fraction"] is not None
    assert m["color_residual_after"] < m["color_residual_before"]
    g = zarr.open_group(str(out / "run.zarr"), mode="r")
    for grp in ("iter/0/color", "iter/0/flow", "iter/0/warp", "iter/0/labels", "iter/1/focus",
                "iter/1/warp", "iter/1/labels", "labels"):
        assert grp in g and g[grp].attrs["marker"]["complete"], grp
    sel = set(np.asarray(g["select/indices"][:]).tolist())
    labels = np.asarray(g["labels/labels"][:])
    assert set(labels[labels >= 0].tolist()) <= sel
    # alternation.reflow is off: iteration 1 computes no flows, its warp restricts iteration 0's
    # to the focused overlaps (cuts dilated by l), which are smaller than the whole overlaps
    assert "iter/1/flow" not in g
    focus = np.asarray(g["iter/1/focus/focus_i"][:])
    f0 = np.asarray(g["iter/0/flow/mask_i"][:])
    assert (f0 & focus).sum() < f0.sum()
    d0, d1 = (np.asarray(g[f"iter/{k}/warp/displacement"][:]) for k in (0, 1))
    assert np.abs(d0 - d1).max() > 1e-3  # the focus changed the warp
    assert g["bake"].attrs["through_warp"] is True  # the adjusted views sampled through the last warp
    assert json.loads((out / "metrics.json").read_text())["iterations_run"] == 2
    html = (out / "report.html").read_text()
    for title in ("colour adjustment", "aligned pairs", "Alternation", "input viewpoints"):
        assert title in html, title


def test_cpu_seconds_per_stage_beside_the_wall_seconds(full_run):
    """metrics.json's cpu_s: CPU seconds of every timed stage, positive where a stage computes;
    the pair flows' are their planning's plus the sum of each pair's, measured where it ran."""
    out, m = full_run
    cpu, wall = m["cpu_s"], m["timings_s"]
    assert set(cpu) == set(wall) and "peak_rss_mb" in m
    for stage in ("render", "views", "select", "iter/0/color", "iter/0/flow", "iter/0/warp", "iter/0/labels", "bake",
                  "evaluate"):
        assert cpu[stage] > 0, stage
    g = zarr.open_group(str(out / "run.zarr"), mode="r")
    pairs = np.asarray(g["iter/0/flow/cpu_seconds"][:])
    assert pairs.shape == g["iter/0/flow/seconds"].shape and (pairs > 0).all()
    prepare = g["iter/0/flow"].attrs["prepare_cpu_seconds"]
    assert cpu["iter/0/flow"] == pytest.approx(prepare + pairs.sum(), abs=1e-3)
    assert pairs.sum() == pytest.approx(cpu["iter/0/flow"], rel=0.25)  # the pairs are most of it
    assert "CPU seconds" in (out / "report.html").read_text()


def test_reflow_recomputes_the_flows_of_later_iterations_on_the_focus(full_run, tmp_path):
    """alternation.reflow: iteration 1 computes its own flows, restricted to the focused
    overlaps; the stages of iteration 0 are reused (their config did not change)."""
    import shutil

    src, _ = full_run
    out = tmp_path / "spot"
    shutil.copytree(src, out)
    g0 = zarr.open_group(str(out / "run.zarr"), mode="r")
    before = {k: dict(g0[k].attrs["marker"]) for k in ("iter/0/flow", "iter/0/warp", "iter/0/labels")}
    cfg = load_config(None, TINY + ["alternation.reflow=true"])
    texture_mesh(str(mesh_path("spot", "spot_triangulated.obj")), str(out),
                 texture=str(mesh_path("spot", "spot_texture.png")), config=cfg.model_dump(mode="json"))
    g = zarr.open_group(str(out / "run.zarr"), mode="r")
    assert {k: dict(g[k].attrs["marker"]) for k in before} == before
    assert g["iter/1/flow"].attrs["marker"]["complete"]
    f1 = np.asarray(g["iter/1/flow/mask_i"][:])
    focus = np.asarray(g["iter/1/focus/focus_i"][:])
    assert f1.any() and not (f1 & ~focus).any()
    assert f1.sum() < np.asarray(g["iter/0/flow/mask_i"][:]).sum()


def test_residual_alternation_refines_the_last_warp_from_flows_between_the_warped_views(full_run, tmp_path):
    """alternation.residual: iteration 1's flows are computed on the focus between iteration 0's
    warped views, its warp solves a correction from them (which lowers that misalignment) and its
    displacement is iteration 0's composed with it; the adjusted views resampled once through it
    are its images, and the bake samples through it. Iteration 0 is the same as without it: a
    run into the folder of one without reuses it."""
    import shutil

    from consistentex.align.warp import warp_by_displacement

    out = tmp_path / "spot"
    shutil.copytree(full_run[0], out)
    g0 = zarr.open_group(str(out / "run.zarr"), mode="r")
    before = {k: dict(g0[k].attrs["marker"]) for k in ("iter/0/flow", "iter/0/warp", "iter/0/labels")}
    m = _run(out, ["alternation.residual=true"])
    g = zarr.open_group(str(out / "run.zarr"), mode="r")
    assert {k: dict(g[k].attrs["marker"]) for k in before} == before
    w1 = g["iter/1/warp"].attrs
    assert w1["refines"] == "iter/0/warp" and w1["residual_after"] <= w1["residual_before"]
    f1 = np.asarray(g["iter/1/flow/mask_i"][:])
    assert f1.any() and not (f1 & ~np.asarray(g["iter/1/focus/focus_i"][:])).any()
    sel = np.asarray(g["select/indices"][:])
    # the views' masks without the regions Stage III a cut out (selection.regions)
    masks = np.asarray(g["views/masks"][:])[sel] & np.asarray(g["iter/0/color/usable"][:])
    imgs, _ = warp_by_displacement(np.asarray(g["iter/0/color/images"][:]), masks,
                                   np.asarray(g["iter/1/warp/displacement"][:]))
    np.testing.assert_array_equal(imgs, np.asarray(g["iter/1/warp/images"][:]))
    assert not np.array_equal(g["iter/1/warp/displacement"][:], g["iter/0/warp/displacement"][:])
    assert g["labels"].attrs["images_from"] == "iter/1/warp" and np.isfinite(m["psnr"])
    assert abs(m["psnr"] - full_run[1]["psnr"]) < 3.0


def test_full_beats_its_baselines_against_the_true_texture(full_run, noalign_run, average_run, spot):
    """Against the ground truth (the synthetic views are perturbed renders of spot's own
    texture): the held-out PSNR the run reports is recomputed by hand from its stored held-out
    renders, whose truth is spot's texture rendered from the run's held-out cameras; and the
    alignment is worth something: 'full' beats its no-alignment ablation and 'average' on the
    same views (measured at this size: 20.73 dB against 18.41 and 18.78; clean views give 26.72)."""
    from consistentex.metrics import eval_cameras
    from consistentex.render import render_gbuffers
    from consistentex.tasks.context import RunContext

    out, m = full_run
    ctx = RunContext.load(out / "run.zarr")
    truth = np.asarray(ctx.store.read("metrics", "truth"))
    result = np.asarray(ctx.store.read("metrics", "result")).astype(np.float64)
    mask = np.asarray(ctx.store.read("metrics", "mask"), dtype=bool)
    assert truth.shape[0] == 3 and mask.mean() > 0.1
    np.testing.assert_array_equal(truth, render_gbuffers(spot, eval_cameras(ctx.config, ctx.cameras())).albedo)
    mse = ((result - truth.astype(np.float64)) ** 2)[mask].mean()
    assert m["psnr"] == pytest.approx(10 * np.log10(255.0**2 / mse), abs=1e-6)
    for name, (_, base) in (("no alignment", noalign_run), ("average", average_run)):
        assert m["psnr"] > base["psnr"] + 1.0, (name, m["psnr"], base["psnr"])


def test_full_is_the_default_and_ablations_are_recorded(noalign_run):
    assert load_config(None, TINY).method == "full"
    out, m = noalign_run
    assert m["ablation"]["no_align"] is True and m["iterations_run"] == 1
    g = zarr.open_group(str(out / "run.zarr"), mode="r")
    assert "iter/0/labels" in g and "iter/0/warp" not in g and m["coverage"] > 0.9
    assert g["bake"].attrs["through_warp"] is False  # no warp to sample through



def test_a_repainted_region_is_cut_out_of_the_flows_the_labels_and_the_bake(tmp_path, spot):
    """Views made elsewhere, two of them repainted over a third of the object by this test's own
    code: Stage III a cuts those regions out (selection.regions), no pair flow and no label uses
    them, and the bake samples those views only outside them."""
    import cv2

    from consistentex.render import render_gbuffers
    from consistentex.rig import default_rig
    from consistentex.views_io import save_transforms

    # the outlier rule off and selection.redundancy=8: the cover keeps (nearly) every view, the repainted ones too
    cfg = load_config(None, TINY + ["rig.width=144", "rig.height=144", "alternation.iterations=1",
                                    "selection.redundancy=8", "selection.outlier_z=null"])
    cams = default_rig(cfg.rig)
    gb = render_gbuffers(spot, cams)
    images, truth = gb.albedo.copy(), np.zeros(gb.mask.shape, dtype=bool)
    for v in (2, 7):
        ys, xs = np.nonzero(gb.mask[v])
        yy, xx = np.mgrid[: gb.mask.shape[1], : gb.mask.shape[2]]
        r2 = (xx - xs.mean()) ** 2 + (yy - ys.mean()) ** 2
        truth[v] = (r2 <= np.sort(r2[gb.mask[v]])[int(0.33 * len(ys))]) & gb.mask[v]
        hsv = cv2.cvtColor(images[v], cv2.COLOR_RGB2HSV)
        hsv[..., 0] = (hsv[..., 0].astype(np.int32) + 60) % 180
        hsv[..., 2] = 255 - hsv[..., 2] // 2
        images[v][truth[v]] = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[truth[v]]
    tj = save_transforms(tmp_path / "views" / "transforms.json", spot, cams, images, gb.mask)
    out = tmp_path / "out"
    texture_mesh(str(mesh_path("spot", "spot_triangulated.obj")), str(out), views=str(tj), config=cfg.model_dump(mode="json"))
    g = zarr.open_group(str(out / "run.zarr"), mode="r")
    sel = np.asarray(g["select/indices"][:]).tolist()
    usable = np.asarray(g["iter/0/color/usable"][:])
    frac = g["iter/0/color"].attrs["regions_fraction"]
    patched = [v for v in (2, 7) if v in sel]
    assert patched, "the selection dropped both repainted views: nothing left to test"
    for v in patched:
        k = sel.index(v)
        # (what fewer than two other views of this sparse rig see cannot be judged, and stays)
        assert frac[k] > 0.1 and (usable[k] & truth[v]).sum() < 0.7 * truth[v].sum(), (v, frac[k])
    assert max(f for k, f in enumerate(frac) if sel[k] not in (2, 7)) < 0.02
    # no pair flow is computed on a cut-out pixel
    pairs = np.asarray(g["iter/0/flow/pairs"][:])
    mi, mj = np.asarray(g["iter/0/flow/mask_i"][:]), np.asarray(g["iter/0/flow/mask_j"][:])
    for p, (i, j) in enumerate(pairs):
        assert not (mi[p] & ~usable[sel.index(int(i))]).any() and not (mj[p] & ~usable[sel.index(int(j))]).any()
    # faces seen by a repainted view only inside its region are never labelled with it
    labels = np.asarray(g["labels/labels"][:])
    for v in patched:
        fid = gb.face_id[v]
        inside = np.bincount(fid[truth[v] & ~usable[sel.index(v)]], minlength=spot.n_faces)
        seen = np.bincount(fid[gb.mask[v]], minlength=spot.n_faces)
        only_cut = (seen > 0) & (inside == seen)
        assert only_cut.sum() > 20 and not (labels[only_cut] == v).any()
    assert g["bake"].attrs["marker"]["complete"]
