"""Stage II selection: sequential SDP against the integer optimum (brute force) and the greedy
baseline, coverage, fixed views, corrupted candidates, bad inputs and solver failures."""

from __future__ import annotations

import warnings

import cvxpy as cp
import numpy as np
import pytest

from consistentex.errors import InputError, SolverError
from consistentex.select.config import LAM_DEFAULT
from consistentex.select.scores import consistency_matrix, coverage_matrix, image_scores, vertex_color_modes
from consistentex.select.sdp import (
    brute_force_select,
    greedy_select,
    recover_coverage,
    select_views,
    select_views_redundant,
    selection_objective,
)


def _sphere(k):
    i = np.arange(k) + 0.5
    phi = np.arccos(1 - 2 * i / k)
    th = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)


def _instance(n, rng, n_faces=200):
    """Faces on a sphere seen by cameras around it; random scores and consistency."""
    N = _sphere(n_faces)
    az = rng.uniform(0, 2 * np.pi, n)
    el = rng.uniform(-1.1, 1.1, n)
    D = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], 1)
    C = (N @ D.T) > 0.35
    s = rng.uniform(0, 1, n)
    ov = (C.T.astype(int) @ C.astype(int)) > 0
    A = rng.uniform(0, 0.4, (n, n))
    S = 0.5 * (A + A.T) * ov
    np.fill_diagonal(S, 0)
    return s, S, C


def _covers(C, idx):
    coverable = C.any(axis=1)
    return bool(C[coverable][:, list(idx)].any(axis=1).all())


@pytest.fixture(scope="module")
def instances():
    rng = np.random.default_rng(0)
    return [_instance(int(rng.integers(6, 11)), rng) for _ in range(20)]


@pytest.mark.parametrize("lam", [LAM_DEFAULT, 1.0])  # the value that ships, and a consistency-heavy one
def test_sdp_near_optimal_and_always_covers(instances, lam):
    gaps, ggaps = [], []
    for s, S, C in instances:
        opt = brute_force_select(s, S, C, lam)
        sdp = select_views(s, S, C) if lam == LAM_DEFAULT else select_views(s, S, C, lam)
        gr = greedy_select(s, S, C, lam, prune=False)
        assert _covers(C, sdp.indices) and _covers(C, opt.indices) and _covers(C, gr.indices)
        assert len(set(sdp.indices)) == len(sdp.indices)
        assert sdp.objective >= opt.objective - 1e-9
        assert sdp.objective == pytest.approx(selection_objective(s, S, lam, sdp.indices))
        # the first round's relaxation bounds the integer optimum from below
        assert sdp.lower_bound <= opt.objective + 1e-3
        gaps.append((sdp.objective - opt.objective) / opt.objective)
        ggaps.append((gr.objective - opt.objective) / opt.objective)
    assert np.mean(gaps) < 0.03
    assert np.mean(np.array(gaps) < 1e-9) >= 0.7
    assert np.mean(gaps) <= np.mean(ggaps)


def test_greedy_prune_not_worse(instances):
    for s, S, C in instances[:8]:
        a = greedy_select(s, S, C, 1.0)
        b = greedy_select(s, S, C, 1.0, prune=False)
        assert _covers(C, a.indices) and a.objective <= b.objective + 1e-12


def test_formulations_and_solvers_agree(instances):
    s, S, C = instances[3]
    red = select_views(s, S, C, 1.0, eps=1e-6)
    mask = select_views(s, S, C, 1.0, formulation="masked", eps=1e-6)
    cla = select_views(s, S, C, 1.0, solver="CLARABEL")
    assert red.relaxed_objectives[0] == pytest.approx(mask.relaxed_objectives[0], rel=1e-3)
    assert red.relaxed_objectives[0] == pytest.approx(cla.relaxed_objectives[0], rel=1e-3)
    assert set(red.indices) == set(mask.indices) == set(cla.indices)
    assert red.z_rounds.shape == (len(red.relaxed_objectives), len(s))
    assert len(red.timings["rounds"]) == len(red.statuses) == len(red.z_rounds)


def test_batch_integral_same_set(instances):
    for s, S, C in instances[:6]:
        a = select_views(s, S, C, 1.0, batch_integral=True)
        b = select_views(s, S, C, 1.0, batch_integral=False)
        assert len(b.z_rounds) >= len(a.z_rounds)
        assert a.objective == pytest.approx(b.objective, rel=1e-6)


def test_fixed_views_first_and_kept(instances):
    s, S, C = instances[0]
    worst = int(np.argmax(s))
    for fn in (select_views, greedy_select, brute_force_select):
        r = fn(s, S, C, 1.0, fixed=[worst])
        assert r.indices[0] == worst and _covers(C, r.indices)
    everything = list(range(len(s)))
    r = select_views(s, S, C, 1.0, fixed=everything)
    assert r.indices == tuple(everything) and len(r.z_rounds) == 0


