"""End-to-end: the texture_mesh flow on real meshes with synthetic views (small sizes)."""

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from consistentex.config import load_config
from consistentex.flows.texture import texture_mesh

from ..conftest import REPO, mesh_path

pytestmark = [pytest.mark.slow, pytest.mark.gl]

SMALL = ["rig.width=160", "rig.height=160", "bake.size=512", "eval.held_out_views=4"]
CLEAN = ["perturb.content_severity=0", "perturb.illumination_severity=0", "perturb.drift_px=0"]


def _run(tmp, name, mesh, texture=None, method="mvs", extra=(), views=None):
    cfg = load_config(None, SMALL + list(extra), method=method)
    out = tmp / name
    m = texture_mesh(str(mesh), str(out), views=views, texture=str(texture) if texture else None,
                     config=cfg.model_dump(mode="json"))
    return out, m


@pytest.fixture(scope="module")
def spot_paths():
    return mesh_path("spot", "spot_triangulated.obj"), mesh_path("spot", "spot_texture.png")


@pytest.fixture(scope="module")
def spot_runs(tmp_path_factory, spot_paths):
    tmp = tmp_path_factory.mktemp("spot")
    mesh, tex = spot_paths
    runs = {meth: _run(tmp, meth, mesh, tex, meth) for meth in ("average", "best-view", "mvs")}
    runs["clean"] = _run(tmp, "clean", mesh, tex, "mvs", CLEAN)
    return runs


def test_outputs_exist_and_glb_loads_back(spot_runs, spot_paths):
    import trimesh

    from consistentex.mesh import load_mesh

    out, m = spot_runs["mvs"]
    for f in ("textured.glb", "textured.obj", "textured.mtl", "textured.png", "config.yaml", "metrics.json",
              "report.html", "run.zarr", "candidates/transforms.json"):
        assert (out / f).exists(), f
    back = load_mesh(out / "textured.glb")
    assert back.has_texture
    src = load_mesh(spot_paths[0])
    # Same coordinates as the input: identical bounding box (the GLB stores float32).
    np.testing.assert_allclose(back.vertices.min(0), src.vertices.min(0), atol=1e-5)
    np.testing.assert_allclose(back.vertices.max(0), src.vertices.max(0), atol=1e-5)
    scene = trimesh.load(out / "textured.obj", process=False)
    assert len(scene.faces if hasattr(scene, "faces") else next(iter(scene.geometry.values())).faces) == src.n_faces
    html = (out / "report.html").read_text()
    assert "data:image/png" in html and "PSNR" in html.upper()


def test_every_method_covers_the_mesh(spot_runs):
    for meth in ("average", "best-view", "mvs"):
        assert spot_runs[meth][1]["coverage"] > 0.99, meth


def test_every_method_gives_a_valid_glb(spot_runs):
    validator = REPO / "node_modules" / "gltf-validator"
    node = shutil.which("node")
    if not (node and validator.exists()):
        pytest.skip("the Khronos glTF validator is not installed (scripts/setup.sh installs it: npm, node_modules/gltf-validator)")
    for meth in ("average", "best-view", "mvs"):
        out, _ = spot_runs[meth]
        r = subprocess.run([node, str(REPO / "scripts" / "validate_gltf.js"), str(out / "textured.glb")],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr
        assert json.loads(r.stdout.strip().splitlines()[-1])["numErrors"] == 0


def test_clean_views_match_ground_truth(spot_runs):
    _, m = spot_runs["clean"]
    # 160 px views baked into a 512 atlas, held-out renders: resampling twice bounds this.
    assert m["psnr"] > 27.0, m["psnr"]
    assert m["ssim"] > 0.9


def test_mvs_beats_best_view_on_seams(spot_runs):
    mvs = spot_runs["mvs"][1]["seam_error"]
    best = spot_runs["best-view"][1]["seam_error"]
    assert mvs["n_seam_pairs"] < best["n_seam_pairs"]
    assert mvs["seam"] * mvs["n_seam_pairs"] < best["seam"] * best["n_seam_pairs"]
    assert spot_runs["mvs"][1]["psnr"] >= spot_runs["best-view"][1]["psnr"] - 0.5


def test_imported_views_reproduce_the_run(spot_runs, spot_paths, tmp_path):
    out, m = spot_runs["mvs"]
    out2, m2 = _run(tmp_path, "imported", spot_paths[0], None, "mvs", views=str(out / "candidates" / "transforms.json"))
    a = np.asarray(__import__("PIL.Image", fromlist=["Image"]).open(out / "textured.png"))
    b = np.asarray(__import__("PIL.Image", fromlist=["Image"]).open(out2 / "textured.png"))
    assert a.shape == b.shape
    assert np.mean(np.abs(a.astype(int) - b.astype(int))) < 2.0


def test_duck_end_to_end(tmp_path):
    # Clean views of the duck's own texture: the result matches ground truth closely (30.4 dB
    # measured at these sizes).
    out, m = _run(tmp_path, "duck", mesh_path("duck", "Duck.glb"), None, "mvs", CLEAN)
    assert (out / "textured.glb").exists() and m["psnr"] > 27 and m["coverage"] > 0.99


def test_rerun_skips_completed_stages(spot_runs, spot_paths):
    """A rerun with the same config rewrites no stage group: a skipped stage leaves its group's
    zarr.json (which holds its completion marker) untouched, a rerun stage clears and rewrites it."""
    out, m = spot_runs["mvs"]
    store = out / "run.zarr"
    stages = ("cameras", "render", "views", "select", "labels", "bake", "metrics")
    assert all(json.loads((store / g / "zarr.json").read_text())["attributes"]["marker"]["complete"] for g in stages)
    stamp = {g: ((store / g / "zarr.json").stat().st_mtime_ns, (store / g / "zarr.json").read_bytes()) for g in stages}
    png = (out / "textured.png").read_bytes()
    cfg = load_config(None, SMALL, method="mvs")
    m2 = texture_mesh(str(spot_paths[0]), str(out), texture=str(spot_paths[1]), config=cfg.model_dump(mode="json"))
    again = {g: ((store / g / "zarr.json").stat().st_mtime_ns, (store / g / "zarr.json").read_bytes()) for g in stages}
    assert [g for g in stages if again[g] != stamp[g]] == []
    assert m2["psnr"] == m["psnr"] and (out / "textured.png").read_bytes() == png


def test_synthetic_runs_record_what_the_views_common_part_leaves(spot_runs):
    _, m = spot_runs["mvs"]  # default perturbations: illumination and drift on
    c = m["consensus"]
    assert m["consensus_psnr"] == c["both"] and c["views"] == len(m["selected_views"])
    assert 15 < c["both"] <= min(c["illumination"], c["drift"]) + 0.5 < 60, c
    # the baseline does worse than what the views allow, which is worse than the clean views' run
    assert m["psnr"] < c["both"] < spot_runs["clean"][1]["psnr"], (m["psnr"], c, spot_runs["clean"][1]["psnr"])
    assert c["stride"] == 1 and c["seen_fraction"] > 0.9
    assert "consensus_psnr" not in spot_runs["clean"][1]  # clean views: no common part to measure
