"""Stage IV: the per-face MRF terms, its TRW-S solve, and the focused overlaps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from consistentex.errors import InputError
from consistentex.render import GBuffers
from consistentex.stitch.graph import face_adjacency
from consistentex.stitch.labels import (
    StitchConfig,
    cut_faces,
    face_data_costs,
    focus_masks,
    seam_costs,
    stitch_labels,
    view_sharpness,
)
from consistentex.stitch.trws import mrf_energy

from ..conftest import nearest_hits

VIEWS = [0, 1, 2, 3, 8, 9]  # two rings' worth of neighbours around spot


@pytest.fixture(scope="module")
def six(spot_render):
    mesh, cams, gb = spot_render
    idx = np.array(VIEWS)
    sub = GBuffers(gb.face_id[idx], gb.bary[idx], gb.depth[idx], gb.normal[idx], gb.mask[idx], albedo=gb.albedo[idx])
    return mesh, [cams[i] for i in VIEWS], sub


def _corrupt(gb: GBuffers, view: int) -> tuple[np.ndarray, np.ndarray]:
    """Clean albedo views, with the colours of one view's object channel-swapped (known bad)."""
    images = gb.albedo.copy()
    images[view][gb.mask[view]] = images[view][gb.mask[view]][:, ::-1]
    return images, np.unique(gb.face_id[view][gb.mask[view]])


def test_consistent_views_cost_little_and_the_corrupted_view_costs_much(six):
    mesh, cams, gb = six
    images, bad_faces = _corrupt(gb, 2)
    cost, mean_color = face_data_costs(mesh, gb, cams, images, StitchConfig(quality_weight=0.0))
    assert cost.shape == (mesh.n_faces, len(cams)) and mean_color.shape == (mesh.n_faces, len(cams), 3)
    feas = np.isfinite(cost)
    # faces that view 2 and at least two clean views see: the swap makes view 2 the outlier
    many = feas[:, [0, 1, 3, 4, 5]].sum(1) >= 2
    f = bad_faces[many[bad_faces] & feas[bad_faces, 2]]
    swapped_differs = np.abs(mean_color[f, 2] - mean_color[f, 2][:, ::-1]).max(1) > 0.15
    f = f[swapped_differs]
    assert len(f) > 50
    clean_cost = np.where(feas[f][:, [0, 1, 3, 4, 5]], cost[f][:, [0, 1, 3, 4, 5]], np.nan)
    assert np.nanmedian(clean_cost) < 0.2
    assert np.median(cost[f, 2]) > 0.8


@pytest.mark.gl
def test_view_sharpness_ranks_known_blurred_views_below_the_sharp_ones(spot_render):
    """Known ground truth: half of spot's clean views blurred (Gaussian, sigma 2 px at 96 px)
    get a lower relative sharpness than every sharp view on average and than most of them each;
    unblurred views are near 1; the blurred ones raise the cost of phi_f by w_s * (1 - rho)."""
    import cv2

    mesh, cams, gb = spot_render
    clean = gb.albedo
    rho0 = view_sharpness(mesh, gb, cams, clean)
    assert rho0.shape == (len(cams),) and (rho0 > 0).all() and (rho0 <= 1).all()
    assert np.median(rho0) > 0.9
    blurred = np.arange(0, len(cams), 2)
    views = clean.copy()
    for k in blurred:
        views[k] = cv2.GaussianBlur(clean[k], (0, 0), 2.0)
    rho = view_sharpness(mesh, gb, cams, views)
    sharp = np.setdiff1d(np.arange(len(cams)), blurred)
    assert rho[blurred].mean() < rho[sharp].mean() - 0.15
    assert np.median(rho[blurred]) < np.quantile(rho[sharp], 0.1)
    np.testing.assert_array_equal(rho, view_sharpness(mesh, gb, cams, views))  # seeded
    c0, _ = face_data_costs(mesh, gb, cams, views, StitchConfig())
    c1, _ = face_data_costs(mesh, gb, cams, views, StitchConfig(sharpness_weight=2.0))
    fin = np.isfinite(c0)
    np.testing.assert_allclose((c1 - np.where(fin, c0, 0))[fin],
                               np.broadcast_to(2.0 * (1 - rho)[None], c0.shape)[fin], atol=1e-12)


def test_infeasible_where_a_view_does_not_see_the_face(six):
    mesh, cams, gb = six
    cost, _ = face_data_costs(mesh, gb, cams, gb.albedo)
    for k in range(len(cams)):
        owns = np.zeros(mesh.n_faces, bool)
        owns[gb.face_id[k][gb.mask[k]]] = True
        # a face no pixel of view k shows is seen only through the sub-pixel centroid test:
        # most of them must be infeasible, and none that view k's camera faces away from
        cen = mesh.unit_vertices[mesh.faces].mean(1)
        back = np.einsum("ij,ij->i", mesh.face_normals(), cams[k].center[None] - cen) < 0
        assert not np.isfinite(cost[back & ~owns, k]).any()


