"""Stage III a, colour adjustment: the B-spline lattice against scipy, the solver against
cvxpy/Clarabel, identity on consistent views, known illumination fields, constraints, errors."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.interpolate import BSpline

from consistentex.align.color import (ColorConfig, active_controls, adjust_colors, apply_color_controls, color_objective,
                                      color_problem, ffd_basis, ffd_matrix, solve_color_problem)
from consistentex.align.pairs import pair_mask, subset_gbuffers
from consistentex.correspond import correspondence
from consistentex.errors import ConfigError, InputError, SolverError
from consistentex.perturb import PerturbConfig, perturb_views

RING = list(range(8))  # the default rig's first ring (elevation -25 degrees), 45 degrees apart


@pytest.fixture(scope="module")
def ring(spot_render):
    """8 overlapping views of spot at 96 x 96: (mesh, cams, gb, clean images)."""
    mesh, cams, gb = spot_render
    return mesh, [cams[k] for k in RING], subset_gbuffers(gb, RING), gb.albedo[RING]


@pytest.fixture(scope="module")
def relit(ring):
    """The ring's clean views under known smooth illumination fields (no drift, no content change)."""
    mesh, cams, gb, clean = ring
    cfg = PerturbConfig(seed=3, content_severity=0.0, drift_px=0.0, illumination_severity=0.3)
    return perturb_views(clean, gb.mask, cfg).images


def _fit_rmse(images, clean, masks):
    """RMSE (0-255) to clean after one best global per-channel gain/offset over all views."""
    errs = []
    for c in range(3):
        a = images[..., c][masks].astype(float)
        b = clean[..., c][masks].astype(float)
        A = np.stack([a, np.ones_like(a)], 1)
        coef = np.linalg.lstsq(A, b, rcond=None)[0]
        errs.append(np.mean((A @ coef - b) ** 2))
    return float(np.sqrt(np.mean(errs)))


def _contrast(images, ref, masks):
    return np.array([images[v][masks[v]].astype(float).std() / ref[v][masks[v]].astype(float).std() for v in range(len(images))])


# --------------------------------------------------------------------------------------------
# the lattice


@pytest.mark.parametrize("size,L", [(96, 20), (37, 6), (512, 20)])
def test_basis_partition_of_unity_and_linear_reproduction(size, L):
    x = np.concatenate([np.linspace(0, size - 1, 997), np.arange(size, dtype=float)])
    idx, w = ffd_basis(x, size, L)
    assert (w >= 0).all() and idx.min() >= 0 and idx.max() < L
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    ctrl_pos = (np.arange(L) - 1) * (size - 1) / (L - 3)  # control m at pixel (m - 1) (size - 1) / (L - 3)
    np.testing.assert_allclose((w * ctrl_pos[idx]).sum(1), x, atol=1e-9)


@pytest.mark.parametrize("size,L", [(96, 20), (50, 7)])
def test_basis_matches_scipy_bspline(size, L):
    """Each control's weight is scipy's uniform cubic basis element on knots m-3 .. m+1 (lattice units)."""
    u = np.arange(size) * (L - 3) / (size - 1)
    ref = np.zeros((size, L))
    for m in range(L):
        b = BSpline.basis_element(np.arange(m - 3, m + 2, dtype=float), extrapolate=False)(u)
        ref[:, m] = np.nan_to_num(b)
    np.testing.assert_allclose(ffd_matrix(size, L), ref, atol=1e-12)


def test_active_controls_brute_force():
    rng = np.random.default_rng(0)
    H, W, L = 40, 53, 8
    masks = np.zeros((2, H, W), bool)
    masks[0, 5:12, 30:41] = True
    masks[1] = rng.random((H, W)) > 0.995
    got = active_controls(masks, L)
    hy, hx = (H - 1) / (L - 3), (W - 1) / (L - 3)
    for v in range(2):
        ys, xs = np.nonzero(masks[v])
        for r in range(L):
            for c in range(L):
                # control (r, c)'s support: the open box ((m - 3) h, (m + 1) h) on both axes
                inside = ((ys > (r - 3) * hy) & (ys < (r + 1) * hy) & (xs > (c - 3) * hx) & (xs < (c + 1) * hx)).any()
                assert got[v, r, c] == inside, (v, r, c)


