"""consistentex.consensus: the common part of the views' fields, against direct computations."""

import numpy as np
import pytest

from consistentex import consensus
from consistentex.correspond import visible_in
from consistentex.errors import InputError
from consistentex.render import surface_points


@pytest.fixture(scope="module")
def points(spot_render):
    mesh, cams, gb = spot_render
    k = 0
    m = gb.mask[k]
    pts = surface_points(mesh, gb.face_id[k], gb.bary[k])[m]
    return mesh, cams, gb, pts, mesh.face_normals()[gb.face_id[k][m]]


def _fields(gb, rng):
    n, H, W = gb.mask.shape
    gain = rng.uniform(0.7, 1.3, (n, 1, 1, 3)) * np.ones((n, H, W, 3))
    offset = rng.uniform(-0.05, 0.05, (n, 1, 1, 3)) * np.ones((n, H, W, 3))
    drift = rng.normal(0, 2, (n, H, W, 2))
    return gain.astype(np.float32), offset.astype(np.float32), drift.astype(np.float32)


def test_common_gain_and_offset_are_the_means_over_the_views_that_see_a_point(points):
    mesh, cams, gb, pts, nrm = points
    gain, offset, drift = _fields(gb, np.random.default_rng(0))
    subset = [0, 1, 2, 8, 16]
    g, o, _, seen = consensus.consensus_at(pts, nrm, cams, gb.depth, gb.mask, gain, offset, drift, subset)
    assert seen.mean() > 0.95  # view 0 is in the subset and sees every point it renders, up to the depth test
    vis = np.stack([visible_in(pts, None, cams[v], gb.depth[v], gb.mask[v])[1] for v in subset])
    want_g = np.stack([gain[v, 0, 0] for v in subset])  # constant fields: the mean of the seeing views' constants
    want_o = np.stack([offset[v, 0, 0] for v in subset])
    cnt = vis.sum(0)
    ok = cnt > 0
    np.testing.assert_allclose(g[ok], (vis.T @ want_g)[ok] / cnt[ok, None], rtol=1e-6)
    np.testing.assert_allclose(o[ok], (vis.T @ want_o)[ok] / cnt[ok, None], atol=1e-7)
    assert np.all(g[~seen] == 1) and np.all(o[~seen] == 0)


def test_common_drift_is_the_least_squares_tangent_shift_in_the_views_pixels(points):
    mesh, cams, gb, pts, nrm = points
    gain, offset, drift = _fields(gb, np.random.default_rng(1))
    sel = np.random.default_rng(2).choice(len(pts), 40, replace=False)
    P, n = pts[sel], nrm[sel]
    subset = [0, 1, 7, 8, 9]
    _, _, delta, seen = consensus.consensus_at(P, n, cams, gb.depth, gb.mask, gain, offset, drift, subset)
    eps = 1e-6
    for p in np.flatnonzero(seen):
        rows, rhs = [], []
        t1 = np.cross(n[p], [1.0, 0, 0] if abs(n[p, 0]) < 0.9 else [0, 1.0, 0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n[p], t1)
        for v in subset:
            uv, vis = visible_in(P[p:p + 1], None, cams[v], gb.depth[v], gb.mask[v])
            if not vis[0]:
                continue
            u0 = cams[v].project(P[p])[0]
            J = np.stack([(cams[v].project(P[p] + eps * t)[0] - u0) / eps for t in (t1, t2)], axis=1)
            rows.append(J)
            rhs.append(consensus._sample(drift[v], uv)[0])
        x = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]  # independent solve
        np.testing.assert_allclose(delta[p], x[0] * t1 + x[1] * t2, atol=2e-4 * max(1.0, np.abs(x).max()))
        assert abs(delta[p] @ n[p]) < 1e-9  # a tangent displacement


def test_one_view_gets_its_own_drift_back(points):
    mesh, cams, gb, pts, nrm = points
    gain, offset, drift = _fields(gb, np.random.default_rng(3))
    drift[:] = np.array([1.5, -0.75], np.float32)  # a uniform shift, pixels
    _, _, delta, seen = consensus.consensus_at(pts, nrm, cams, gb.depth, gb.mask, gain, offset, drift, [0])
    u0 = cams[0].project(pts[seen])[0]
    u1 = cams[0].project(pts[seen] + delta[seen])[0]
    np.testing.assert_allclose(np.median(u1 - u0, axis=0), [1.5, -0.75], atol=0.02)


