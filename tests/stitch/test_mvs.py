"""MVS-Texturing baseline view selection: adjacency, data terms, photo-consistency check, MRF."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh

from consistentex.errors import InputError
from consistentex.mesh import Mesh
from consistentex.render import GBuffers
from consistentex.stitch.graph import face_adjacency, seam_edges
from consistentex.stitch.mvs import (
    MvsConfig,
    alpha_expansion_potts,
    best_view_labels,
    face_view_stats,
    icm_potts,
    mvs_data_terms,
    mvs_labels,
    photometric_outliers,
    potts_energy,
)


# ---------------------------------------------------------------- face adjacency

def _brute_adjacency(faces):
    out = set()
    sets = [set(f) for f in faces.tolist()]
    for a in range(len(faces)):
        for b in range(a + 1, len(faces)):
            if len(sets[a] & sets[b]) >= 2:
                out.add((a, b))
    return out


def test_face_adjacency_matches_brute_force_and_trimesh():
    ico = trimesh.creation.icosphere(subdivisions=2)
    faces = np.asarray(ico.faces)
    pairs, edges = face_adjacency(faces, return_edges=True)
    assert pairs.dtype == np.int64 and pairs.shape == (len(faces) * 3 // 2, 2)
    assert (pairs[:, 0] < pairs[:, 1]).all()
    assert {tuple(p) for p in pairs.tolist()} == _brute_adjacency(faces)
    ref = {tuple(sorted(p)) for p in np.asarray(ico.face_adjacency).tolist()}
    assert {tuple(p) for p in pairs.tolist()} == ref
    # The returned edge is shared by both faces.
    for (a, b), (u, v) in zip(pairs[:50], edges[:50]):
        assert {u, v} <= set(faces[a]) & set(faces[b])


def test_face_adjacency_non_manifold_and_degenerate():
    faces = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [5, 6, 7], [2, 2, 1]])
    pairs = face_adjacency(faces)
    assert {tuple(p) for p in pairs.tolist()} == _brute_adjacency(faces)
    assert face_adjacency(np.zeros((0, 3), int)).shape == (0, 2)
    with pytest.raises(InputError):
        face_adjacency(np.zeros((3, 4), int))


def test_seam_edges_ignores_unlabeled_faces():
    pairs = np.array([[0, 1], [1, 2], [2, 3]])
    assert seam_edges(pairs, np.array([0, 1, 1, -1])).tolist() == [True, False, False]


# ---------------------------------------------------------------- data terms (synthetic G-buffers)

def _synthetic(n_views=2, H=32, W=32, seed=0):
    """A mesh of 4 faces whose id maps are blocks of pixels (geometry is irrelevant here)."""
    rng = np.random.default_rng(seed)
    V = rng.normal(size=(6, 3))
    F = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4], [3, 5, 4]])
    mesh = Mesh(V, F)
    fid = np.full((n_views, H, W), -1, dtype=np.int32)
    fid[:, 4:16, 4:16] = 0
    fid[:, 4:16, 16:28] = 1
    fid[:, 16:28, 4:28] = 2
    fid[1:, 16:28, 4:28] = -1  # face 2 only in view 0; face 3 never
    gb = GBuffers(fid, np.zeros(fid.shape + (3,), np.float32), np.zeros(fid.shape, np.float32),
                  np.zeros(fid.shape + (3,), np.float32), fid >= 0)
    return mesh, gb


def test_area_term_is_pixel_count():
    mesh, gb = _synthetic()
    views = np.full(gb.face_id.shape + (3,), 128, dtype=np.uint8)
    st = face_view_stats(mesh, gb, views, mode="area")
    for k in range(gb.n_views):
        counts = np.bincount(gb.face_id[k][gb.mask[k]], minlength=mesh.n_faces)
        np.testing.assert_array_equal(st.quality[:, k], counts)
    assert st.seen.tolist() == [[True, True], [True, True], [True, False], [False, False]]
    cost = mvs_data_terms(mesh, gb, views, mode="area")
    assert cost.dtype == np.float32 and cost.shape == (4, 2)
    assert np.isinf(cost[3]).all() and np.isinf(cost[2, 1])
    fin = np.isfinite(cost)
    assert (cost[fin] >= 0).all() and (cost[fin] <= 1).all()
    assert cost[2, 0] < cost[0, 0]  # the larger projection is the better view
    assert best_view_labels(cost).tolist() == [0, 0, 0, -1]


def test_gmi_higher_in_textured_than_flat_view():
    mesh, gb = _synthetic()
    H, W = gb.face_id.shape[1:]
    yy, xx = np.mgrid[:H, :W]
    checker = (((yy // 2 + xx // 2) % 2) * 200 + 20).astype(np.uint8)
    views = np.stack([np.repeat(checker[..., None], 3, 2), np.full((H, W, 3), 120, np.uint8)])
    st = face_view_stats(mesh, gb, views, mode="gmi")
    for f in (0, 1):
        assert st.quality[f, 0] > 10 * max(st.quality[f, 1], 1e-9)
    assert st.quality[:2, 1].max() == 0.0
    # The textured view wins the data term.
    cost = mvs_data_terms(mesh, gb, views, mode="gmi")
    assert (cost[:2, 0] < cost[:2, 1]).all()
    np.testing.assert_allclose(st.mean_color[0, 1], 120 / 255, atol=1e-6)


def test_data_terms_reject_bad_views():
    mesh, gb = _synthetic()
    with pytest.raises(InputError):
        mvs_data_terms(mesh, gb, np.zeros((2, 8, 8, 3), np.uint8))
    with pytest.raises(InputError):
        mvs_data_terms(mesh, gb, np.zeros(gb.face_id.shape + (3,), np.float32))
    with pytest.raises(InputError):
        mvs_data_terms(mesh, gb, np.zeros(gb.face_id.shape + (3,), np.uint8), mode="lum")


# ---------------------------------------------------------------- photo-consistency check

def _face_colors(n, k, rng, delta=0.3):
    C = np.full((1, n, 3), [0.6, 0.45, 0.55]) + rng.normal(0, 0.01, (1, n, 3))
    C[0, :k, 0] -= delta
    return C


def test_outliers_authors_constants_reject_two_of_24():
    rng = np.random.default_rng(1)
    C = _face_colors(24, 2, rng)
    removed, gauss = photometric_outliers(C, np.ones((1, 24), bool))
    assert np.flatnonzero(removed[0]).tolist() == [0, 1]
    assert (gauss[0, 2:] > 6e-3).all()


def test_outliers_six_views_two_off():
    """6 views, 2 strongly different. The authors' procedure starts from all views, and a sample's
    squared Mahalanobis distance is at most (N-1)^2/N = 4.2 < 10.2: it cannot reject anything. The
    median start (outlier_init='median') removes exactly those two."""
    rng = np.random.default_rng(2)
    C = _face_colors(6, 2, rng)
    seen = np.ones((1, 6), bool)
    assert not photometric_outliers(C, seen)[0].any()
    removed, _ = photometric_outliers(C, seen, init="median")
    assert np.flatnonzero(removed[0]).tolist() == [0, 1]


def test_outliers_consistent_and_few_views_untouched():
    rng = np.random.default_rng(3)
    C = np.concatenate([_face_colors(8, 0, rng), _face_colors(8, 3, rng)[:, :, :]], axis=0)
    seen = np.ones((2, 8), bool)
    seen[1, 3:] = False  # face 1: only 3 views, fewer than min_inliers
    for init in ("all", "median"):
        removed, _ = photometric_outliers(C, seen, init=init)
        assert not removed.any()


def test_outliers_vectorized_matches_per_face():
    rng = np.random.default_rng(4)
    F, n = 40, 16
    C = rng.uniform(0.2, 0.8, (F, 1, 3)) + rng.normal(0, 0.02, (F, n, 3))
    k = rng.integers(0, 3, F)
    for f in range(F):
        C[f, : k[f]] += 0.4
    seen = rng.random((F, n)) < 0.9
    for init in ("all", "median"):
        batch, _ = photometric_outliers(C, seen, init=init)
        single = np.concatenate([photometric_outliers(C[f:f + 1], seen[f:f + 1], init=init)[0] for f in range(F)])
        np.testing.assert_array_equal(batch, single)
        assert not (batch & ~seen).any()


# ---------------------------------------------------------------- MRF solver

def _brute_force(D, pairs, w):
    F, n = D.shape
    best = np.inf
    for lab in itertools.product(range(n), repeat=F):
        e = potts_energy(D, pairs, np.array(lab), w)
        best = min(best, e)
    return best


def test_alpha_expansion_vs_brute_force_tiny():
    rng = np.random.default_rng(5)
    ico = trimesh.creation.icosphere(subdivisions=1)
    all_pairs = face_adjacency(np.asarray(ico.faces))
    exact = 0
    trials = 12
    for t in range(trials):
        F = 7
        sub = all_pairs[(all_pairs < F).all(axis=1)]
        D = np.round(rng.uniform(0, 1, (F, 3)), 2)
        D[rng.random((F, 3)) < 0.15] = np.inf
        D[np.isinf(D).all(axis=1), 0] = 0.5
        w = float(rng.choice([0.1, 0.3, 0.6]))
        opt = _brute_force(D, sub, w)
        lab = alpha_expansion_potts(D, sub, w)
        e = potts_energy(D, sub, lab, w)
        assert np.isfinite(e)
        assert e <= 2 * opt + 1e-6  # the alpha-expansion bound for Potts
        exact += abs(e - opt) < 1e-6
    assert exact >= trials - 1


def test_alpha_expansion_no_worse_than_icm_on_larger_instance():
    rng = np.random.default_rng(6)
    faces = np.asarray(trimesh.creation.icosphere(subdivisions=3).faces)
    pairs = face_adjacency(faces)
    F, n = len(faces), 8
    D = rng.uniform(0, 1, (F, n))
    D[rng.random((F, n)) < 0.3] = np.inf
    D[np.isinf(D).all(axis=1), 0] = 1.0
    w = 0.4
    lab_ae = alpha_expansion_potts(D, pairs, w)
    lab_icm = icm_potts(D, pairs, w)
    lab_bv = best_view_labels(D)
    e_ae, e_icm, e_bv = (potts_energy(D, pairs, l, w) for l in (lab_ae, lab_icm, lab_bv))
    assert np.isfinite(e_ae)
    assert e_ae <= e_icm + 1e-6 <= e_bv + 1e-6
    assert e_ae < e_bv


def test_unseen_faces_get_minus_one():
    D = np.array([[0.1, np.inf], [np.inf, np.inf], [0.5, 0.2]])
    pairs = np.array([[0, 1], [1, 2], [0, 2]])
    lab = alpha_expansion_potts(D, pairs, 1.0)
    assert lab[1] == -1 and lab[0] == 0
    assert best_view_labels(D).tolist() == [0, -1, 1]
    assert icm_potts(D, pairs, 1.0)[1] == -1


# ---------------------------------------------------------------- spot, end to end

@pytest.fixture(scope="module")
def spot128(spot):
    from consistentex.errors import RenderError
    from consistentex.render import render_gbuffers
    from consistentex.rig import RigConfig, default_rig

    cams = default_rig(RigConfig(width=128, height=128))
    try:
        gb = render_gbuffers(spot, cams)
    except RenderError as exc:  # pragma: no cover - no headless GL here
        pytest.skip(str(exc))
    views = gb.albedo.astype(np.float32)
    views[:6] *= 0.6  # a global gain on six views
    return spot, cams, gb, np.clip(np.round(views), 0, 255).astype(np.uint8)


@pytest.mark.gl
def test_mvs_labels_far_fewer_seams_than_best_view(spot128):
    mesh, cams, gb, views = spot128
    res = mvs_labels(mesh, gb, views, MvsConfig(), cameras=cams)
    pairs = face_adjacency(mesh.faces)
    bv = best_view_labels(res.data_cost)
    n_mvs, n_bv = int(seam_edges(pairs, res.labels).sum()), int(seam_edges(pairs, bv).sum())
    assert n_mvs < 0.25 * n_bv
    assert res.labels.dtype == np.int32 and (res.labels >= 0).all()  # sub-pixel faces are seen too
    feas = np.isfinite(res.data_cost[np.arange(mesh.n_faces), res.labels])
    assert feas.all()
    assert res.energy < potts_energy(res.data_cost, pairs, bv, 1.0)
    # Median-started outlier removal (the default) rejects views; the dimmed views lose faces
    # against the authors' start from all views.
    rob = mvs_labels(mesh, gb, views, MvsConfig(outlier_init="median"), cameras=cams)
    auth = mvs_labels(mesh, gb, views, MvsConfig(outlier_init="all"), cameras=cams)
    assert rob.n_outliers_removed > 0
    assert np.isin(rob.labels, range(6)).mean() < np.isin(auth.labels, range(6)).mean()