# --------------------------------------------------------------------------------------------
# the QP against an independent solver


def _scipy_weights(pts, size, L):
    """(P, L) B-spline weights of positions from scipy's basis elements (independent of ffd_basis)."""
    u = np.clip(pts, 0, size - 1) * (L - 3) / (size - 1)
    out = np.zeros((len(pts), L))
    for m in range(L):
        out[:, m] = np.nan_to_num(BSpline.basis_element(np.arange(m - 3, m + 2, dtype=float), extrapolate=False)(u))
    return out


def test_fused_gradient_equals_the_sparse_matrix_products(ring, relit):
    """The one-pass gradient kernel against S^T (w * dR/dU) r with the operator's sparse S."""
    from consistentex.align.color import _Operator

    mesh, cams, gb, _ = ring
    views = [0, 1, 2]
    cfg = ColorConfig(L=6, stride=3)
    prob = color_problem(mesh, subset_gbuffers(gb, views), [cams[v] for v in views], relit[views], config=cfg)
    op = _Operator(prob, cfg)
    X = np.random.default_rng(1).uniform(0, 0.3, (3 * cfg.L * cfg.L, 6))
    N = op.N
    for const in (True, False):
        r = (2.0 * op.w) * (op.censored_residual(X) if const else op.residual(X, with_constant=False))
        Ri = np.hstack([-op.t_i * r, r - op.t_i * r])
        Rj = np.hstack([op.t_j * r, op.t_j * r - r])
        ref = op.S.T @ np.vstack([Ri, Rj]) + 2 * op.w_lap * (op.lap @ X) + 2 * op.w_fid * X
        ref[~op.active] = 0.0
        got = op.gradient(X) if const else op.hessian_vec(X)
        assert N > 100 and np.abs(ref).max() > 0
        np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("expand,bright", [(0.0, False), (0.5, False), (0.5, True)])
