import numpy as np

from consistentex.mesh import load_mesh
from consistentex.perturb import PerturbConfig
from consistentex.procedural import procedural_texture_image
from consistentex.render import render_gbuffers
from consistentex.rig import RigConfig, default_rig
from consistentex.synthetic import ground_truth, synthesize_views

from .conftest import mesh_path


def test_ground_truth_sources(spot, tmp_path):
    assert ground_truth(spot).kind == "own"
    assert ground_truth(spot.without_texture()).kind == "solid"
    img = procedural_texture_image(64)
    gt = ground_truth(spot.without_texture(), texture=img)
    assert gt.kind == "image" and gt.mesh.textures[0].shape == (64, 64, 3)


def test_image_on_mesh_without_uvs_goes_through_xatlas():
    mesh = load_mesh(mesh_path("suzanne", "suzanne.obj"))
    assert mesh.uv is None
    img = procedural_texture_image(128)
    gt = ground_truth(mesh, texture=img)
    assert gt.mesh.uv is not None and gt.mesh.n_faces == mesh.n_faces
    np.testing.assert_allclose(gt.mesh.unit_vertices[gt.mesh.faces], mesh.unit_vertices[mesh.faces], atol=1e-9)
    cams = default_rig(RigConfig(width=64, height=64))[:3]
    gb = render_gbuffers(mesh, cams, albedo=None)
    sv = synthesize_views(gt, cams, gb, PerturbConfig(content_severity=0, illumination_severity=0, drift_px=0))
    assert (sv.images == sv.clean).all()
    assert sv.clean[gb.mask].std() > 10  # the image's detail shows up on the surface
    assert (sv.clean[~gb.mask] == 0).all()


def test_perturbed_views_record_the_corruption(spot_render):
    mesh, cams, gb = spot_render
    sv = synthesize_views(ground_truth(mesh), cams, gb, PerturbConfig(seed=1))
    rec = sv.record()
    assert len(rec["content"]["views"]) == round(0.25 * len(cams))
    assert not np.array_equal(sv.images, sv.clean)
    np.testing.assert_array_equal(sv.clean, gb.albedo)  # clean = the mesh's own texture rendered
