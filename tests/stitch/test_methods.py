"""label_faces (the baselines' labels) and bake (every method's texture) as single entry points."""

from __future__ import annotations

import numpy as np
import pytest

from consistentex.errors import InputError
from consistentex.render import render_gbuffers
from consistentex.rig import RigConfig, default_rig

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def setup(spot):

    cams = default_rig(RigConfig(width=64, height=64, n_azimuth=6, elevations_deg=(0.0, 40.0)))
    gb = render_gbuffers(spot, cams, albedo=None)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(len(cams), 64, 64, 3), dtype=np.uint8)
    return spot, cams, gb, images


def test_average_labels_a_face_with_a_view_that_sees_it(setup):
    from consistentex.stitch.methods import label_faces

    mesh, cams, gb, images = setup
    res = label_faces("average", mesh, gb, cams, images)
    # independent of face_visibility: the faces each view's face-id buffer shows
    seen = np.zeros((mesh.n_faces, len(cams)), bool)
    for v in range(len(cams)):
        ids = gb.face_id[v][gb.face_id[v] >= 0]
        seen[ids, v] = True
    lab = res.labels
    assert lab.shape == (mesh.n_faces,) and res.attrs["method"] == "average"
    assert np.array_equal(lab >= 0, seen.any(1))
    assert seen[np.flatnonzero(lab >= 0), lab[lab >= 0]].all()


def test_label_faces_refuses_full_and_mismatched_inputs(setup):
    from consistentex.stitch.methods import label_faces

    mesh, cams, gb, images = setup
    with pytest.raises(InputError, match="stitch_labels"):
        label_faces("full", mesh, gb, cams, images)
    with pytest.raises(InputError, match="one camera and one image"):
        label_faces("mvs", mesh, gb, cams[:-1], images)


def test_bake_average_ignores_labels_and_leveling_changes_the_labelled_bake(setup):
    from consistentex.bake.atlas import uv_atlas
    from consistentex.bake.bake import bake
    from consistentex.stitch.methods import label_faces

    mesh, cams, gb, images = setup
    mesh = mesh.without_texture()
    atlas = uv_atlas(mesh, size=128)
    labels = label_faces("average", mesh, gb, cams, images).labels
    other = np.where(labels >= 0, (labels + 1) % len(cams), -1)
    a, _ = bake("average", mesh, atlas, cams, images, gb, labels, size=128)
    b, _ = bake("average", mesh, atlas, cams, images, gb, other, size=128)
    assert np.array_equal(a.texture, b.texture)
    plain, attrs = bake("mvs", mesh, atlas, cams, images, gb, labels, size=128)
    leveled, lattrs = bake("mvs", mesh, atlas, cams, images, gb, labels, size=128, seam_leveling=True)
    assert attrs == {} and lattrs["seam_jump_after"] < lattrs["seam_jump_before"]
    assert not np.array_equal(plain.texture, leveled.texture)