def test_solver_matches_cvxpy_clarabel(ring, relit, expand, bright):
    """The documented objective, rebuilt here from the samples with scipy's B-splines and solved by
    Clarabel: same optimum (objective rel. 1e-6) and same controls (1e-3) as our solver, with the
    paper's bounds c >= 0 and with the expanded ones c >= -expand; ``bright``: the views lit up
    until many samples clip, whose residuals count on one side only (censored)."""
    cp = pytest.importorskip("cvxpy")
    mesh, cams, gb, _ = ring
    views = [0, 1, 2]
    cfg = ColorConfig(L=6, stride=3, mu=2.0, mu1=0.05, tol=1e-10, max_iter=50000, expand=expand,
                      saturated=254 if bright else None)
    gbs = subset_gbuffers(gb, views)
    images = relit[views]
    if bright:  # one view brighter than the others, clipped at 255
        images = images.copy()
        images[1] = np.clip(images[1].astype(np.float64) * 1.8, 0, 255).astype(np.uint8)
    prob = color_problem(mesh, gbs, [cams[v] for v in views], images, config=cfg)
    side = prob.side if prob.side is not None else np.zeros((prob.n_samples, 3), np.int8)
    assert (side != 0).mean() > 0.05 if bright else True
    c0, c1, info = solve_color_problem(prob, cfg)
    assert info["converged"]
    # every path of the solver: bounds active at the unconstrained minimiser (c >= 0), none
    # active (CG alone), censored samples (FISTA alone)
    assert info["method"] == ("fista" if bright else "cg" if expand else "cg+fista"), info["method"]

    n, H, W = prob.shape
    L = cfg.L
    nc = n * L * L

    def rows(view, pts):  # (P, n L^2) sparse weights of points in their view's lattice
        wy, wx = _scipy_weights(pts[:, 1], H, L), _scipy_weights(pts[:, 0], W, L)
        dense = np.zeros((len(pts), nc))
        for k in range(len(pts)):
            dense[k, view[k] * L * L:(view[k] + 1) * L * L] = np.outer(wy[k], wx[k]).ravel()
        return sp.csr_matrix(dense)

    Bi, Bj = rows(prob.view_i, prob.p), rows(prob.view_j, prob.q)
    act = prob.active.reshape(-1)
    n_a = act.sum()
    wn = prob.weight / prob.weight.sum()
    # lattice Laplacian of the active controls as an incidence matrix: c^T L c = |D c|^2
    edges = []
    for v in range(n):
        for r in range(L):
            for c in range(L):
                a = v * L * L + r * L + c
                if c + 1 < L and act[a] and act[a + 1]:
                    edges.append((a, a + 1))
                if r + 1 < L and act[a] and act[a + L]:
                    edges.append((a, a + L))
    D = sp.csr_matrix((np.r_[np.ones(len(edges)), -np.ones(len(edges))],
                       (np.r_[np.arange(len(edges)), np.arange(len(edges))], np.r_[[e[0] for e in edges], [e[1] for e in edges]])),
                      shape=(len(edges), nc))
    total_ref, total_ours_at_ref = 0.0, 0.0
    ref_c = np.zeros((2, n, 3, L, L))
    for x in range(3):
        ti, tj = prob.t_i[:, x], prob.t_j[:, x]
        v0, v1 = cp.Variable(nc), cp.Variable(nc)
        # Î_i(p) - Î_j(q) with Î = t + (1 - t) B c1 - t B c0
        res = (ti - tj) + sp.diags(1 - ti) @ Bi @ v1 - sp.diags(ti) @ Bi @ v0 - sp.diags(1 - tj) @ Bj @ v1 + sp.diags(tj) @ Bj @ v0
        sd = side[:, x]  # 0: both signs count; 1: only res > 0; -1: only res < 0; 2: none
        data = (cp.sum(cp.multiply(wn * (sd == 0), cp.square(res))) + cp.sum(cp.multiply(wn * (sd == 1), cp.square(cp.pos(res))))
                + cp.sum(cp.multiply(wn * (sd == -1), cp.square(cp.neg(res)))))
        obj = (data
               + cfg.mu / n_a * (cp.sum_squares(D @ v0) + cp.sum_squares(D @ v1))
               + cfg.mu1 / n_a * (cp.sum_squares(v0) + cp.sum_squares(v1)))
        cons = [v0 >= -expand, v1 >= -expand, v0 + v1 <= 1, v0[~act] == 0, v1[~act] == 0]
        P = cp.Problem(cp.Minimize(obj), cons)
        P.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
        assert P.status == "optimal" or (bright and P.status == "optimal_inaccurate")  # the hinges: 1e-12 is hard
        total_ref += P.value
        ref_c[0, :, x] = v0.value.reshape(n, L, L)
        ref_c[1, :, x] = v1.value.reshape(n, L, L)
        # the same expression at our solution
        v0.value, v1.value = c0[:, x].reshape(-1), c1[:, x].reshape(-1)
        total_ours_at_ref += obj.value
    ours = color_objective(prob, c0, c1, cfg).sum()
    np.testing.assert_allclose(ours, total_ours_at_ref, rtol=1e-9)  # both implement the same objective
    np.testing.assert_allclose(ours, total_ref, rtol=1e-6)
    np.testing.assert_allclose(info["objective_after"], ours, rtol=1e-12)
    assert np.abs(c0 - ref_c[0]).max() < 1e-3 and np.abs(c1 - ref_c[1]).max() < 1e-3
    assert max(c0.max(), c1.max()) > 0.02  # a non-trivial solution was compared
    if expand:
        assert min(c0.min(), c1.min()) < -0.02  # ... that uses the expanded bounds
        assert min(c0.min(), c1.min()) >= -expand - 1e-12 and (c0 + c1).max() <= 1 + 1e-12


# --------------------------------------------------------------------------------------------
# behaviour


def test_consistent_views_stay_unchanged(ring):
    mesh, cams, gb, clean = ring
    res = adjust_colors(mesh, gb, cams, clean, config=ColorConfig(stride=2))
    diff = np.abs(res.images.astype(int) - clean.astype(int))
    assert diff.max() <= 2 and diff.mean() < 0.05
    assert res.residual_after <= res.residual_before + 0.02
    np.testing.assert_allclose(_contrast(res.images, clean, gb.mask), 1.0, atol=0.005)


