"""Fixtures of the Stage I diffusion tests: a small rig on spot and tiny random-weight models."""

from __future__ import annotations

import pytest

from ..conftest import mesh_path


@pytest.fixture(scope="session")
def small_views():
    """spot, 8 cameras at 128x128 (a ring of 6, top, bottom), its G-buffers and its UV atlas."""
    from consistentex.bake.atlas import uv_atlas
    from consistentex.mesh import load_mesh
    from consistentex.render import render_gbuffers
    from consistentex.rig import RigConfig, default_rig

    mesh = load_mesh(mesh_path("spot", "spot_triangulated.obj"))
    cams = default_rig(RigConfig(width=128, height=128, n_azimuth=6, elevations_deg=(10.0,)))
    gb = render_gbuffers(mesh, cams, albedo=None)
    return mesh, cams, gb, uv_atlas(mesh)


@pytest.fixture(scope="session")
def tiny_model():
    """The tiny random-weight depth-ControlNet model on the CPU (float32)."""
    pytest.importorskip("diffusers")
    from consistentex.generate import DiffusionModel, random_components

    return DiffusionModel.from_components(random_components("tiny", seed=0), device="cpu", source="tiny random")


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory):
    """A saved tiny pipeline folder (what StableDiffusionControlNetPipeline.save_pretrained writes)."""
    pytest.importorskip("diffusers")
    from consistentex.generate import save_random_pipeline

    return save_random_pipeline(tmp_path_factory.mktemp("tiny-sd") / "model", "tiny", seed=0)