def _ray_cast_visible(mesh, cam, pts: np.ndarray, normals: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Independent visibility (no depth map): no triangle (all of them tested) meets the ray
    from the camera centre to each surface point ``pts (N, 3)`` more than ``tol`` before it, the
    point projects inside the image and ``normals (N, 3)`` face the camera. Returns ``(N,) bool``
    and the points' pixel positions ``(N, 2) float64``, projected by hand."""
    o = cam.center
    d = pts - o
    dist = np.linalg.norm(d, axis=1)
    first, _ = nearest_hits(mesh, o, d / dist[:, None], edge_eps=1e-9, chunk=128)
    xc = pts @ cam.R.T + cam.t
    x = cam.K[0, 0] * xc[:, 0] / xc[:, 2] + cam.K[0, 2]
    y = cam.K[1, 1] * xc[:, 1] / xc[:, 2] + cam.K[1, 2]
    inside = (x >= -0.5) & (x <= cam.width - 0.5) & (y >= -0.5) & (y <= cam.height - 0.5)
    facing = np.einsum("ij,ij->i", normals, o[None] - pts) > 0
    return (first >= dist - tol) & inside & facing, np.c_[x, y]


def test_seam_costs_against_ray_cast_and_scipy(six):
    """phi_ff'(a, b) for every pair of views on a sample of edges, recomputed without the code's
    helpers: colours by scipy's order-1 spline (not consistentex.sampling) at positions projected
    by hand, visibility by a brute-force ray cast (not the depth-map test).

    The code's depth-map test (nearest pixel's depth within DEPTH_TOLERANCE) is stricter than
    the ray cast on slanted surfaces at 96 px (the nearest pixel centre's depth is off by the
    slope), so per edge it may use fewer of the samples, or none (then phi falls back to the two
    faces' mean colours): phi must be the seam cost plus the mean colour difference over some
    non-empty subset of the samples the ray cast sees in both views, or that fallback.
    """
    from itertools import combinations

    from consistentex.tolerances import DEPTH_TOLERANCE

    mesh, cams, gb = six
    images, _ = _corrupt(gb, 2)
    cfg = StitchConfig()
    cost, mc = face_data_costs(mesh, gb, cams, images, cfg)
    pairs, edges = face_adjacency(mesh.faces, return_edges=True)
    phi, w = seam_costs(mesh, gb, cams, images, pairs, edges, mc, cfg)
    k = len(cams)
    assert phi.shape == (len(pairs), k, k) and np.allclose(phi, np.transpose(phi, (0, 2, 1)))
    assert np.all(np.diagonal(phi, axis1=1, axis2=2) == 0)
    assert np.all(phi[:, ~np.eye(k, dtype=bool)] >= cfg.seam_cost - 1e-12)
    L = np.linalg.norm(mesh.unit_vertices[edges[:, 0]] - mesh.unit_vertices[edges[:, 1]], axis=1)
    np.testing.assert_allclose(w, L / L.mean())
    sample = np.random.default_rng(0).choice(len(pairs), 400, replace=False)
    S = cfg.edge_samples
    ts = (np.arange(S) + 1) / (S + 1)
    u, v = mesh.unit_vertices[edges[sample, 0]], mesh.unit_vertices[edges[sample, 1]]
    pts = (u[:, None] * (1 - ts)[None, :, None] + v[:, None] * ts[None, :, None]).reshape(-1, 3)
    n = mesh.face_normals()[pairs[sample]].sum(1)
    n = np.repeat(n / np.linalg.norm(n, axis=1, keepdims=True), S, axis=0)
    vis, col = [], []
    for view in range(k):
        ok, xy = _ray_cast_visible(mesh, cams[view], pts, n, DEPTH_TOLERANCE)
        img = images[view].astype(np.float64) / 255
        # mode 'nearest' reads the border sample outside the image, as clipping the position does
        c = np.stack([ndimage.map_coordinates(img[..., ch], [xy[:, 1], xy[:, 0]], order=1, mode="nearest")
                      for ch in range(3)], -1)
        vis.append(ok.reshape(-1, S))
        col.append(c.reshape(-1, S, 3))
    subsets = [list(c) for r in range(1, S + 1) for c in combinations(range(S), r)]
    f0, f1 = pairs[sample, 0], pairs[sample, 1]
    subset, fallback, compared = 0, 0, 0
    for a in range(k):
        for b in range(a + 1, k):
            both = vis[a] & vis[b]
            diff = np.abs(col[a] - col[b]).mean(-1)  # (edges, S)
            fb = 0.5 * (np.abs(mc[f0, a] - mc[f0, b]).mean(-1) + np.abs(mc[f1, a] - mc[f1, b]).mean(-1))
            for e in np.flatnonzero(both.any(1)):
                got = phi[sample[e], a, b] - cfg.seam_cost
                compared += 1
                if min(abs(got - diff[e, sub].mean()) for sub in subsets if both[e, sub].all()) < 1e-5:
                    subset += 1
                elif abs(got - fb[e]) < 1e-5:
                    fallback += 1
    assert compared > 1000
    # a few samples the depth test accepts and the ray cast does not (occlusion boundaries);
    # measured: 794 of 1157 by a subset, 361 by the fallback, 2 by neither
    assert (subset + fallback) / compared > 0.98, (subset, fallback, compared)
    assert subset / compared > 0.6, (subset, fallback, compared)  # colours compared on most edges


def test_stitch_labels_avoids_the_corrupted_view_and_reports_its_energy(six):
    mesh, cams, gb = six
    images, bad_faces = _corrupt(gb, 2)
    cfg = StitchConfig()
    res = stitch_labels(mesh, gb, cams, images, cfg)
    lab = res.labels
    assert lab.shape == (mesh.n_faces,) and lab.dtype == np.int32
    feas = np.isfinite(res.data_cost)
    seen = feas.any(1)
    assert np.all(lab[~seen] == -1) and np.all(lab[seen] >= 0)
    assert np.all(feas[seen.nonzero()[0], lab[seen]])  # never an infeasible label
    # where clean views also see the face, view 2 (swapped colours) is (almost) never chosen
    alt = feas[:, [0, 1, 3, 4, 5]].any(1)
    assert np.mean(lab[bad_faces[alt[bad_faces]]] == 2) < 0.05
    # the reported energy is the energy of the labels, recomputed independently
    pairs, edges = face_adjacency(mesh.faces, return_edges=True)
    phi, w = seam_costs(mesh, gb, cams, images, pairs, edges, face_data_costs(mesh, gb, cams, images, cfg)[1], cfg)
    keep = seen[pairs].all(1)
    e = mrf_energy(np.where(np.isfinite(res.data_cost[seen]), res.data_cost[seen], np.inf),
                   np.searchsorted(np.flatnonzero(seen), pairs[keep]), phi[keep], lab[seen], cfg.smoothness * w[keep])
    assert res.energy == pytest.approx(e, rel=1e-6)
    assert res.lower_bound <= res.energy + 1e-6
    # a seam costs something: with a large smoothness there are fewer seams
    smooth = stitch_labels(mesh, gb, cams, images, StitchConfig(smoothness=20.0))
    def n_seams(l):
        a, b = l[pairs[:, 0]], l[pairs[:, 1]]
        return int(((a != b) & (a >= 0) & (b >= 0)).sum())
    assert n_seams(smooth.labels) < n_seams(lab)


def test_focus_masks_are_the_dilated_rendered_cut(six):
    mesh, cams, gb = six
    res = stitch_labels(mesh, gb, cams, gb.albedo)
    pairs = face_adjacency(mesh.faces)
    view_pairs = np.array([[0, 1], [0, 2], [1, 3], [4, 5]])
    fa, fb = focus_masks(gb, mesh.faces, res.labels, view_pairs, dilation_px=3)
    disk = np.hypot(*np.mgrid[-3:4, -3:4]) <= 3.0
    nonempty = 0
    for p, (a, b) in enumerate(view_pairs):
        cut = cut_faces(pairs, res.labels, a, b)
        # independently: faces labelled a with a neighbour labelled b, and the reverse
        la, lb = res.labels[pairs[:, 0]], res.labels[pairs[:, 1]]
        m = ((la == a) & (lb == b)) | ((la == b) & (lb == a))
        assert set(np.flatnonzero(cut)) == set(pairs[m].ravel())
        for got, v in ((fa[p], a), (fb[p], b)):
            ids = gb.face_id[v]
            ref = ndimage.binary_dilation((ids >= 0) & np.isin(ids, np.flatnonzero(cut)), structure=disk)
            np.testing.assert_array_equal(got, ref)
            nonempty += bool(got.any())
    assert nonempty >= 2
    with pytest.raises(InputError, match="labels"):
        focus_masks(gb, mesh.faces, res.labels[:-1], view_pairs)
    with pytest.raises(InputError, match="view pairs"):
        focus_masks(gb, mesh.faces, res.labels, [[0, 9]])
