import cv2
import numpy as np
import pytest

from consistentex.correspond import correspondence, face_visibility, overlap_fractions, vertex_observations
from consistentex.render import render_face_ids

from .conftest import brute_force_face_ids

pytestmark = pytest.mark.gl


def test_face_ids_match_brute_force_ray_cast(spot_render):
    mesh, cams, gb = spot_render
    for k in (0, 5, 24, 25):
        ref = brute_force_face_ids(mesh, cams[k], row_step=2)  # every other row: half the time
        got = gb.face_id[k][::2]
        assert ((ref >= 0) == (got >= 0)).mean() > 0.999
        # Disagreement only where a ray passes exactly through an edge shared by two faces.
        assert (ref == got).mean() > 0.998, k


def test_face_ids_not_blended_at_edges(spot_render):
    mesh, cams, gb = spot_render
    fid = gb.face_id
    assert fid.dtype == np.int32 and fid.min() == -1 and fid.max() < mesh.n_faces
    # Every decoded id's face really projects over that pixel: barycentrics inside the triangle.
    m = gb.mask
    # GL rasterizes in float32 and the ray test runs in float64: a few pixel centres on the
    # edges of sliver triangles fall a hair outside the face.
    b = gb.bary[m]
    assert ((b > -1e-3) & (b < 1 + 1e-3)).all(axis=1).mean() > 0.999
    assert b.min() > -0.1
    np.testing.assert_allclose(gb.bary[m].sum(-1), 1.0, atol=1e-5)


def test_depth_and_normals(spot_render):
    mesh, cams, gb = spot_render
    k = 3
    pts = gb.points(mesh, k)[gb.mask[k]]
    _, z = cams[k].project(pts)
    np.testing.assert_allclose(z, gb.depth[k][gb.mask[k]], rtol=1e-5)
    # Visible faces face the camera (single-sided closed mesh).
    to_cam = cams[k].center[None] - pts
    cos = np.einsum("ij,ij->i", gb.normal[k][gb.mask[k]], to_cam)
    assert (cos > 0).mean() > 0.99
    assert (gb.depth[k][~gb.mask[k]] == 0).all()


def test_correspondence_reprojects_clean_renders(spot):
    from consistentex.render import render_gbuffers
    from consistentex.rig import RigConfig, default_rig

    cams = default_rig(RigConfig(width=192, height=192))
    gb = render_gbuffers(spot, cams)
    frac = overlap_fractions(spot, gb, cams)
    pairs = [(i, j) for i in range(len(cams)) for j in range(len(cams)) if i != j and frac[i, j] > 0.5][:6]
    assert pairs
    for i, j in pairs:
        coords, ov = correspondence(spot, gb, cams, i, j)
        warped = cv2.remap(gb.albedo[j], coords[..., 0], coords[..., 1], cv2.INTER_LINEAR)
        # Bilinear lookups next to view j's silhouette blend in background: compare the interior.
        inner_j = cv2.erode(gb.mask[j].astype(np.uint8), np.ones((3, 3), np.uint8))
        inner = cv2.remap(inner_j, coords[..., 0], coords[..., 1], cv2.INTER_NEAREST) > 0
        sel = ov & inner
        assert sel.sum() > 0.8 * ov.sum()
        err = warped.astype(np.float64)[sel] - gb.albedo[i][sel]
        psnr = 10 * np.log10(255.0**2 / np.mean(err**2))
        assert psnr > 30.0, (i, j, psnr)
        assert (coords[~ov] == -1).all()


def test_correspondence_kernel_matches_surface_points_and_visible_in(spot_render):
    """The fused numba pass gives what its two numpy building blocks give, pair by pair."""
    from consistentex.correspond import visible_in
    from consistentex.render import surface_points

    mesh, cams, gb = spot_render
    H, W = gb.mask.shape[1:]
    n_pairs = 0
    for i, j in [(0, 1), (1, 0), (0, 5), (3, 24), (24, 25), (7, 2), (10, 11)]:
        m = gb.mask[i]
        pts = surface_points(mesh, gb.face_id[i][m], gb.bary[i][m])
        uv, vis = visible_in(pts, gb.normal[i][m].astype(np.float64), cams[j], gb.depth[j], gb.mask[j])
        ref = np.full((H, W, 2), -1.0, np.float32)
        ref[np.nonzero(m)[0][vis], np.nonzero(m)[1][vis]] = uv[vis]
        ref_ov = np.zeros((H, W), bool)
        ref_ov[m] = vis
        coords, ov = correspondence(mesh, gb, cams, i, j)
        # ties of the depth test or of the rounding may flip a pixel or two: none in practice
        assert (ov != ref_ov).sum() <= 2, (i, j)
        both = ov & ref_ov
        np.testing.assert_allclose(coords[both], ref[both], atol=1e-3)
        assert (coords[~ov] == -1).all()
        n_pairs += int(ref_ov.any())
    assert n_pairs >= 5


def test_face_visibility_and_vertex_observations(spot_render):
    mesh, cams, gb = spot_render
    fv = face_visibility(mesh, gb, cams)
    assert fv.area_px.shape == (mesh.n_faces, len(cams))
    np.testing.assert_array_equal(fv.area_px.sum(0), gb.mask.reshape(len(cams), -1).sum(1))
    assert fv.covered().any(axis=1).mean() > 0.95
    colors, vis = vertex_observations(mesh, gb, cams, gb.albedo)
    assert vis.any(0).mean() > 0.95
    # A vertex's colour is the same in the views that see it (clean renders): small spread.
    spread = np.array([colors[vis[:, v], v].std(0).max() for v in np.flatnonzero(vis.sum(0) >= 3)[:300]])
    assert np.median(spread) < 0.05


def test_render_sizes_must_match(spot):
    from consistentex.errors import RenderError
    from consistentex.rig import RigConfig, default_rig

    cams = default_rig(RigConfig(width=32, height=32))[:1] + default_rig(RigConfig(width=48, height=48))[:1]
    with pytest.raises(RenderError, match="one image size"):
        render_face_ids(spot, cams)


def test_renders_from_another_thread_then_this_one():
    """Each thread gets its own EGL context (a context is current on one thread at a time)."""
    import threading

    from consistentex.mesh import validate_mesh
    from consistentex.procedural import procedural_mesh
    from consistentex.render import render_face_ids
    from consistentex.rig import RigConfig, default_rig

    V, F = procedural_mesh("blob", subdivisions=2, seed=0)
    mesh = validate_mesh(V, F)
    cams = default_rig(RigConfig(width=40, height=40))[:2]
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("ids", render_face_ids(mesh, cams)))
    t.start()
    t.join()
    np.testing.assert_array_equal(out["ids"], render_face_ids(mesh, cams))
