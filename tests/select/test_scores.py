"""Stage II scores: mean shift against independent references, image scores against a direct
evaluation of the paper's formula, consistency, coverage, config, bad inputs."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from consistentex.errors import InputError
from consistentex.select.scores import (
    ColorModes,
    SelectConfig,
    compress_coverage,
    consistency_matrix,
    coverage_matrix,
    image_scores,
    outlier_views,
    pair_color_differences,
    selection_inputs,
    vertex_color_modes,
)


def _mixture(rng, n, V, outlier_frac=0.25, noise=0.03):
    base = rng.random((V, 3))
    colors = base[None] + noise * rng.standard_normal((n, V, 3))
    bad = rng.random((n, V)) < outlier_frac
    colors[bad] = rng.random((int(bad.sum()), 3))
    vis = rng.random((n, V)) < 0.8
    return colors, vis


def _reference_mode(X, h, max_iter=300):
    """Plain-python mean shift (flat kernel, seeds at every sample), written from the textbook
    procedure: climb, keep end points with their support, suppress weaker ones within h,
    nearest-mode assignment, largest cluster."""
    ends = []
    for x in X:
        mean = x.copy()
        for it in range(max_iter + 1):
            within = X[np.linalg.norm(X - mean, axis=1) <= h]
            if len(within) == 0:
                break
            new = within.mean(axis=0)
            done = np.linalg.norm(new - mean) <= 1e-3 * h
            mean = new
            if done:
                break
        if len(within):
            ends.append((len(within), tuple(mean)))
    ends.sort(reverse=True)
    centers = np.array([e[1] for e in ends])
    keep = []
    for c in centers:
        if all(np.linalg.norm(c - k) > h for k in keep):
            keep.append(c)
    keep = np.array(keep)
    lab = np.argmin(((X[:, None, :] - keep[None]) ** 2).sum(-1), axis=1)
    counts = np.bincount(lab, minlength=len(keep))
    k = int(np.argmax(counts))
    members = X[lab == k]
    sigma = np.sqrt(((members - keep[k]) ** 2).sum() / (3 * len(members)))
    return keep[k], int(counts[k]), sigma


def test_mean_shift_matches_python_reference():
    rng = np.random.default_rng(0)
    colors, vis = _mixture(rng, 16, 120)
    m = vertex_color_modes(colors, vis, 0.1, sigma_min=1e-9)
    for v in range(colors.shape[1]):
        X = colors[vis[:, v], v]
        if len(X) == 0:
            assert np.isnan(m.centers[v]).all() and m.cluster_size[v] == 0
            continue
        c, size, sig = _reference_mode(X, 0.1)
        np.testing.assert_allclose(m.centers[v], c, atol=1e-9)
        assert m.cluster_size[v] == size
        assert m.sigma[v] == pytest.approx(max(sig, 1e-9), abs=1e-9)
        assert m.n_visible[v] == len(X)


def test_mean_shift_matches_sklearn():
    cluster = pytest.importorskip("sklearn.cluster")
    rng = np.random.default_rng(1)
    colors, vis = _mixture(rng, 24, 150, outlier_frac=0.3)
    m = vertex_color_modes(colors, vis, 0.12)
    for v in range(colors.shape[1]):
        X = colors[vis[:, v], v]
        if len(X) == 0:
            continue
        ms = cluster.MeanShift(bandwidth=0.12).fit(X)
        counts = np.bincount(ms.labels_)
        k = int(np.argmax(counts))
        np.testing.assert_allclose(m.centers[v], ms.cluster_centers_[k], atol=1e-9)
        assert m.cluster_size[v] == counts[k]


def test_gaussian_kernel_finds_dominant_cluster():
    rng = np.random.default_rng(2)
    V = 50
    good = rng.uniform(0.2, 0.8, (V, 3))
    colors = np.concatenate(
        [good[None] + 0.01 * rng.standard_normal((10, V, 3)), np.tile([[[0.0, 0.0, 1.0]]], (4, V, 1))]
    )
    vis = np.ones(colors.shape[:2], bool)
    m = vertex_color_modes(colors, vis, 0.05, kernel="gaussian")
    np.testing.assert_allclose(m.centers, good, atol=0.02)
    assert (m.cluster_size == 10).all()


def test_sigma_floor_and_single_view():
    colors = np.full((3, 2, 3), 0.5, np.float32)
    vis = np.array([[True, True], [True, False], [True, False]])
    m = vertex_color_modes(colors, vis, 0.1, sigma_min=0.05)
    np.testing.assert_allclose(m.sigma, [0.05, 0.05])
    assert m.cluster_size.tolist() == [3, 1]


def _direct_scores(colors, vis, modes, t, log=False):
    """Loops over the formula: s'(I) = t-th percentile over I's visible vertices of p (or of
    log p, the shipped 'log' domain), min-max normalized so that the best view scores 0."""
    n, V = vis.shape
    sp = []
    for i in range(n):
        ps = []
        for v in range(V):
            if vis[i, v]:
                sig = modes.sigma[v]
                d2 = float(np.sum((colors[i, v] - modes.centers[v]) ** 2))
                ps.append((2 * np.pi) ** -1.5 / sig**3 * np.exp(-d2 / (2 * sig**2)))
        sp.append(np.percentile(np.log(ps) if log else ps, t))
    sp = np.array(sp)
    return (sp.max() - sp) / (sp.max() - sp.min())


def test_image_scores_formula():
    rng = np.random.default_rng(3)
    colors, vis = _mixture(rng, 8, 60, noise=0.05)
    modes = vertex_color_modes(colors, vis, 0.1)
    s = image_scores(colors, vis, modes)  # the shipped defaults: t = 20, log domain
    np.testing.assert_allclose(s, _direct_scores(colors, vis, modes, 20, log=True), rtol=1e-10, atol=1e-12)
    assert s.min() == 0.0 and s.max() == 1.0
    d = image_scores(colors, vis, modes, 20, domain="density")  # the paper verbatim
    np.testing.assert_allclose(d, _direct_scores(colors, vis, modes, 20), rtol=1e-10, atol=1e-12)


def test_image_scores_rank_corrupted_view_last():
    rng = np.random.default_rng(4)
    V = 400
    gt = rng.random((V, 3))
    colors = gt[None] + 0.02 * rng.standard_normal((10, V, 3))
    colors[7, : V // 2] = rng.random((V // 2, 3))
    vis = np.ones((10, V), bool)
    s = image_scores(colors, vis, vertex_color_modes(colors, vis), 20)
    assert int(np.argmax(s)) == 7 and s[7] == 1.0


def test_image_scores_degenerate_cases():
    colors = np.full((3, 4, 3), 0.3)
    vis = np.ones((3, 4), bool)
    vis[2] = False  # a view that sees nothing
    modes = vertex_color_modes(colors, vis)
    s = image_scores(colors, vis, modes)
    assert s.tolist() == [0.0, 0.0, 1.0]
    with pytest.raises(InputError, match="none of the 3 views sees any vertex"):
        image_scores(colors, np.zeros((3, 4), bool), modes)
    with pytest.raises(InputError, match="percentile must be in"):
        image_scores(colors, vis, modes, 0)
    bad = ColorModes(np.zeros((5, 3)), np.ones(5), np.ones(5, np.int32), np.ones(5, np.int32))
    with pytest.raises(InputError, match="V = 4 vertices"):
        image_scores(colors, vis, bad)


def test_consistency_matrix_against_loops():
    rng = np.random.default_rng(5)
    n, V = 6, 80
    colors = rng.random((n, V, 3))
    vis = rng.random((n, V)) < 0.5
    vis[5] = False
    vis[5, :3] = True  # overlaps others on at most 3 vertices
    for metric in ("l2", "l1"):
        S = consistency_matrix(colors, vis, min_overlap=5, metric=metric, normalize="none")  # raw means
        for i in range(n):
            for j in range(n):
                both = vis[i] & vis[j]
                if i == j or both.sum() < 5:
                    assert S[i, j] == 0.0
                    continue
                d = colors[i, both] - colors[j, both]
                ref = np.linalg.norm(d, axis=1).mean() if metric == "l2" else np.abs(d).mean()
                assert S[i, j] == pytest.approx(ref, rel=1e-12)
        np.testing.assert_array_equal(S, S.T)
    sums, counts = pair_color_differences(colors, vis)
    assert counts[0, 1] == (vis[0] & vis[1]).sum() and counts[0, 0] == 0


def test_outlier_views_against_loops_and_flag_only_wholly_wrong_views():
    """m_i (median over overlapping views of the raw mean colour difference) against plain
    loops; two views of another texture are flagged, their neighbours and a view with a
    changed patch are not, and a view without overlap gets no flag."""
    rng = np.random.default_rng(11)
    n, V = 12, 300
    truth = rng.random((V, 3))
    colors = np.clip(truth[None] + 0.02 * rng.standard_normal((n, V, 3)), 0, 1)
    colors[[3, 8]] = rng.random((2, V, 3))  # another texture everywhere
    colors[5, :15] = rng.random((15, 3))  # wrong content on a small patch only (5 %)
    vis = rng.random((n, V)) < 0.7
    vis[11] = False
    vis[11, :5] = True  # overlaps nobody on min_overlap vertices
    flag, score = outlier_views(colors, vis, 6.0, min_overlap=20)
    m = np.zeros(n)
    for i in range(n):
        d = []
        for j in range(n):
            both = vis[i] & vis[j]
            if i != j and both.sum() >= 20:
                d.append(np.linalg.norm(colors[i, both] - colors[j, both], axis=1).mean())
        m[i] = np.median(d) if d else 0.0
    has = np.array([i != 11 for i in range(n)])
    med = np.median(m[has])
    spread = max(1.4826 * np.median(np.abs(m[has] - med)), 0.01)
    np.testing.assert_allclose(score[has], (m[has] - med) / spread, rtol=1e-9, atol=1e-12)
    assert score[11] == 0.0
    assert np.flatnonzero(flag).tolist() == [3, 8]
    # a floor on the spread: identical views flag nothing, and so do views with no overlap at all
    same = np.repeat(truth[None], 4, axis=0)
    assert not outlier_views(same, np.ones((4, V), bool), 6.0)[0].any()
    assert not outlier_views(colors, np.zeros((n, V), bool), 6.0)[0].any()


def test_coverage_matrix_and_compression():
    area = np.array([[10.0, 0.0, 5.0], [10.0, 10.0, np.nan], [1.0, 1.0, 1.0], [10, 10, 10]])
    cos = np.array([[0.9, 0.9, 0.1], [0.9, 0.9, np.nan], [0.9, 0.9, 0.9], [0.5, 0.5, 0.5]])
    C = coverage_matrix(area, cos, min_area_px=4.0, min_cos=0.3)
    assert C.tolist() == [[True, False, False], [True, True, False], [False] * 3, [True] * 3]
    rows = compress_coverage(C)
    assert rows.uncovered_faces.tolist() == [2]
    assert rows.rows.shape == (3, 3) and rows.face_counts.sum() == 3
    assert rows.face_to_row[2] == -1
    np.testing.assert_array_equal(rows.rows[rows.face_to_row[[0, 1, 3]]], C[[0, 1, 3]])
    # only {view 0} is minimal: covering it covers the other two rows
    assert rows.rows[rows.minimal].tolist() == [[True, False, False]]


def test_minimal_rows_equivalent_constraint():
    rng = np.random.default_rng(6)
    C = rng.random((300, 9)) < 0.3
    rows = compress_coverage(C)
    full, mini = rows.rows, rows.rows[rows.minimal]
    for code in range(1 << 9):
        z = np.array([(code >> i) & 1 for i in range(9)], bool)
        assert full[:, z].any(axis=1).all() == mini[:, z].any(axis=1).all()


def test_selection_inputs_shapes():
    rng = np.random.default_rng(7)
    colors, vis = _mixture(rng, 5, 40)
    s, S, C = selection_inputs(colors, vis, np.full((30, 5), 10.0), np.full((30, 5), 0.9))
    assert s.shape == (5,) and S.shape == (5, 5) and C.shape == (30, 5) and C.all()


def test_config_frozen_and_documented():
    cfg = SelectConfig()
    # the paper's t = 20 (SelectConfig.percentile documents the t = 10 measurement)
    assert cfg.percentile == 20 and cfg.solver == "SCS" and cfg.score_domain == "log"
    with pytest.raises(ValidationError):
        cfg.lam = 2.0
    with pytest.raises(ValidationError):
        SelectConfig(lam=-1)
    for name, f in SelectConfig.model_fields.items():
        assert f.description, name
    assert set(cfg.sdp_kwargs()) >= {"lam", "solver", "eps"}


@pytest.mark.parametrize(
    "colors, visible, match",
    [
        (np.zeros((2, 3)), np.ones((2, 3), bool), r"colors must be \(n_views, V, 3\)"),
        (np.zeros((2, 3, 3)), np.ones((2, 4), bool), r"visible must be \(n_views, V\) = \(2, 3\)"),
        (np.zeros((2, 3, 3)), np.ones((2, 3), int), "visible must be a bool array"),
        (np.zeros((0, 3, 3)), np.ones((0, 3), bool), "empty candidate set"),
        (np.full((2, 3, 3), np.nan), np.ones((2, 3), bool), "colors are NaN/inf"),
    ],
)
def test_bad_color_inputs(colors, visible, match):
    with pytest.raises(InputError, match=match):
        vertex_color_modes(colors, visible)
    with pytest.raises(InputError, match=match):
        consistency_matrix(colors, visible)


def test_bad_parameters():
    c, v = np.zeros((2, 3, 3)), np.ones((2, 3), bool)
    with pytest.raises(InputError, match="bandwidth must be > 0"):
        vertex_color_modes(c, v, 0.0)
    with pytest.raises(InputError, match="kernel must be"):
        vertex_color_modes(c, v, kernel="epanechnikov")
    with pytest.raises(InputError, match="min_overlap must be >= 1"):
        consistency_matrix(c, v, min_overlap=0)
    with pytest.raises(InputError, match="face_cos must have the shape"):
        coverage_matrix(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(InputError, match="coverage must be bool"):
        compress_coverage(np.full((3, 2), 0.5))
    # NaN colors where not visible are fine
    c2 = np.full((2, 3, 3), np.nan)
    c2[0] = 0.5
    m = vertex_color_modes(c2, np.array([[True] * 3, [False] * 3]))
    assert np.isfinite(m.centers).all()


def test_log_domain_scores_keep_ranking_and_spread():
    """The percentile commutes with log, so the order of s' is the same; but in the density
    domain one sharp view takes s_max and the rest crowd at 1, while log spreads them."""
    rng = np.random.default_rng(3)
    colors, vis = _mixture(rng, 8, 400, outlier_frac=0.0, noise=0.02)
    colors[1] += 0.08 * rng.standard_normal(colors[1].shape)  # one noisier view
    colors[2, :120] = rng.random((120, 3))  # one view with a changed region (30 %)
    modes = vertex_color_modes(colors, vis, 0.1)
    sd = image_scores(colors, vis, modes, 10, domain="density")
    sl = image_scores(colors, vis, modes, 10, domain="log")
    assert np.array_equal(np.argsort(sd, kind="stable")[-2:], np.argsort(sl, kind="stable")[-2:])
    assert sl[2] == 1.0 and sl[1] > np.median(sl)
    with pytest.raises(InputError, match="domain"):
        image_scores(colors, vis, modes, 10, domain="exp")


def test_consistency_minmax_normalization():
    rng = np.random.default_rng(4)
    colors, vis = _mixture(rng, 5, 200)
    raw = consistency_matrix(colors, vis, min_overlap=5, normalize="none")
    nrm = consistency_matrix(colors, vis, min_overlap=5, normalize="minmax")
    off = ~np.eye(5, dtype=bool)
    assert np.isclose(nrm[off].min(), 0) and np.isclose(nrm[off].max(), 1)
    assert np.array_equal(np.argsort(raw[off]), np.argsort(nrm[off]))
    assert np.allclose(nrm, nrm.T) and np.all(np.diag(nrm) == 0)


def test_coverage_relative_area():
    # face 0: best view 100 px; view 1 sees it at 20 px (< 25 %), view 2 at 30 px
    # face 1: tiny everywhere (2, 1 px): any view seeing it counts relative to its best
    area = np.array([[100.0, 20.0, 30.0], [2.0, 1.0, 0.0]])
    cos = np.full((2, 3), 0.9)
    C = coverage_matrix(area, cos, min_area_px=1.0, min_cos=0.3, rel_area=0.25)
    assert C.tolist() == [[True, False, True], [True, True, False]]
    assert coverage_matrix(area, cos, 4.0, 0.3, rel_area=0.0).tolist() == [[True, True, True], [False, False, False]]
    with pytest.raises(InputError, match="rel_area"):
        coverage_matrix(area, cos, rel_area=1.5)


def test_relax_coverage_drops_smallest_single_view_groups_first():
    from consistentex.select.scores import relax_coverage

    C = np.array([
        [1, 1, 0], [1, 1, 0], [0, 1, 1],  # shared faces, weight 10 each
        [0, 0, 1],  # a sliver only view 2 sees, weight 1
        [1, 0, 0],  # a large area only view 0 sees, weight 50
    ], dtype=bool)
    w = np.array([10.0, 10.0, 10.0, 1.0, 50.0])
    R = relax_coverage(C, w, 0.02)  # budget 1.62
    assert not R[3].any() and (R[[0, 1, 2, 4]] == C[[0, 1, 2, 4]]).all()
    assert (relax_coverage(C, w, 0.0) == C).all()
    with pytest.raises(InputError, match="slack"):
        relax_coverage(C, w, 1.0)


def test_function_defaults_are_the_config_defaults_that_ship():
    """Calling a Stage II function without a keyword gives what the product runs (SelectConfig)."""
    import inspect

    from consistentex.select import sdp
    from consistentex.select.config import SelectConfig
    from consistentex.select.stage import reliable_samples

    cfg = SelectConfig()

    def default(fn, name):
        return inspect.signature(fn).parameters[name].default

    pairs = [
        (sdp.select_views, "lam", cfg.lam), (sdp.greedy_select, "lam", cfg.lam), (sdp.brute_force_select, "lam", cfg.lam),
        (sdp.select_views, "solver", cfg.solver), (sdp.select_views, "formulation", cfg.formulation),
        (sdp.select_views, "eps", cfg.solver_eps), (sdp.select_views, "integral_tol", cfg.integral_tol),
        (sdp.select_views, "tie_tol", cfg.tie_tol), (sdp.select_views, "prune", cfg.prune),
        (sdp.select_views, "batch_integral", cfg.batch_integral), (sdp.greedy_select, "prune", cfg.prune),
        (image_scores, "percentile", cfg.percentile), (image_scores, "domain", cfg.score_domain),
        (consistency_matrix, "min_overlap", cfg.min_overlap), (consistency_matrix, "metric", cfg.consistency_metric),
        (consistency_matrix, "normalize", cfg.consistency_normalize),
        (coverage_matrix, "min_area_px", cfg.min_area_px), (coverage_matrix, "min_cos", cfg.min_cos),
        (coverage_matrix, "rel_area", cfg.coverage_rel_area),
        (vertex_color_modes, "bandwidth", cfg.bandwidth), (vertex_color_modes, "kernel", cfg.kernel),
        (vertex_color_modes, "sigma_min", cfg.sigma_min), (vertex_color_modes, "max_iter", cfg.max_iter),
        (reliable_samples, "min_cos", cfg.score_min_cos), (reliable_samples, "margin_px", cfg.silhouette_margin_px),
    ]
    wrong = [(fn.__name__, name, default(fn, name), want) for fn, name, want in pairs if default(fn, name) != want]
    assert not wrong, wrong
    assert cfg.lam == 0.25 and cfg.score_domain == "log"  # what ships (the tests below use these)


def test_shipped_log_domain_scores_rank_like_density_and_spread_out():
    """The shipped default (log domain) keeps the paper's ranking of the views and, unlike the
    density domain, does not collapse every view but one to the same score."""
    rng = np.random.default_rng(5)
    colors, vis = _mixture(rng, 6, 300)
    modes = vertex_color_modes(colors, vis)
    s_log = image_scores(colors, vis, modes)  # the defaults that ship
    s_den = image_scores(colors, vis, modes, domain="density")
    assert np.array_equal(s_log, image_scores(colors, vis, modes, 20.0, domain="log"))
    assert np.array_equal(np.argsort(s_log, kind="stable"), np.argsort(s_den, kind="stable"))
    assert s_log.min() == 0.0 and s_log.max() == 1.0