@pytest.mark.parametrize("space", ["srgb", "linear"])
def test_known_illumination_fields_are_reduced(ring, relit, space):
    mesh, cams, gb, clean = ring
    res = adjust_colors(mesh, gb, cams, relit, config=ColorConfig(stride=2, color_space=space))
    m = gb.mask
    before, after = _fit_rmse(relit, clean, m), _fit_rmse(res.images, clean, m)
    assert after < 0.85 * before, (before, after)
    assert res.residual_after < 0.5 * res.residual_before
    assert res.converged
    # contrast kept: agreement costs some (with the paper's bounds the model can only compress);
    # measured on this case with the default expanded bounds: srgb 0.93-0.97 of the clean views'
    # std, linear 0.92-1.01 (the fields are gains in sRGB)
    floor = {"srgb": 0.8, "linear": 0.68}[space]
    ratio = _contrast(res.images, clean, m)
    assert ratio.min() > floor and ratio.max() < 1.05, ratio
    assert _contrast(res.images, relit, m).min() > floor - 0.05


@pytest.mark.parametrize("space", ["srgb", "linear"])
def test_expanded_bounds_come_closer_to_the_clean_views_than_the_papers(ring, relit, space):
    """The known fields are gains and offsets either way; the paper's bounds (expand=0) can undo
    a darkening only by pulling towards white. Measured: RMSE to the clean views (0-255) srgb
    13.59 -> 13.03, linear 15.33 -> 14.14 (19.10 before any adjustment); overlap residual
    8.23 -> 7.16 and 10.49 -> 8.94."""
    mesh, cams, gb, clean = ring
    m = gb.mask

    def run(expand):
        res = adjust_colors(mesh, gb, cams, relit, config=ColorConfig(stride=2, color_space=space, expand=expand))
        return np.sqrt(((res.images.astype(float) - clean) ** 2)[m].mean()), res.residual_after

    (paper, paper_res), (ours, ours_res) = run(0.0), run(ColorConfig().expand)
    assert ours < 0.97 * paper and ours_res < 0.9 * paper_res, (paper, ours, paper_res, ours_res)


def test_background_untouched_and_constraints(ring, relit):
    mesh, cams, gb, _ = ring
    user = np.ones_like(gb.mask)
    user[:, :, :40] = False  # only the right part of every view is "object"
    res = adjust_colors(mesh, gb, cams, relit, masks=user, config=ColorConfig(stride=2))
    fg = gb.mask & user
    assert np.array_equal(res.images[~fg], relit[~fg])
    assert (res.images[fg] != relit[fg]).any()
    L = ColorConfig().L
    assert res.c0.shape == res.c1.shape == (len(RING), 3, L, L)
    b = ColorConfig().expand
    assert min(res.c0.min(), res.c1.min()) >= -b - 1e-12 and (res.c0 + res.c1).max() <= 1 + 1e-12
    assert min(res.c0.min(), res.c1.min()) < 0  # the default's expanded bounds are used
    paper = adjust_colors(mesh, gb, cams, relit, masks=user, config=ColorConfig(stride=2, expand=0.0))
    assert paper.c0.min() >= 0 and paper.c1.min() >= 0 and (paper.c0 + paper.c1).max() <= 1 + 1e-12
    inactive = ~np.broadcast_to(res.active[:, None], res.c0.shape)
    assert inactive.any() and (res.c0[inactive] == 0).all() and (res.c1[inactive] == 0).all()
    np.testing.assert_array_equal(res.active, active_controls(fg, L))
    # reapplying the stored controls gives the same images
    np.testing.assert_array_equal(apply_color_controls(relit, fg, res.c0, res.c1, ColorConfig(),
                                                       global_affine=res.global_affine), res.images)
    assert res.residual_after < res.residual_before
    assert all(isinstance(p, tuple) and p[0] != p[1] for p in res.pairs) and set(res.seconds) >= {"setup", "solve", "total"}


def test_apply_known_controls():
    """Constant controls on a partition-of-unity lattice: a global affine map, exactly."""
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (2, 30, 40, 3), dtype=np.uint8)
    masks = np.ones((2, 30, 40), bool)
    masks[1, :5] = False
    cfg = ColorConfig(L=7)
    c0 = np.full((2, 3, 7, 7), 0.25)
    c1 = np.full((2, 3, 7, 7), 0.1)
    out = apply_color_controls(img, masks, c0, c1, cfg)
    expect = np.rint((0.1 + img / 255.0 * 0.65) * 255).astype(np.uint8)
    diff = np.abs(out[masks].astype(int) - expect[masks])
    assert diff.max() <= 1 and (diff > 0).mean() < 0.01  # only ties at .5 round differently
    np.testing.assert_array_equal(out[~masks], img[~masks])
    zero = np.zeros_like(c0)
    for space in ("srgb", "linear"):
        np.testing.assert_array_equal(apply_color_controls(img, masks, zero, zero, ColorConfig(L=7, color_space=space)), img)


