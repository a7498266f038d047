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


def test_seam_costs_against_direct_sampling(six):
    """phi_ff'(a, b) recomputed for a few edges by projecting the edge points by hand."""
    from consistentex.correspond import visible_in
    from consistentex.sampling import bilinear as _bilinear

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
    rng = np.random.default_rng(0)
    checked = 0
    for e in rng.choice(len(pairs), 1500, replace=False):
        a, b = 0, 1
        u, v = mesh.unit_vertices[edges[e]]
        ts = (np.arange(cfg.edge_samples) + 1) / (cfg.edge_samples + 1)
        pts = u[None] * (1 - ts)[:, None] + v[None] * ts[:, None]
        n = mesh.face_normals()[pairs[e]].sum(0)
        n = np.repeat((n / np.linalg.norm(n))[None], len(pts), 0)
        ca, va = [], []
        for view in (a, b):
            uv, ok = visible_in(pts, n, cams[view], gb.depth[view], gb.mask[view])
            va.append(ok)
            ca.append(_bilinear(images[view].astype(np.float32) / 255, np.clip(uv[:, 0], 0, 95), np.clip(uv[:, 1], 0, 95)))
        both = va[0] & va[1]
        if not both.any():
            continue
        want = cfg.seam_cost + np.abs(ca[0] - ca[1]).mean(1)[both].mean()
        assert phi[e, a, b] == pytest.approx(want, abs=1e-5)
        checked += 1
    assert checked > 50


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
