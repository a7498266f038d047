"""Stage III c: the FFD lattice, the composed residual's Jacobian, recovery of a known drift."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from scipy.interpolate import BSpline

from consistentex.align.ffd import Lattice, basis, dense_displacement, evaluate, identity_controls, lattice_laplacian
from consistentex.align.pairs import PairFlow, drift_residual, subset_gbuffers
from consistentex.align.warp import (WarpConfig, _cell_ok, align_views, apply_deformation, assemble_view_block,
                                     composed_residual, flow_confidence, prepare_pair_terms, texture_strength)
from consistentex.correspond import correspondence
from consistentex.errors import InputError
from consistentex.perturb import PerturbConfig, apply_drift, drift_fields
from consistentex.procedural import solid_texture
from consistentex.render import GBuffers, albedo_of

VIEWS = [0, 1, 2]  # of the default 26-view rig: 0-1, 1-2 and 0-2 overlap


# ---------------------------------------------------------------------------------------------
# B-spline FFD


def test_identity_controls_give_identity_exactly():
    lat = Lattice(40, 96, 128)
    c0 = identity_controls(lat)
    rng = np.random.default_rng(0)
    xy = rng.uniform([-0.5, -0.5], [127.5, 95.5], size=(2000, 2))
    np.testing.assert_allclose(evaluate(lat, c0, xy), xy, rtol=0, atol=1e-10)
    assert np.array_equal(dense_displacement(lat, c0), np.zeros((96, 128, 2)))


def test_partition_of_unity_and_support():
    lat = Lattice(12, 50, 70)
    xy = np.random.default_rng(1).uniform([-0.5, -0.5], [69.5, 49.5], size=(3000, 2))
    base, w = basis(lat, xy)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    assert (w >= 0).all() and base.min() >= 0 and base.max() + 3 * lat.L + 3 < lat.L ** 2


def test_ffd_matches_scipy_bspline():
    """Independent reference: scipy's tensor-product cubic B-spline on the lattice coordinates."""
    L = 9
    lat = Lattice(L, 40, 60)
    rng = np.random.default_rng(2)
    c = identity_controls(lat) + rng.normal(0, 2.0, size=(2, L, L))
    xy = rng.uniform([0, 0], [59, 39], size=(80, 2))
    u, v = lat.to_lattice(xy)
    knots = np.arange(-2.0, L + 2.0)  # basis k centred at lattice coordinate k
    want = np.zeros((len(xy), 2))
    for n in range(len(xy)):
        by = np.array([BSpline(knots, np.eye(L)[k], 3)(v[n]) for k in range(L)])
        bx = np.array([BSpline(knots, np.eye(L)[k], 3)(u[n]) for k in range(L)])
        want[n] = [by @ c[0] @ bx, by @ c[1] @ bx]
    np.testing.assert_allclose(evaluate(lat, c, xy), want, atol=1e-9)
    dense = dense_displacement(lat, c)
    pix = np.array([[7, 3], [59, 39], [0, 0], [31, 22]])
    np.testing.assert_allclose(dense[pix[:, 1], pix[:, 0]] + pix, evaluate(lat, c, pix.astype(float)), atol=1e-9)


def test_lattice_laplacian_is_edge_sum():
    L = 5
    x = np.random.default_rng(3).normal(size=(L, L))
    want = ((x[:, 1:] - x[:, :-1]) ** 2).sum() + ((x[1:] - x[:-1]) ** 2).sum()
    assert np.isclose(x.ravel() @ (lattice_laplacian(L) @ x.ravel()), want)


# ---------------------------------------------------------------------------------------------
# fixtures: three views of spot at 96 x 96, view 1 drifted