@pytest.mark.parametrize("space", ["srgb", "linear"])
def test_apply_varying_controls_is_the_whole_image_formula(space):
    """Controls that vary over the lattice, masks of scattered pixels (one view empty, one a
    corner), with and without the global gain and offset: the bounding-box evaluation gives the
    formula evaluated on the whole image, ``B c1 + I (1 - B c0 - B c1)``, byte for byte."""
    from consistentex.align.color import _to_u8, _to_work

    rng = np.random.default_rng(7)
    n, H, W, L = 3, 37, 45, 6
    img = rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8)
    masks = rng.random((n, H, W)) < 0.3
    masks[1] = False
    masks[2] = False
    masks[2, 30:, 40:] = True
    c0, c1 = rng.normal(0, 0.2, (2, n, 3, L, L))
    cfg = ColorConfig(L=L, color_space=space)
    ga = np.array([[1.1, -0.02], [0.9, 0.05], [1.0, 0.0]])
    by, bx = ffd_matrix(H, L), ffd_matrix(W, L)
    for affine in (None, ga):
        expect = img.copy()
        for v in range(n):
            f0 = np.stack([by @ c0[v, c] @ bx.T for c in range(3)], axis=-1)
            f1 = np.stack([by @ c1[v, c] @ bx.T for c in range(3)], axis=-1)
            adj = f1 + _to_work(img[v], space) * (1.0 - f0 - f1)
            if affine is not None:
                adj = np.clip(adj * affine[:, 0] + affine[:, 1], 0.0, 1.0)
            expect[v][masks[v]] = _to_u8(adj[masks[v]], space)
        np.testing.assert_array_equal(apply_color_controls(img, masks, c0, c1, cfg, global_affine=affine), expect)


def test_samples_are_the_pair_masks_of_the_correspondence(ring, relit):
    """At stride 1 the samples of (i, j) are exactly pair_mask(correspondence(i, j)) and g(p)."""
    mesh, cams, gb, _ = ring
    cfg = ColorConfig(stride=1)
    prob = color_problem(mesh, gb, cams, relit, config=cfg)
    i, j = prob.pairs[0]
    coords, ov = correspondence(mesh, gb, cams, i, j)
    m = pair_mask(ov, coords, gb.mask[i], gb.mask[j], None, cfg.erode_px)
    sel = (prob.view_i == i) & (prob.view_j == j)
    got = np.zeros_like(m)
    got[prob.p[sel, 1].astype(int), prob.p[sel, 0].astype(int)] = True
    np.testing.assert_array_equal(got, m)
    np.testing.assert_allclose(prob.q[sel], coords[prob.p[sel, 1].astype(int), prob.p[sel, 0].astype(int)], atol=1e-4)


