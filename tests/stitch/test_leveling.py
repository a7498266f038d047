"""MVS-Texturing's global seam leveling."""

from __future__ import annotations

import numpy as np
import pytest

from consistentex.cameras import Camera, intrinsics, look_at
from consistentex.sampling import bilinear
from consistentex.errors import InputError
from consistentex.mesh import Mesh
from consistentex.stitch.graph import face_adjacency, seam_edges
from consistentex.stitch.leveling import LevelingConfig, seam_leveling


def _plane(n=8):
    """An n x n grid of quads (2 triangles each) in z = 0, spanning [-0.5, 0.5]^2."""
    xs = np.linspace(-0.5, 0.5, n + 1)
    X, Y = np.meshgrid(xs, xs)
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return Mesh(V, F)


def _two_views(offset=0.2, size=64):
    """Two identical cameras looking at the plane; view 1 = view 0 + offset."""
    K = intrinsics(size, size, 60.0)
    R, t = look_at(np.array([0.0, 0.0, 1.5]), np.zeros(3), up=(0.0, 1.0, 0.0))
    cams = [Camera(K, R, t, size, size), Camera(K, R, t, size, size)]
    yy, xx = np.mgrid[:size, :size]
    base = np.stack([0.3 + 0.2 * xx / size, 0.4 + 0.1 * yy / size, np.full(xx.shape, 0.5)], -1)
    views = np.stack([base, base + offset])
    return cams, np.round(views * 255).astype(np.uint8)


def test_constant_offset_between_two_halves_is_removed():
    mesh = _plane()
    cams, views = _two_views()
    centroid_x = mesh.vertices[mesh.faces].mean(axis=1)[:, 0]
    labels = (centroid_x > 0).astype(np.int32)
    res = seam_leveling(mesh, labels, cams, views)
    assert res.corner_offsets.shape == (mesh.n_faces, 3, 3) and res.corner_offsets.dtype == np.float32
    assert res.n_seam_constraints == 9  # the 9 vertices of the x = 0 column
    jump = 0.2 * 255 / 255
    assert res.seam_jump_before == pytest.approx(np.round(0.2 * 255) / 255, abs=2 / 255)
    assert res.seam_jump_after < 0.02 * jump
    # At the seam, the two copies of a vertex are pulled together, symmetrically.
    seam_v = np.flatnonzero(np.isclose(mesh.vertices[:, 0], 0.0))
    for v in seam_v:
        g0 = res.offsets[(res.copy_vertex == v) & (res.copy_label == 0)][0]
        g1 = res.offsets[(res.copy_vertex == v) & (res.copy_label == 1)][0]
        np.testing.assert_allclose(g0 - g1, jump, atol=0.01)
    # Offsets are smooth within a label: far from the seam they are smaller than at it.
    far0 = (res.copy_label == 0) & np.isclose(mesh.vertices[res.copy_vertex, 0], -0.5)
    near0 = (res.copy_label == 0) & np.isclose(mesh.vertices[res.copy_vertex, 0], 0.0)
    assert np.abs(res.offsets[far0]).mean() < np.abs(res.offsets[near0]).mean()


def test_single_label_and_unlabeled_faces_get_zero_offsets():
    mesh = _plane(4)
    cams, views = _two_views()
    labels = np.zeros(mesh.n_faces, np.int32)
    labels[:3] = -1
    res = seam_leveling(mesh, labels, cams, views)
    assert res.n_seam_constraints == 0
    np.testing.assert_allclose(res.corner_offsets, 0.0, atol=1e-6)
    with pytest.raises(InputError):
        seam_leveling(mesh, labels[:-1], cams, views)
    with pytest.raises(InputError):
        seam_leveling(mesh, np.full(mesh.n_faces, 2), cams, views)
    with pytest.raises(InputError):
        seam_leveling(mesh, labels, cams, views.astype(np.float32))


def _midpoint_jump(mesh, cams, views, labels, corner):
    """Independent check: colour difference across each seam edge at its midpoint, each side read
    from its face's view plus its offsets interpolated to the midpoint."""
    pairs, edges = face_adjacency(mesh.faces, return_edges=True)
    s = seam_edges(pairs, labels)
    p, e = pairs[s], edges[s]
    X = mesh.unit_vertices[e].mean(axis=1)
    H, W = views.shape[1:3]
    sides = []
    for side in (0, 1):
        f = p[:, side]
        lab = labels[f]
        off = sum(0.5 * corner[f, np.argmax(mesh.faces[f] == e[:, j:j + 1], axis=1)] for j in (0, 1))
        col = np.zeros((len(f), 3))
        for v in np.unique(lab):
            sel = lab == v
            uv, _ = cams[v].project(X[sel])
            col[sel] = bilinear(views[v].astype(np.float32) / 255, np.clip(uv[:, 0], 0, W - 1), np.clip(uv[:, 1], 0, H - 1))
        sides.append(col + off)
    return float(np.abs(sides[0] - sides[1]).mean())


@pytest.mark.gl
def test_leveling_reduces_seam_jumps_on_spot(spot):
    from consistentex.errors import RenderError
    from consistentex.render import render_gbuffers
    from consistentex.rig import RigConfig, default_rig
    from consistentex.stitch.mvs import MvsConfig, mvs_labels

    cams = default_rig(RigConfig(width=128, height=128))
    try:
        gb = render_gbuffers(spot, cams)
    except RenderError as exc:  # pragma: no cover
        pytest.skip(str(exc))
    views = gb.albedo.astype(np.float32)
    views[:6] *= 0.6
    views = np.clip(np.round(views), 0, 255).astype(np.uint8)
    labels = mvs_labels(spot, gb, views, MvsConfig(), cameras=cams).labels
    res = seam_leveling(spot, labels, cams, views, gb, LevelingConfig())
    assert res.seam_jump_after < 0.2 * res.seam_jump_before
    before = _midpoint_jump(spot, cams, views, labels, np.zeros_like(res.corner_offsets))
    after = _midpoint_jump(spot, cams, views, labels, res.corner_offsets)
    assert after < 0.6 * before