@pytest.fixture(scope="module")
def triple(spot_render):
    mesh, cams, gb = spot_render
    g = subset_gbuffers(gb, VIEWS)
    g = GBuffers(g.face_id, g.bary, g.depth, g.normal, g.mask, albedo=gb.albedo[VIEWS])
    cs = [cams[v] for v in VIEWS]
    drift, _ = drift_fields(g.mask, PerturbConfig(drift_px=3.0, seed=1), views=[1])
    images = np.stack([apply_drift(g.albedo[k], drift[k], g.mask[k]) for k in range(3)])
    # a procedural material with hard edges: its pictures show misalignment clearly
    solid = np.stack([albedo_of(mesh, g.face_id[k], g.bary[k], lambda pts: solid_texture(pts, seed=3))
                      for k in range(3)])
    solid = np.stack([apply_drift(solid[k], drift[k], g.mask[k]) for k in range(3)])
    flows = {}
    for i, j in ((0, 1), (0, 2), (1, 2)):
        fij, vi = drift_residual(mesh, g, cs, i, j, drift[i], drift[j])
        fji, vj = drift_residual(mesh, g, cs, j, i, drift[j], drift[i])
        flows[(i, j)] = PairFlow(np.where(vi[..., None], fij, 0).astype(np.float32),
                                 np.where(vj[..., None], fji, 0).astype(np.float32), vi, vj, 0.0)
    return mesh, g, cs, images, drift, flows, solid