def test_focus_restricts_pair_terms(ring, relit):
    mesh, cams, gb, _ = ring
    cfg = ColorConfig(stride=2)
    full = color_problem(mesh, gb, cams, relit, config=cfg)
    (i, j), (k, l) = full.pairs[0], full.pairs[1]
    H, W = gb.mask.shape[1:]
    half = np.zeros((H, W), bool)
    half[:, : W // 2] = True
    prob = color_problem(mesh, gb, cams, relit, config=cfg, focus={(i, j): half, (k, l): np.zeros((H, W), bool)})
    assert (k, l) not in prob.pairs and (i, j) in prob.pairs
    sel = (prob.view_i == i) & (prob.view_j == j)
    assert (prob.p[sel, 0] < W // 2).all()
    full_sel = (full.view_i == i) & (full.view_j == j)
    assert 0 < sel.sum() < full_sel.sum()
    assert sel.sum() == (full.p[full_sel, 0] < W // 2).sum()
    # the other pairs keep their whole overlap
    other = (full.view_i == full.pairs[2][0]) & (full.view_j == full.pairs[2][1])
    assert ((prob.view_i == full.pairs[2][0]) & (prob.view_j == full.pairs[2][1])).sum() == other.sum()


def test_deterministic(ring, relit):
    mesh, cams, gb, _ = ring
    a = adjust_colors(mesh, gb, cams, relit, config=ColorConfig(stride=3))
    b = adjust_colors(mesh, gb, cams, relit, config=ColorConfig(stride=3))
    assert np.array_equal(a.images, b.images) and np.array_equal(a.c0, b.c0) and np.array_equal(a.c1, b.c1)


def test_a_warm_start_reaches_the_same_fit_in_fewer_iterations(ring, relit):
    """``start``: the fit of the same views with part of one view masked off, started from the
    fit without the mask (what the region cut does), against the same fit from zero."""
    mesh, cams, gb, _ = ring
    cfg = ColorConfig(stride=3, tol=1e-7)
    first = adjust_colors(mesh, gb, cams, relit, config=cfg)
    masks = gb.mask.copy()
    masks[0, :, : masks.shape[2] // 3] = False
    cold = adjust_colors(mesh, gb, cams, relit, masks=masks, config=cfg)
    warm = adjust_colors(mesh, gb, cams, relit, masks=masks, config=cfg, start=(first.c0, first.c1))
    assert warm.iterations < cold.iterations
    assert np.abs(warm.c0 - cold.c0).max() < 2e-3 and np.abs(warm.c1 - cold.c1).max() < 2e-3
    assert np.abs(warm.images.astype(int) - cold.images.astype(int)).max() <= 1


def test_a_fit_continued_from_a_start_is_the_reweighted_fit_in_one_solve(ring, relit):
    """``weights_at_start`` with ``rounds=0`` (the region cut's second fit): one solve with the
    Cauchy weights at the start gives the robust fit that a cold start reaches in 1 + 2 solves,
    in fewer iterations; without the start weights the one solve is the unweighted fit."""
    mesh, cams, gb, _ = ring
    cfg = ColorConfig(stride=3)
    first = adjust_colors(mesh, gb, cams, relit, config=cfg)
    masks = gb.mask.copy()
    masks[0, :, : masks.shape[2] // 3] = False
    cold = adjust_colors(mesh, gb, cams, relit, masks=masks, config=cfg)
    go_on = adjust_colors(mesh, gb, cams, relit, masks=masks, config=cfg, start=(first.c0, first.c1), rounds=0,
                          weights_at_start=True)
    plain = adjust_colors(mesh, gb, cams, relit, masks=masks, config=cfg, start=(first.c0, first.c1), rounds=0)
    assert go_on.iterations < cold.iterations
    near = lambda r: max(np.abs(r.c0 - cold.c0).max(), np.abs(r.c1 - cold.c1).max())  # noqa: E731
    assert near(go_on) < 5e-3 and near(go_on) < 0.5 * near(plain), (near(go_on), near(plain))
    assert np.abs(go_on.images.astype(int) - cold.images.astype(int)).max() <= 2


# --------------------------------------------------------------------------------------------
# errors


def test_bad_input(ring, relit):
    mesh, cams, gb, _ = ring
    with pytest.raises(InputError, match="at least 2 views"):
        adjust_colors(mesh, subset_gbuffers(gb, [0]), cams[:1], relit[:1])
    with pytest.raises(InputError, match="uint8"):
        adjust_colors(mesh, gb, cams, np.full(relit.shape, np.nan, np.float32))
    with pytest.raises(InputError, match="images must be"):
        adjust_colors(mesh, gb, cams, relit[:, :50])
    with pytest.raises(InputError, match="one camera per view"):
        adjust_colors(mesh, gb, cams[:-1], relit)
    with pytest.raises(InputError, match="masks"):
        adjust_colors(mesh, gb, cams, relit, masks=gb.mask[:, :10])
    with pytest.raises(InputError, match="no pair"):
        adjust_colors(mesh, gb, cams, relit, config=ColorConfig(min_overlap=1.0))
    with pytest.raises(InputError, match="focus keys"):
        adjust_colors(mesh, gb, cams, relit, focus={(0, 0): gb.mask[0]})
    with pytest.raises(InputError, match="focus"):
        adjust_colors(mesh, gb, cams, relit, focus={(0, 1): gb.mask[0, :10]})
    with pytest.raises(InputError, match="config"):
        adjust_colors(mesh, gb, cams, relit, config="fast")
    with pytest.raises(ConfigError, match="mu1"):
        ColorConfig(mu1=0.0)
    c = np.zeros((len(RING), 3, 20, 20))
    with pytest.raises(InputError, match="NaN"):
        apply_color_controls(relit, gb.mask, c + np.nan, c)
    with pytest.raises(InputError, match="c1 must be"):
        apply_color_controls(relit, gb.mask, c, c[:, :2])


def test_non_finite_controls_from_the_solver_are_a_solver_error(ring, relit, monkeypatch):
    """Controls without samples can come back NaN while the objective stays finite: adjust_colors
    says so (SolverError) instead of writing NaN-derived views."""
    import consistentex.align.color as color

    mesh, cams, gb, _ = ring
    solve = color.solve_color_problem

    def nan_controls(prob, config, x0=None):
        c0, c1, info = solve(prob, config, x0=x0)
        c0 = np.array(c0, np.float64)
        c0.flat[0] = np.nan
        return c0, c1, info

    monkeypatch.setattr(color, "solve_color_problem", nan_controls)
    with pytest.raises(SolverError, match="NaN or infinite"):
        adjust_colors(mesh, gb, cams, relit, config=ColorConfig(stride=2))


def test_config_fields_documented():
    for name, f in ColorConfig.model_fields.items():
        assert f.description, name
    assert ColorConfig().L == 20


def test_shared_affine_is_the_least_squares_map_and_keeps_agreement():
    """restore_global: one per-channel (gain, offset) for all views, the least-squares fit of the
    adjusted foregrounds onto the input ones (np.polyfit as the reference)."""
    from consistentex.align.color import shared_affine

    rng = np.random.default_rng(3)
    orig = rng.integers(0, 256, size=(3, 20, 20, 3), dtype=np.uint8)
    masks = rng.random((3, 20, 20)) < 0.6
    adj = np.clip(orig * 0.8 + 20 + rng.normal(0, 3, orig.shape), 0, 255).astype(np.uint8)
    ga = shared_affine(adj, orig, masks, "srgb")
    for c in range(3):
        want = np.polyfit(adj[masks][:, c] / 255.0, orig[masks][:, c] / 255.0, 1)
        np.testing.assert_allclose(ga[c], want, atol=1e-9)
    assert 1.15 < ga[0, 0] < 1.3  # undoes the 0.8 compression


def test_restore_global_undoes_the_shared_compression(ring, relit):
    mesh, cams, gb, clean = ring
    off = adjust_colors(mesh, gb, cams, relit, config=ColorConfig(restore_global=False))
    on = adjust_colors(mesh, gb, cams, relit, config=ColorConfig(restore_global=True))
    fg = gb.mask

    def rmse(x):
        return float(np.sqrt(((x[fg].astype(float) - clean[fg].astype(float)) ** 2).mean()))

    # without the shared map the consensus is darker and flatter than the clean views: further
    # from them than the input (measured here: 23.4 against 19.1); with it, closer than both
    assert rmse(on.images) < min(rmse(off.images), rmse(relit))
    np.testing.assert_array_equal(on.images[~fg], relit[~fg])
    assert on.residual_after < 0.6 * on.residual_before
    assert on.global_affine.shape == (3, 2) and np.all(on.global_affine[:, 0] > 1.0)  # undoes a compression
    assert np.allclose(off.global_affine, [[1, 0]] * 3)


def test_robust_rounds_keep_a_wrong_view_from_recolouring_the_others(ring):
    """One view of the ring with a channel swap over its whole object (a wrong view the
    selection kept): with plain least squares its neighbours move towards it; the Cauchy
    reweighting (robust_scale) keeps the consistent views near their clean colours."""
    mesh, cams, gb, clean = ring
    views = clean.copy()
    bad = 2
    views[bad] = np.where(gb.mask[bad][..., None], clean[bad][..., ::-1], clean[bad])
    good = [v for v in range(len(views)) if v != bad]

    def err(cfg):
        res = adjust_colors(mesh, gb, cams, views, config=cfg)
        return np.mean([np.abs(res.images[v].astype(float) - clean[v])[gb.mask[v]].mean() for v in good])

    plain = err(ColorConfig(stride=2, robust_scale=None))
    robust = err(ColorConfig(stride=2))
    assert robust < 0.8 * plain, (plain, robust)  # measured 2.49 -> 1.84 levels
