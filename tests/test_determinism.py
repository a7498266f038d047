"""Same inputs + same config + same seed = same output, bit for bit on the CPU."""

import numpy as np

from consistentex.bake.atlas import uv_atlas
from consistentex.bake.bake import bake_texture
from consistentex.perturb import PerturbConfig
from consistentex.stitch.mvs import mvs_labels
from consistentex.synthetic import ground_truth, synthesize_views


def test_views_labels_and_bake_are_bit_identical(spot_render):
    mesh, cams, gb = spot_render
    gt = ground_truth(mesh)
    runs = []
    for _ in range(2):
        sv = synthesize_views(gt, cams, gb, PerturbConfig(seed=3))
        labels = mvs_labels(mesh.without_texture(), gb, sv.images, cameras=cams).labels
        atlas = uv_atlas(mesh.without_texture(), size=256)
        tex = bake_texture(mesh.without_texture(), atlas, cams, sv.images, gb, labels, size=256).texture
        runs.append((sv.images, labels, atlas.uv, tex))
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)
    other = synthesize_views(gt, cams, gb, PerturbConfig(seed=4)).images
    assert not np.array_equal(other, runs[0][0])