def test_uncovered_faces_reported():
    C = np.array([[True, False], [False, False], [False, True], [False, False]])
    s = np.array([0.1, 0.2])
    r = select_views(s, np.zeros((2, 2)), C, 1.0)
    assert r.uncovered_faces.tolist() == [1, 3]
    assert sorted(r.indices) == [0, 1] and r.objective == pytest.approx(0.3)
    assert r.mask.tolist() == [True, True]


def test_consistency_steers_selection():
    # views 0, 1, 2 each cover everything; 0 is best alone; with two required faces,
    # views 1 and 2 are inconsistent with each other but not with 0
    C = np.array([[True, True, False], [True, False, True]])
    s = np.array([0.2, 0.0, 0.0])
    S = np.array([[0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]])
    assert sorted(select_views(s, S, C, 1.0).indices) == [0]
    assert sorted(select_views(s, S, C, 0.0).indices) == [1, 2]


def _simulate(n=12, V=1500, corrupted=(3, 8), seed=0):
    """Cameras on two rings around a textured sphere; views in ``corrupted`` have a region of
    changed content (another texture on a cap of about 40% of their visible vertices)."""
    rng = np.random.default_rng(seed)
    P = _sphere(V)
    az = 2 * np.pi * np.arange(n) / (n // 2)
    el = np.where(np.arange(n) < n // 2, -0.4, 0.4)
    az = az + 0.5 * (np.arange(n) >= n // 2) * (2 * np.pi / (n // 2))
    D = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], 1)
    gt = 0.5 + 0.35 * np.sin(np.stack([3 * P[:, 0], 4 * P[:, 1] + 1, 5 * P[:, 2] - 1], 1))
    vis = (P @ (2.5 * D).T).T > 1.0
    colors = gt[None] * rng.uniform(0.97, 1.03, (n, 1, 3)) + rng.normal(0, 0.02, (n, V, 3))
    for i in corrupted:
        cap = (P @ D[i]) > np.cos(np.deg2rad(38))
        colors[i, cap & vis[i]] = rng.random(3)
    cos = P @ D.T
    C = coverage_matrix(np.where(vis.T, 20.0, 0.0), cos, 4.0, 0.3)
    return np.clip(colors, 0, 1).astype(np.float32), vis, C


def test_corrupted_views_left_out():
    for seed in range(2):
        colors, vis, C = _simulate(seed=seed)
        modes = vertex_color_modes(colors, vis)
        s = image_scores(colors, vis, modes)  # the shipped defaults: log domain, minmax, lam
        S = consistency_matrix(colors, vis)
        r = select_views(s, S, C)
        assert _covers(C, r.indices)
        assert not ({3, 8} & set(r.indices)), r.indices


# ---------------------------------------------------------------------------------------------
# bad inputs


GOOD = (np.array([0.1, 0.5]), np.zeros((2, 2)), np.array([[True, False], [False, True]]))


@pytest.mark.parametrize("fn", [select_views, greedy_select, brute_force_select])
@pytest.mark.parametrize(
    "scores, consistency, coverage, kw, match",
    [
        (np.zeros(0), np.zeros((0, 0)), np.zeros((1, 0), bool), {}, r"empty candidate set: scores has shape \(0,\)"),
        (np.zeros((2, 1)), GOOD[1], GOOD[2], {}, r"scores must be a 1-D array \(n,\), got shape \(2, 1\)"),
        (np.array([np.nan, np.nan]), GOOD[1], GOOD[2], {}, r"all 2 candidate views have non-finite scores"),
        (np.array([0.1, np.inf]), GOOD[1], GOOD[2], {}, r"scores has 1 NaN/inf entries \(views \[1\]\)"),
        (GOOD[0], np.zeros((2, 3)), GOOD[2], {}, r"consistency must be \(n, n\) = \(2, 2\).*got shape \(2, 3\)"),
        (GOOD[0], np.array([[0, np.nan], [0, 0]]), GOOD[2], {}, "consistency has 1 NaN/inf entries"),
        (GOOD[0], GOOD[1], np.ones((3, 3), bool), {}, r"coverage must be \(faces, n\) with n = 2 columns"),
        (GOOD[0], GOOD[1], np.ones((0, 2), bool), {}, r"coverage has no rows \(0 faces\)"),
        (GOOD[0], GOOD[1], np.zeros((4, 2), bool), {}, "no candidate view covers any of the 4 faces"),
        (GOOD[0], GOOD[1], np.full((2, 2), 0.5), {}, "coverage must be bool"),
        (GOOD[0], GOOD[1], GOOD[2], {"lam": -1.0}, "lam must be a finite number >= 0, got -1.0"),
        (GOOD[0], GOOD[1], GOOD[2], {"fixed": [2]}, r"fixed indices must be in \[0, 2\), got \[2\]"),
        (GOOD[0], GOOD[1], GOOD[2], {"fixed": [0, 0]}, "fixed indices must be distinct"),
    ],
)
def test_bad_inputs(fn, scores, consistency, coverage, kw, match):
    kw = dict(kw)
    lam = kw.pop("lam", 1.0)
    with pytest.raises(InputError, match=match):
        fn(scores, consistency, coverage, lam, **kw)


def test_bad_solver_options():
    with pytest.raises(InputError, match=r"solver must be one of \('SCS', 'CLARABEL'\), got 'MOSEK'"):
        select_views(*GOOD, solver="MOSEK")
    with pytest.raises(InputError, match="formulation must be"):
        select_views(*GOOD, formulation="dense")
    with pytest.raises(InputError, match="n = 17 views is too many"):
        brute_force_select(np.zeros(17), np.zeros((17, 17)), np.ones((1, 17), bool))


def test_solver_exception_becomes_solver_error(monkeypatch):
    def boom(self, *a, **k):
        raise cp.error.SolverError("Solver 'SCS' failed. Try another solver\nlong detail")

    monkeypatch.setattr(cp.Problem, "solve", boom)
    with pytest.raises(SolverError, match=r"round 1: solver SCS failed \(SolverError: Solver 'SCS' failed") as ei:
        select_views(*GOOD)
    assert ei.value.__cause__ is None and ei.value.__suppress_context__
    assert "\n" not in str(ei.value)


def test_bad_status_becomes_solver_error(instances, monkeypatch):
    import consistentex.select.sdp as sdp

    # SCS stopped after 3 iterations reports 'optimal_inaccurate'
    monkeypatch.setattr(sdp, "_solver_kwargs", lambda solver, eps: dict(eps_abs=1e-12, eps_rel=1e-12, max_iters=3))
    s, S, C = instances[1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(SolverError, match=r"returned status 'optimal_inaccurate'; expected 'optimal'$"):
            select_views(s, S, C, 1.0, accept_inaccurate=False)


def test_max_rounds(instances):
    s, S, C = instances[0]
    full = select_views(s, S, C, 1.0, batch_integral=False)
    assert len(full.indices) > 1  # one round per selected view without batching
    with pytest.raises(SolverError, match="coverage not reached after max_rounds = 1"):
        select_views(s, S, C, 1.0, batch_integral=False, max_rounds=1)


# --------------------------------------------------------------------------------------------
# redundant covers (SelectConfig.redundancy)


def test_recover_coverage_rows_against_a_direct_count():
    rng = np.random.default_rng(3)
    C = rng.random((300, 9)) < 0.35
    chosen = [1, 4, 7]
    for k in (2, 3):
        R = recover_coverage(C, chosen, k)
        for f in range(C.shape[0]):
            have = sum(C[f, i] for i in chosen)
            want = [bool(C[f, i] and i not in chosen and have < k) for i in range(9)]
            assert R[f].tolist() == want


@pytest.mark.parametrize("r", [2, 3])
def test_redundant_cover_reaches_r_fold_coverage_and_keeps_the_first_cover(instances, r):
    for s, S, C in instances:
        one = select_views(s, S, C, LAM_DEFAULT)
        res = select_views_redundant(s, S, C, r, lam=LAM_DEFAULT)
        assert res.indices[: len(one.indices)] == one.indices  # earlier passes are never undone
        cnt = C[:, list(res.indices)].sum(axis=1)
        need = np.minimum(r, C.sum(axis=1))  # "where its candidates allow"
        assert (cnt >= need).all()
        # and no more views than needed: every view added after the first cover is the only
        # way some face reaches its count without it
        for i in res.indices[len(one.indices):]:
            rest = [j for j in res.indices if j != i]
            assert (C[:, rest].sum(axis=1) < need).any(), i


def test_each_redundant_pass_is_near_the_integer_optimum_of_its_own_problem(instances):
    """Pass 2 is the paper's program with the first cover fixed: the same brute-force check as
    the first pass (within the SDP's usual gap)."""
    gaps = []
    for s, S, C in instances:
        one = select_views(s, S, C, LAM_DEFAULT)
        C2 = recover_coverage(C, one.indices, 2)
        if not C2.any():
            continue
        two = select_views_redundant(s, S, C, 2, lam=LAM_DEFAULT)
        opt = brute_force_select(s, S, C2, LAM_DEFAULT, fixed=one.indices)
        assert two.objective >= opt.objective - 1e-6
        gaps.append(two.objective / opt.objective - 1)
    assert len(gaps) >= 10
    assert np.mean(gaps) < 0.05 and max(gaps) < 0.2, gaps


def test_redundancy_one_is_the_paper_and_slack_exempts_thin_faces(instances):
    s, S, C = instances[0]
    assert select_views_redundant(s, S, C, 1).indices == select_views(s, S, C).indices
    exact = select_views_redundant(s, S, C, 3)
    loose = select_views_redundant(s, S, C, 3, slack=0.2, face_weight=np.ones(C.shape[0]))
    assert set(select_views(s, S, C).indices) <= set(loose.indices)
    assert len(loose.indices) <= len(exact.indices)
    for bad in (0, 1.5, "2"):
        with pytest.raises(InputError, match="redundancy"):
            select_views_redundant(s, S, C, bad)