def _inverse_drift(d: np.ndarray) -> np.ndarray:
    """``D(p) - p`` with ``D(p) + d(D(p)) = p``: the deformation that undoes ``apply_drift``."""
    import cv2

    u = -d.copy()
    H, W = d.shape[:2]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    for _ in range(20):
        dd = cv2.remap(d, xx + u[..., 0], yy + u[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        u = -dd
    return u


def _lookup(a, xy):
    import cv2

    return cv2.remap(np.ascontiguousarray(a, np.float32), np.ascontiguousarray(xy[..., 0], np.float32),
                     np.ascontiguousarray(xy[..., 1], np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


# ---------------------------------------------------------------------------------------------
# Jacobian of the composed residual


def test_jacobian_matches_central_differences(triple):
    mesh, g, cs, _, _, flows, _ = triple
    L = 6
    lat = Lattice(L, 96, 96)
    c01, c10 = correspondence(mesh, g, cs, 0, 1), correspondence(mesh, g, cs, 1, 0)
    pf = flows[(0, 1)]
    t = prepare_pair_terms(0, 1, lat, pf.mask_i, pf.f_ij, c01, c10, None, 1.0, 1, 4.0)
    assert t.n > 100
    rng = np.random.default_rng(4)
    ctrl = rng.uniform(-0.7, 0.7, size=(2, 2, L, L))  # control displacements c - c^(0)
    r, _, ok = composed_residual(t, ctrl, L)
    assert ok.mean() > 0.9
    # central differences of r with respect to every control coordinate of both views
    eps = 1e-6
    J = np.zeros((t.n * 2, ctrl.size))
    for k in range(ctrl.size):
        e = np.zeros(ctrl.size)
        e[k] = eps
        rp, _, okp = composed_residual(t, ctrl + e.reshape(ctrl.shape), L)
        rm, _, okm = composed_residual(t, ctrl - e.reshape(ctrl.shape), L)
        ok &= okp & okm
        J[:, k] = ((rp - rm) / (2 * eps)).ravel()
    rows = np.repeat(ok, 2)
    W = np.repeat(np.where(ok, t.w, 0.0), 2)
    H_fd = J[rows].T @ (W[rows, None] * J[rows])
    g_fd = J[rows].T @ (W[rows] * r.ravel()[rows])
    # drop the terms the finite differences saw invalid, then assemble
    keep = ok
    from consistentex.align.warp import _terms

    t2 = _terms(0, 1, lat, t.p[keep], t.q[keep], t.f[keep], t.w[keep], t.gq[keep], (t.field, None, t.cell_ok), True,
               origin=t.origin)
    vb = assemble_view_block([t2], ctrl, L)
    m = 2 * L * L
    from consistentex.align.warp import _stencils_to_block

    H = np.zeros((2 * m, 2 * m))
    H[:m, :m] = _stencils_to_block(vb.stencils[0], L).toarray()
    H[m:, m:] = _stencils_to_block(vb.stencils[1], L).toarray()
    H[:m, m:] = vb.blocks[(0, 1)].toarray()
    assert (1, 0) not in vb.blocks  # the transpose of (0, 1), never stored
    H[m:, :m] = vb.blocks[(0, 1)].toarray().T
    grad = np.concatenate([vb.grad[0], vb.grad[1]])
    scale = np.abs(H_fd).max()
    np.testing.assert_allclose(H, H_fd, atol=1e-5 * scale)
    np.testing.assert_allclose(grad, g_fd, atol=1e-5 * np.abs(g_fd).max())
    assert np.isclose(vb.data, float((t.w[keep] * (r[keep] ** 2).sum(1)).sum()))


# ---------------------------------------------------------------------------------------------
# known drift


def test_recovers_known_drift_up_to_the_common_part(triple):
    mesh, g, cs, images, drift, flows, solid = triple
    res = align_views(mesh, g, cs, solid, flows=flows, config=WarpConfig(confidence="none"))
    assert res.residual_after < 0.2 * res.residual_before
    assert res.objective[-1] < 0.1 * res.objective[0]
    # truth (independent of the flows): view 1 undone by the inverse of its drift, views 0, 2
    # untouched. Up to the common (surface-consistent) part, the relative deformation of each
    # overlapping pair must match: D_1(p) - g_10(D_0(g_01(p))) against D1_true(p) - p.
    true1 = _inverse_drift(drift[1])
    for other in (0, 2):
        co, ov = correspondence(mesh, g, cs, 1, other)
        H, W = ov.shape
        grid = np.stack(np.meshgrid(np.arange(W), np.arange(H)), -1).astype(np.float32)
        back, _ = correspondence(mesh, g, cs, other, 1)
        y = co + _lookup(res.displacement[other], co)
        est = res.displacement[1] + grid - _lookup(back, y)
        sel = flows[tuple(sorted((1, other)))]
        sel = sel.mask_i if other > 1 else sel.mask_j  # view 1's mask of the pair
        err = np.hypot(*(est - true1)[sel].T).mean()
        before = np.hypot(*true1[sel].T).mean()
        assert before > 0.4
        assert err < 0.3 * before, (other, err, before)
    # the sign shows in the pictures too: warped views agree better through the geometry
    co, ov = correspondence(mesh, g, cs, 1, 0)
    m = flows[(0, 1)].mask_j
    diff = lambda im: np.abs(im[1].astype(float) - _lookup(im[0].astype(np.float32), co))[m].mean()  # noqa: E731
    assert diff(res.images) < 0.8 * diff(solid)


def test_zero_flows_give_identity(triple):
    mesh, g, cs, images, _, flows, _ = triple
    zero = {k: PairFlow(np.zeros_like(v.f_ij), np.zeros_like(v.f_ji), v.mask_i, v.mask_j, 0.0) for k, v in flows.items()}
    res = align_views(mesh, g, cs, images, flows=zero)
    assert np.array_equal(res.controls, np.stack([identity_controls(Lattice(40, 96, 96))] * 3))
    assert np.array_equal(res.displacement, np.zeros_like(res.displacement))
    assert np.array_equal(res.images, images) and np.array_equal(res.masks, g.mask)
    assert res.residual_before == 0.0 and res.residual_after == 0.0


def test_focus_narrows_the_terms(triple):
    mesh, g, cs, images, _, flows, _ = triple
    full = align_views(mesh, g, cs, images, flows=flows, config=WarpConfig(confidence="none", gn_iterations=1))
    none = {(a, b): np.zeros((96, 96), bool) for a in range(3) for b in range(3) if a != b}
    empty = align_views(mesh, g, cs, images, flows=flows, focus=none)
    assert empty.n_terms == 0 and np.array_equal(empty.displacement, np.zeros_like(empty.displacement))
    left = dict(none)
    left[(1, 0)] = np.zeros((96, 96), bool)
    left[(1, 0)][:, :48] = True
    part = align_views(mesh, g, cs, images, flows=flows, focus=left, config=WarpConfig(confidence="none", gn_iterations=1))
    assert 0 < part.n_terms < full.n_terms and part.pairs == [(1, 0)]


def test_prior_keeps_the_alignment_away_from_the_focus(triple):
    """warp.warm_start: iteration t >= 1 sees flows only in the focus; from the identity, the
    rest of a view relaxes back to its drifted place, from the prior it keeps the alignment."""
    mesh, g, cs, _, drift, flows, solid = triple
    cfg = WarpConfig(confidence="none")
    first = align_views(mesh, g, cs, solid, flows=flows, config=cfg)
    focus = {(a, b): np.zeros((96, 96), bool) for a in range(3) for b in range(3) if a != b}
    for key in focus:
        focus[key][:, 40:56] = True  # a vertical band: the "cut"
    cold = align_views(mesh, g, cs, solid, flows=flows, focus=focus, config=cfg)
    warm = align_views(mesh, g, cs, solid, flows=flows, focus=focus, config=cfg, prior=first.controls)
    away = g.mask[1].copy()
    away[:, 30:66] = False  # far from the band (the lattice spacing is ~2.5 px)
    dist = lambda r: np.hypot(*(r.displacement[1] - first.displacement[1])[away].T).mean()  # noqa: E731
    moved = np.hypot(*first.displacement[1][away].T).mean()
    assert moved > 0.3
    assert dist(warm) < 0.15 * moved < dist(cold), (dist(warm), dist(cold), moved)
    # views without terms stay exactly at the prior, and a bad prior is one line
    none = {k: np.zeros((96, 96), bool) for k in focus}
    idle = align_views(mesh, g, cs, solid, flows=flows, focus=none, config=cfg, prior=first.controls)
    assert np.array_equal(idle.controls, first.controls)
    with pytest.raises(InputError, match="prior controls"):
        align_views(mesh, g, cs, solid, flows=flows, config=cfg, prior=first.controls[:2])


def test_map_fn_and_determinism(triple):
    mesh, g, cs, images, _, flows, _ = triple
    cfg = WarpConfig(gn_iterations=2)
    a = align_views(mesh, g, cs, images, flows=flows, config=cfg)
    with ThreadPoolExecutor(2) as ex:
        b = align_views(mesh, g, cs, images, flows=flows, config=cfg, map_fn=ex.map)
    assert np.array_equal(a.controls, b.controls) and np.array_equal(a.images, b.images)


def test_splu_and_cg_agree(triple):
    mesh, g, cs, images, _, flows, _ = triple
    a = align_views(mesh, g, cs, images, flows=flows, config=WarpConfig(gn_iterations=1, cg_rtol=1e-10))
    b = align_views(mesh, g, cs, images, flows=flows, config=WarpConfig(gn_iterations=1, solver="splu"))
    np.testing.assert_allclose(a.controls, b.controls, atol=1e-6)


def test_the_stored_blocks_and_their_transposes_make_the_whole_matrix():
    """``_fold_lower`` then ``_solve``'s CG product and ``_global_matrix``: the matrix whose
    off-diagonal blocks are each stored block (a, b) plus the transpose of (b, a), built densely
    here, for pairs with blocks in both directions, in one, and a view with none."""
    import scipy.sparse as sps

    from consistentex.align.warp import _fold_lower, _global_matrix, _solve

    rng = np.random.default_rng(2)
    n, m = 4, 6

    def blk(sym=False):
        b = sps.random(m, m, density=0.4, random_state=rng).toarray()
        return sps.csr_matrix(b + b.T + 6 * np.eye(m) if sym else b)

    grid = [[None] * n for _ in range(n)]
    for v in range(n):
        grid[v][v] = blk(sym=True)
    grid[0][1], grid[1][0] = blk(), blk()  # both directions have terms
    grid[2][0] = blk()                      # one direction, below the diagonal
    grid[1][2] = blk()                      # one direction, above it; view 3 pairs with no one
    dense = np.zeros((n * m, n * m))
    for a in range(n):
        for b in range(n):
            if grid[a][b] is not None:
                dense[a * m:(a + 1) * m, b * m:(b + 1) * m] += grid[a][b].toarray()
                if a != b:
                    dense[b * m:(b + 1) * m, a * m:(a + 1) * m] += grid[a][b].toarray().T
    _fold_lower(grid)
    assert all(grid[a][c] is None for a in range(n) for c in range(a))
    np.testing.assert_allclose(_global_matrix(grid, n, m).toarray(), dense, atol=1e-12)
    rhs = rng.standard_normal(n * m)
    for solver in ("cg", "splu"):
        x = _solve(grid, rhs, n, m, WarpConfig(solver=solver, cg_rtol=1e-12, cg_maxiter=500), {}, {})
        np.testing.assert_allclose(dense @ x, rhs, atol=1e-8)


# ---------------------------------------------------------------------------------------------
# confidence


def test_confidence_forward_backward_and_texture(triple):
    mesh, g, cs, images, _, flows, _ = triple
    cfg = WarpConfig(confidence="fb")
    c01 = correspondence(mesh, g, cs, 0, 1)
    c10 = correspondence(mesh, g, cs, 1, 0)
    c01 = (*c01, _cell_ok(*c01, 4.0))
    c10 = (*c10, _cell_ok(*c10, 4.0))
    m0, m1 = flows[(0, 1)].mask_i, flows[(0, 1)].mask_j
    ys, xs = np.nonzero(m0)
    p = np.stack([xs, ys], -1).astype(float)
    zero = np.zeros((96, 96, 2), np.float32)
    w = flow_confidence(p, zero, zero, m1, c01, c10, None, cfg)
    assert np.median(w) > 0.99  # geometry alone round-trips
    shift = np.full((96, 96, 2), 3.0, np.float32)  # both flows +3 px: inconsistent by ~6 px
    assert np.median(flow_confidence(p, shift, shift, m1, c01, c10, None, cfg)) < 1e-3
    # texture: a flat view has no structure, a checkerboard plenty
    flat = np.full((96, 96, 3), 128, np.uint8)
    cb = (((np.indices((96, 96)) // 6).sum(0) % 2) * 200 + 20).astype(np.uint8)[..., None].repeat(3, -1)
    ones = np.ones((96, 96), bool)
    assert texture_strength(flat, ones, 3.0).max() == 0.0
    lam = texture_strength(cb, ones, 3.0)
    assert np.median(lam / (lam + WarpConfig().texture_tau)) > 0.9


def test_confidence_ignores_bad_flow_on_flat_views(triple):
    """Flat (texture-less) views: a wrong flow there must not deform them (confidence 'both')."""
    mesh, g, cs, _, _, flows, _ = triple
    flat = np.full((3, 96, 96, 3), 140, np.uint8)
    bad = {k: PairFlow(np.where(v.mask_i[..., None], [2.5, 0.0], 0).astype(np.float32),
                       np.where(v.mask_j[..., None], [-1.0, 1.0], 0).astype(np.float32), v.mask_i, v.mask_j, 0.0)
           for k, v in flows.items()}
    plain = align_views(mesh, g, cs, flat, flows=bad, config=WarpConfig(confidence="none"))
    weighted = align_views(mesh, g, cs, flat, flows=bad, config=WarpConfig(confidence="both"))
    assert np.abs(plain.displacement).max() > 1.0
    assert np.abs(weighted.displacement).max() < 0.05


# ---------------------------------------------------------------------------------------------
# apply and errors


def test_apply_deformation_translation():
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, size=(1, 40, 50, 3), dtype=np.uint8)
    cfg = WarpConfig(L=8)
    lat = Lattice(8, 40, 50)
    c = identity_controls(lat)[None].copy()
    c[:, 0] += 2.0  # D(p) = p + (2, 0): out(x, y) = in(x + 2, y)
    out, m, disp = apply_deformation(img, None, c, cfg)
    assert np.array_equal(out[0, :, :-2], img[0, :, 2:]) and m.all()
    np.testing.assert_allclose(disp[0], np.broadcast_to([2.0, 0.0], (40, 50, 2)), atol=1e-5)


def test_bad_input_raises_one_line(triple):
    mesh, g, cs, images, _, flows, _ = triple
    cases = [
        dict(images=images.astype(np.float32)),
        dict(images=images[:2]),
        dict(masks=np.ones((3, 96, 96), np.uint8)),
        dict(flows={(1, 0): flows[(0, 1)]}),
        dict(flows={(0, 1): object()}),
        dict(focus={(0, 1): np.ones((10, 10), bool)}),
        dict(focus={(0, 0): np.ones((96, 96), bool)}),
        dict(config="fast"),
    ]
    for kw in cases:
        args = dict(images=images, flows=flows)
        args.update(kw)
        with pytest.raises(InputError) as e:
            align_views(mesh, g, cs, **args)
        assert "\n" not in str(e.value)
    with pytest.raises(InputError):
        align_views(mesh, g, cs[:2], images, flows=flows)
    with pytest.raises(InputError) as e:
        WarpConfig(L=2)
    assert "\n" not in str(e.value)
    with pytest.raises(InputError):
        apply_deformation(images, None, np.zeros((3, 2, 5, 5)), WarpConfig())


# ---------------------------------------------------------------------------------------------
# the per-view blocks on a Dask cluster (tasks.blocks)


@pytest.mark.slow
def test_dask_view_blocks_equal_the_serial_assembly_and_send_each_views_terms_once(triple):
    """One Dask task per view and Gauss-Newton iteration on 2 worker processes: the same
    deformation as the builtin map, bit for bit (each block is computed by the same pure
    function), and each view's terms cross to the cluster once for all iterations."""
    from distributed import LocalCluster

    from consistentex.config import RuntimeConfig
    from consistentex.tasks.blocks import DaskViewBlocks, view_blocks

    mesh, g, cs, images, drift, flows, solid = triple
    cfg = WarpConfig(confidence="none", gn_iterations=3)
    ref = align_views(mesh, g, cs, solid, flows=flows, config=cfg)
    with view_blocks(RuntimeConfig(warp_blocks="serial")) as m:
        assert m is map
    with view_blocks(RuntimeConfig(warp_blocks="dask")) as m:
        assert m is map                                      # no cluster to run on: serial
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        with view_blocks(RuntimeConfig(warp_blocks="dask", dask_address=cl.scheduler_address)) as blocks:
            assert isinstance(blocks, DaskViewBlocks)
            got = align_views(mesh, g, cs, solid, flows=flows, config=cfg, map_fn=blocks)
    assert got.iterations == ref.iterations >= 2
    np.testing.assert_array_equal(got.displacement, ref.displacement)
    np.testing.assert_array_equal(got.images, ref.images)
    assert blocks.scattered == len(cs)


def test_support_entries_and_cell_ok_equal_their_numpy_definitions():
    """The pattern's entries (a marked table) are np.unique of the keys; the usable cells are
    the four-corner test written with numpy."""
    from consistentex.align.ffd import local_offsets
    from consistentex.align.warp_terms import _support_entries

    rng = np.random.default_rng(3)
    L = 12
    L2, off = L * L, local_offsets(L)
    bp = rng.integers(0, (L - 3) * L, 40)
    bq = rng.integers(0, (L - 3) * L, 40)
    keys = ((bp[:, None, None] + off[None, :, None]) * L2 + (bq[:, None, None] + off[None, None, :])).reshape(40, 256)
    ent, inv = np.unique(keys, return_inverse=True)
    got_ent, got_inv = _support_entries(bp, bq, off, L2)
    assert np.array_equal(got_ent, ent) and np.array_equal(got_inv, inv.reshape(40, 256))

    coords = rng.normal(0, 0.8, (30, 40, 2)).astype(np.float32) + np.stack(np.meshgrid(np.arange(40), np.arange(30)), -1)
    overlap = rng.random((30, 40)) > 0.2
    c = [coords[:-1, :-1], coords[:-1, 1:], coords[1:, :-1], coords[1:, 1:]]
    spread = np.maximum(np.maximum(c[0], c[1]), np.maximum(c[2], c[3])) - np.minimum(np.minimum(c[0], c[1]), np.minimum(c[2], c[3]))
    want = (overlap[:-1, :-1] & overlap[:-1, 1:] & overlap[1:, :-1] & overlap[1:, 1:]
            & (spread[..., 0] <= 4.0) & (spread[..., 1] <= 4.0))
    assert 0.1 < want.mean() < 0.9 and np.array_equal(_cell_ok(coords, overlap, 4.0), want)


def test_thread_view_blocks_equal_the_serial_assembly(triple, monkeypatch):
    """runtime.warp_blocks='threads' (the default) maps the blocks on a thread pool and solves to
    the same controls as 'serial' (builtin map)."""
    from consistentex.align.config import RuntimeConfig
    from consistentex.tasks import blocks

    mesh, g, cs, images, _, flows, _ = triple
    monkeypatch.setattr(blocks, "_cores", lambda: 2)
    outs = []
    for mode in ("serial", "threads"):
        with blocks.view_blocks(RuntimeConfig(warp_blocks=mode)) as m:
            assert (m is map) == (mode == "serial")
            outs.append(align_views(mesh, g, cs, images, flows=flows, config=WarpConfig(gn_iterations=2), map_fn=m).controls)
    assert np.array_equal(outs[0], outs[1])


def test_restricted_terms_are_the_terms_of_the_focus(triple):
    """restrict_terms(warp_terms(no focus), focus) are warp_terms(focus) sample for sample, and
    align_views solves to the same controls from either (what the alternation's warps at
    t >= 1 rely on when they reuse iteration 0's terms)."""
    from consistentex.align.warp import restrict_terms, warp_terms

    mesh, g, cs, images, _, flows, _ = triple
    rng = np.random.default_rng(7)
    H, W = g.mask.shape[1:]
    yy, xx = np.mgrid[0:H, 0:W]
    focus = {}
    for (i, j) in flows:  # a band across each overlap, different in the two directions
        focus[(i, j)] = np.abs(xx - rng.uniform(30, 60)) < 12
        focus[(j, i)] = np.abs(yy - rng.uniform(30, 60)) < 12
    cfg = WarpConfig(gn_iterations=2)
    direct = warp_terms(mesh, g, cs, images, flows=flows, focus=focus, config=cfg)
    restricted = restrict_terms(warp_terms(mesh, g, cs, images, flows=flows, config=cfg), focus)
    assert [len(ts) for ts in direct] == [len(ts) for ts in restricted] and sum(t.n for ts in direct for t in ts) > 50
    for ts_a, ts_b in zip(direct, restricted):
        for a, b in zip(ts_a, ts_b):
            assert (a.i, a.j) == (b.i, b.j)
            for k in ("p", "base_p", "A", "q", "base_q", "B", "f", "w", "gq", "field", "cell_ok", "origin"):
                assert np.array_equal(getattr(a, k), getattr(b, k)), k
    ref = align_views(mesh, g, cs, images, flows=flows, focus=focus, config=cfg)
    got = align_views(mesh, g, cs, images, focus=focus, config=cfg, terms=restricted)
    assert np.array_equal(ref.controls, got.controls) and np.array_equal(ref.images, got.images)


def test_composed_displacement_warps_as_the_two_warps_in_turn():
    """compose_displacement(c, d): one resampling through it equals resampling through d, then
    the result through c (a smooth image, where bilinear interpolation is nearly exact), and it
    equals c + d(p + c) at scattered points against scipy's map_coordinates."""
    from scipy.ndimage import map_coordinates

    from consistentex.align.warp import compose_displacement, warp_by_displacement

    H, W = 48, 64
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.stack([128 + 100 * np.sin(xx / 9.0) * np.cos(yy / 11.0), 128 + 90 * np.cos((xx + yy) / 13.0),
                    128 + 80 * np.sin(yy / 7.0)], -1).round().astype(np.uint8)[None]
    d = np.stack([1.5 * np.sin(yy / 10.0), -1.2 * np.cos(xx / 12.0)], -1).astype(np.float32)[None]
    c = np.stack([0.8 * np.cos(xx / 8.0), 0.6 * np.sin(yy / 9.0)], -1).astype(np.float32)[None]
    masks = np.ones((1, H, W), bool)
    once, _ = warp_by_displacement(img, masks, compose_displacement(c, d))
    first, _ = warp_by_displacement(img, masks, d)
    twice, _ = warp_by_displacement(first, masks, c)
    inner = (slice(4, -4), slice(4, -4))
    diff = np.abs(once[0][inner].astype(int) - twice[0][inner].astype(int))
    assert diff.mean() < 1.0 and diff.max() <= 6
    comp = compose_displacement(c, d)[0]
    ref = np.stack([map_coordinates(d[0][..., k].astype(np.float64), [yy + c[0][..., 1], xx + c[0][..., 0]], order=1,
                                    mode="nearest") for k in range(2)], -1) + c[0]
    np.testing.assert_allclose(comp[inner], ref[inner], atol=6e-3)  # cv2.remap weighs in 1/32 px steps
    # apply_deformation is warp_by_displacement through the FFD's dense field
    from consistentex.align.ffd import Lattice, dense_displacement, identity_controls

    ctrl = identity_controls(Lattice(8, H, W))[None] + 0.7
    cfg = WarpConfig(L=8)
    a_img, a_mask, a_disp = apply_deformation(img, masks, ctrl, cfg)
    b_img, b_mask = warp_by_displacement(img, masks, a_disp)
    np.testing.assert_array_equal(a_img, b_img) and np.testing.assert_array_equal(a_mask, b_mask)