def test_common_part_on_the_candidates_own_pixels_and_its_psnr(spot_render):
    """Evaluated from candidate 0 itself with only view 0: the common part is view 0's own fields,
    so relighting and shifting the clean render gives back (up to the fields' bilinear lookups and
    the linearized shift) the perturbed view 0 that perturb_views makes."""
    from consistentex.perturb import PerturbConfig, perturb_views
    from consistentex.render import albedo_of

    mesh, cams, gb = spot_render
    p = PerturbConfig(seed=3, content_severity=0.0, drift_px=1.0)
    clean = np.stack([albedo_of(mesh, gb.face_id[k], gb.bary[k], "texture") for k in range(1)])
    want = perturb_views(clean, gb.mask[:1], p).images
    from consistentex.render import GBuffers

    one = GBuffers(*(getattr(gb, k)[:1] for k in ("face_id", "bary", "depth", "normal", "mask")), albedo=None)
    cp = consensus.common_part(mesh, cams[:1], one, p, [0], cams[:1], one)
    got = consensus._relit(consensus._shifted(clean, cp.shift, 1, gb.mask[:1]), cp.gain, cp.offset)
    assert cp.seen.shape == gb.mask[:1].shape and cp.seen_fraction(gb.mask[:1]) > 0.95
    err = np.abs(got[0].astype(int) - want[0].astype(int))[gb.mask[0]]  # the whole object, silhouette included
    assert np.mean(err) < 0.5 and np.percentile(err, 99) <= 6, (np.mean(err), np.percentile(err, 99))
    r = consensus.consensus_psnr(clean, clean, gb.mask[:1], cp)
    assert set(r) == {"illumination", "drift", "both"} and r["both"] <= min(r["illumination"], r["drift"]) + 0.5
    # the score of the clean view with the common part is the PSNR of the perturbed view itself
    from consistentex.metrics import masked_psnr

    assert abs(r["both"] - masked_psnr(want, clean, gb.mask[:1])) < 0.3
    with pytest.raises(InputError, match="disagree"):
        consensus.consensus_psnr(clean, clean[:, :10], gb.mask[:1], cp)


def test_a_strided_common_part_scores_about_the_same(spot_render):
    from consistentex.perturb import PerturbConfig
    from consistentex.render import albedo_of

    mesh, cams, gb = spot_render
    p = PerturbConfig(seed=5, content_severity=0.0)
    truth = np.stack([albedo_of(mesh, gb.face_id[k], gb.bary[k], "texture") for k in (3, 11)])
    from consistentex.render import GBuffers

    ev = GBuffers(*(getattr(gb, k)[[3, 11]] for k in ("face_id", "bary", "depth", "normal", "mask")), albedo=None)
    views = [0, 1, 2, 8, 9, 10, 16, 17]
    full = consensus.common_part(mesh, cams, gb, p, views, [cams[3], cams[11]], ev)
    half = consensus.common_part(mesh, cams, gb, p, views, [cams[3], cams[11]], ev, stride=2)
    assert half.shift.shape == (2, 48, 48, 2) and half.stride == 2
    np.testing.assert_array_equal(half.gain, full.gain[:, ::2, ::2])  # the same points, subsampled
    b = consensus.consensus_psnr(truth, truth, ev.mask, half)
    from consistentex.metrics import masked_psnr

    # full resolution, scored on the grid only: the same number
    both = consensus._relit(consensus._shifted(truth, full.shift, 1, ev.mask), full.gain, full.offset)
    g = (slice(None), slice(None, None, 2), slice(None, None, 2))
    assert abs(masked_psnr(both[g], truth[g], ev.mask[g]) - b["both"]) < 1e-6
    a = consensus.consensus_psnr(truth, truth, ev.mask, full)
    for k in a:
        assert abs(a[k] - b[k]) < 1.5, (k, a[k], b[k])  # a quarter of the pixels of two 96-px views
    with pytest.raises(InputError, match="stride"):
        consensus.common_part(mesh, cams, gb, p, views, [cams[3]], ev, stride=0)
