"""TRW-S (Stage IV MRF solver) against brute force, GCO alpha-expansion and hand-made cases."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from consistentex.errors import InputError
from consistentex.stitch.graph import face_adjacency
from consistentex.stitch.trws import TrwsResult, mrf_energy, trws


# ---------------------------------------------------------------- references and instances

def brute_force(unary, edges, pairwise, edge_weight=None):
    """(optimum, its labels) over all K^N labellings, vectorized; ``inf`` where infeasible."""
    U = np.asarray(unary, dtype=np.float64)
    N, K = U.shape
    labs = np.array(list(itertools.product(range(K), repeat=N)))
    e = U[np.arange(N)[None], labs].sum(axis=1)
    w = np.ones(len(edges)) if edge_weight is None else np.asarray(edge_weight)
    for i, (a, b) in enumerate(np.asarray(edges)):
        Pi = pairwise if pairwise.ndim == 2 else pairwise[i]
        e = e + w[i] * Pi[labs[:, a], labs[:, b]]
    j = int(np.argmin(e))
    return float(e[j]), labs[j]


def chain(n, rng):
    ed = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    return _shuffle(ed, n, rng)


def tree(n, rng):
    parent = [int(rng.integers(0, i)) for i in range(1, n)]
    ed = np.stack([np.arange(1, n), parent], axis=1)
    return _shuffle(ed, n, rng)


def star(n, rng):
    ed = np.stack([np.zeros(n - 1, int), np.arange(1, n)], axis=1)
    return _shuffle(ed, n, rng)


def _shuffle(ed, n, rng):
    """Relabel the nodes, flip some edges and permute their rows: no structure in the indices."""
    p = rng.permutation(n)
    ed = p[ed]
    flip = rng.random(len(ed)) < 0.5
    ed[flip] = ed[flip, ::-1]
    return ed[rng.permutation(len(ed))]


def cycle(n):
    return np.stack([np.arange(n), (np.arange(n) + 1) % n], axis=1)


def grid(r, c):
    idx = np.arange(r * c).reshape(r, c)
    return np.concatenate([np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1),
                           np.stack([idx[:-1].ravel(), idx[1:].ravel()], 1)])


def pairwise_of(kind, E, K, rng):
    """(pairwise, edge_weight) of one of the three kernels' kinds."""
    if kind == "per_edge":  # arbitrary: negative, asymmetric, no zero diagonal
        return rng.normal(size=(E, K, K)), None
    if kind == "shared":
        return rng.normal(size=(K, K)), rng.uniform(0.2, 2.0, E)
    return 1.0 - np.eye(K), rng.uniform(0.2, 1.5, E)  # Potts with weights


def smooth_costs(points, K, rng, noise=0.3):
    """(F, K) data costs in [0, 1 + noise]: K random smooth fields of the points plus noise."""
    p = (points - points.mean(0)) / np.abs(points - points.mean(0)).max()
    freq = rng.normal(size=(K, 4, 3)) * 3
    ph = rng.uniform(0, 2 * np.pi, (K, 4))
    D = np.stack([np.sin(p @ freq[k].T + ph[k]).mean(1) for k in range(K)], axis=1)
    return (D - D.min()) / (D.max() - D.min()) + noise * rng.random(D.shape)


# ---------------------------------------------------------------- exactness on trees

@pytest.mark.parametrize("kind", ["per_edge", "shared", "potts"])
@pytest.mark.parametrize("shape", [chain, tree, star])
@pytest.mark.parametrize("order", ["rcm", "index"])
def test_exact_on_trees(kind, shape, order):
    for seed in range(6):
        rng = np.random.default_rng(seed)
        N, K = 7, 3
        ed = shape(N, rng)
        U = rng.normal(size=(N, K))
        P, w = pairwise_of(kind, len(ed), K, rng)
        opt, _ = brute_force(U, ed, P, w)
        r = trws(U, ed, P, edge_weight=w, max_iterations=200, order=order)
        assert isinstance(r, TrwsResult) and r.labels.dtype == np.int32 and r.labels.shape == (N,)
        assert r.energy == pytest.approx(opt, abs=1e-9), (seed, r)
        assert r.energy == pytest.approx(mrf_energy(U, ed, P, r.labels, w), abs=1e-12)
        # The bound is tight on a tree and never above the optimum.
        assert opt - 1e-6 * (1 + abs(opt)) <= r.lower_bound <= opt + 1e-9
        assert r.converged and r.stop_reason == "gap"


# ---------------------------------------------------------------- loopy graphs

@pytest.mark.parametrize("kind", ["per_edge", "shared", "potts"])
@pytest.mark.parametrize("graph", ["cycle8", "grid3x3", "random7"])
def test_loopy_near_optimum_and_bound(kind, graph):
    exact, rel_excess = 0, []
    for seed in range(15):
        rng = np.random.default_rng(100 + seed)
        if graph == "cycle8":
            ed, N = cycle(8), 8
        elif graph == "grid3x3":
            ed, N = grid(3, 3), 9
        else:
            N = 7
            ed = np.array([(i, j) for i in range(N) for j in range(i + 1, N) if rng.random() < 0.6])
        K = 3
        U = rng.random((N, K)) * 2
        P, w = pairwise_of(kind, len(ed), K, rng)
        opt, _ = brute_force(U, ed, P, w)
        r = trws(U, ed, P, edge_weight=w, max_iterations=300)
        lb = np.array(r.lower_bounds)
        # Every bound is below the optimum (hence below every labelling) and they never decrease.
        assert (lb <= opt + 1e-9).all()
        assert (np.diff(lb) >= -1e-9 * (1 + np.abs(lb[1:]))).all()
        assert r.lower_bound == lb.max()
        # Every decoded labelling is feasible: its energy is at least the optimum.
        assert min(r.energies) >= opt - 1e-9 and r.energy == pytest.approx(min(r.energies))
        assert r.energy == pytest.approx(mrf_energy(U, ed, P, r.labels, w), abs=1e-12)
        exact += r.energy <= opt + 1e-9
        # Excess relative to the energy's spread (the sum of every term's range).
        Pw = (P if P.ndim == 3 else P[None]) * (1.0 if w is None else w[:, None, None])
        spread = np.ptp(U, axis=1).sum() + np.ptp(Pw.reshape(len(Pw), -1), axis=1).sum() * (len(ed) / len(Pw))
        rel_excess.append((r.energy - opt) / spread)
    # Measured (15 seeds each): cycles, grids and Potts always exact; general terms on the dense
    # random graph (frustrated) 12-13 of 15, the worst 6.2% of the spread above the optimum.
    assert exact >= 11, (exact, rel_excess)
    assert max(rel_excess) < 0.1, rel_excess


def test_lower_bound_below_every_labelling_larger_grid():
    """4x4 grid with 2 labels (65536 labellings): the bound is below each one's energy."""
    rng = np.random.default_rng(7)
    ed, N, K = grid(4, 4), 16, 2
    U = rng.normal(size=(N, K))
    P = rng.normal(size=(len(ed), K, K))
    r = trws(U, ed, P, max_iterations=100)
    opt, _ = brute_force(U, ed, P)
    assert max(r.lower_bounds) <= opt + 1e-9 <= r.energy + 1e-9


# ---------------------------------------------------------------- against alpha-expansion

def _mesh_instance(faces, vertices, K, seed, infeasible=0.0):
    rng = np.random.default_rng(seed)
    pairs = face_adjacency(faces)
    D = smooth_costs(vertices[faces].mean(1), K, rng)
    if infeasible:
        off = rng.random(D.shape) < infeasible
        off[np.arange(len(D)), rng.integers(0, K, len(D))] = False  # at least one feasible label
        D[off] = np.inf
    return pairs, D


@pytest.mark.parametrize("mesh_kind", ["spot", "procedural"])
@pytest.mark.parametrize("infeasible", [0.0, 0.3])
def test_potts_matches_alpha_expansion(mesh_kind, infeasible, request):
    from consistentex.stitch.mvs import alpha_expansion_potts, potts_energy

    if mesh_kind == "spot":
        m = request.getfixturevalue("spot")
        faces, verts = np.asarray(m.faces), np.asarray(m.vertices)
    else:
        from consistentex.procedural import procedural_mesh

        verts, faces = procedural_mesh("blob", 4, seed=3)
    K, weight = 8, 0.3
    pairs, D = _mesh_instance(faces, verts, K, seed=1, infeasible=infeasible)
    ae = alpha_expansion_potts(D, pairs, weight)
    e_ae = potts_energy(D, pairs, ae, weight)
    r = trws(D, pairs, 1.0 - np.eye(K), edge_weight=np.full(len(pairs), weight))
    assert np.isfinite(r.energy) and np.isfinite(D[np.arange(len(D)), r.labels]).all()
    assert r.energy == pytest.approx(potts_energy(D, pairs, r.labels, weight), rel=1e-12)
    assert r.energy <= 1.01 * e_ae, (r.energy, e_ae)
    # TRW-S's bound certifies alpha-expansion's labelling is within the measured gap too.
    assert r.lower_bound <= e_ae + 1e-9
    # Shared Potts matrix scaled by the weight, no edge_weight: the same problem.
    r2 = trws(D, pairs, weight * (1.0 - np.eye(K)), max_iterations=5)
    r3 = trws(D, pairs, 1.0 - np.eye(K), edge_weight=np.full(len(pairs), weight), max_iterations=5)
    assert r2.energies == pytest.approx(r3.energies, rel=1e-12)


def test_potts_fast_path_equals_general_path(spot):
    faces, verts = np.asarray(spot.faces), np.asarray(spot.vertices)
    K = 6
    pairs, D = _mesh_instance(faces, verts, K, seed=2, infeasible=0.2)
    w = np.random.default_rng(0).uniform(0.1, 0.6, len(pairs))
    potts = trws(D, pairs, 1.0 - np.eye(K), edge_weight=w, max_iterations=20)
    per_edge = trws(D, pairs, np.broadcast_to(1.0 - np.eye(K), (len(pairs), K, K)), edge_weight=w,
                    max_iterations=20)
    shared_general = trws(D, pairs, (1.0 - np.eye(K)) + 1e-300 * np.eye(K), edge_weight=w, max_iterations=20)
    for other in (per_edge, shared_general):
        assert other.energies == pytest.approx(potts.energies, rel=1e-9)
        assert other.lower_bounds == pytest.approx(potts.lower_bounds, rel=1e-9)


# ---------------------------------------------------------------- infeasible labels

def test_infeasible_labels_on_trees_exact():
    for seed in range(10):
        rng = np.random.default_rng(200 + seed)
        N, K = 8, 3
        ed = tree(N, rng)
        U = rng.normal(size=(N, K))
        U[rng.random((N, K)) < 0.4] = np.inf
        U[seed % N] = np.inf  # one node without any feasible label
        P = rng.normal(size=(len(ed), K, K)) * 3
        live = np.isfinite(U).any(axis=1)
        # Reference: brute force on the problem without the dead nodes and their edges.
        keep = live[ed].all(axis=1)
        remap = np.cumsum(live) - 1
        opt, _ = brute_force(U[live], remap[ed[keep]], P[keep])
        r = trws(U, ed, P, max_iterations=200)
        assert (r.labels[~live] == -1).all()
        assert np.isfinite(U[np.flatnonzero(live), r.labels[live]]).all()
        assert r.energy == pytest.approx(opt, abs=1e-9)
        assert r.energy == pytest.approx(mrf_energy(U, ed, P, r.labels), abs=1e-12)
        assert r.lower_bound <= opt + 1e-9


def test_infeasible_label_never_chosen_against_strong_neighbours():
    # Every neighbour wants label 0, and pulls node 0 towards it; node 0 cannot take it.
    N, K = 6, 3
    U = np.zeros((N, K))
    U[:, 1:] = 5.0
    U[0, 0] = np.inf
    ed = np.array([[0, i] for i in range(1, N)] + [[i, i + 1] for i in range(1, N - 1)])
    for weight, expect in ((1.0, 5.0 + 5 * 1.0), (1e6, 6 * 5.0)):  # 1e6: all move to label 1
        r = trws(U, ed, 1.0 - np.eye(K), edge_weight=np.full(len(ed), weight))
        assert r.labels[0] in (1, 2) and r.energy == pytest.approx(expect)
        assert r.energy == pytest.approx(brute_force(U, ed, 1.0 - np.eye(K), np.full(len(ed), weight))[0])
    # All nodes dead: every label -1, energy 0, nothing to solve.
    r = trws(np.full((3, 2), np.inf), np.array([[0, 1], [1, 2]]), np.zeros((2, 2)))
    assert (r.labels == -1).all() and r.energy == 0.0 and r.stop_reason == "trivial"


# ---------------------------------------------------------------- determinism, init, stopping

def test_deterministic(spot):
    faces, verts = np.asarray(spot.faces), np.asarray(spot.vertices)
    K = 5
    pairs, D = _mesh_instance(faces, verts, K, seed=3, infeasible=0.1)
    P = np.random.default_rng(4).random((len(pairs), K, K))
    a = trws(D, pairs, P, max_iterations=15)
    b = trws(D.copy(), pairs.copy(), P.copy(), max_iterations=15)
    assert np.array_equal(a.labels, b.labels)
    assert a.energies == b.energies and a.lower_bounds == b.lower_bounds and a.energy == b.energy


def test_init_is_never_worsened_and_repaired():
    # A frustrated grid where TRW-S alone is not exact (found by search over seeds).
    for seed in range(40):
        rng = np.random.default_rng(300 + seed)
        ed, N, K = grid(3, 3), 9, 3
        U = rng.random((N, K)) * 2
        P = rng.normal(size=(len(ed), K, K))
        opt, lab = brute_force(U, ed, P)
        plain = trws(U, ed, P, max_iterations=50)
        if plain.energy > opt + 1e-6:
            break
    else:  # pragma: no cover
        pytest.skip("no instance where TRW-S is inexact")
    r = trws(U, ed, P, max_iterations=50, init=lab)
    assert r.energy == pytest.approx(opt) and np.array_equal(r.labels, lab)
    # -1 or infeasible entries of init are replaced by a feasible label.
    U2 = U.copy()
    U2[0, 0] = np.inf
    init = np.zeros(N, dtype=int)
    init[1] = -1
    r = trws(U2, ed, P, max_iterations=3, init=init)
    assert (r.labels >= 0).all() and np.isfinite(r.energy)


def test_stopping_and_trivial_cases():
    rng = np.random.default_rng(5)
    U = rng.random((9, 3))
    P = rng.normal(size=(12, 3, 3))
    r = trws(U, grid(3, 3), P, max_iterations=1, tol=0.0)
    assert r.iterations == 1 and len(r.energies) == len(r.lower_bounds) == 1
    assert r.seconds > 0
    # No edges: the cheapest label per node, exactly, bound equal to the energy.
    r = trws(U, np.zeros((0, 2), int), np.zeros((3, 3)))
    assert np.array_equal(r.labels, U.argmin(1)) and r.energy == pytest.approx(U.min(1).sum())
    assert r.lower_bound == r.energy and r.converged
    # A single label.
    r = trws(U[:, :1], grid(3, 3), np.zeros((1, 1)))
    assert (r.labels == 0).all() and r.energy == pytest.approx(U[:, 0].sum())
    # No nodes.
    r = trws(np.zeros((0, 3)), np.zeros((0, 2), int), np.zeros((3, 3)))
    assert r.labels.shape == (0,) and r.energy == 0.0
    # Repeated and antiparallel edges are separate terms (brute force agrees).
    ed = np.array([[0, 1], [1, 0], [0, 1], [1, 2]])
    P = rng.normal(size=(4, 3, 3))
    r = trws(U[:3], ed, P, max_iterations=200)
    assert r.energy == pytest.approx(brute_force(U[:3], ed, P)[0], abs=1e-9)


def test_orders_and_float32():
    rng = np.random.default_rng(6)
    ed, N, K = grid(3, 3), 9, 3
    U = rng.random((N, K))
    P32 = rng.random((len(ed), K, K)).astype(np.float32)
    opt, _ = brute_force(U, ed, P32.astype(np.float64))
    for order in ("rcm", "index", rng.permutation(N)):
        r = trws(U, ed, P32, order=order, max_iterations=200)
        assert r.lower_bound <= opt + 1e-9 and r.energy >= opt - 1e-9
    a = trws(U, ed, P32, max_iterations=10)
    b = trws(U, ed, P32.astype(np.float64), max_iterations=10)
    assert a.energies == pytest.approx(b.energies, rel=1e-12) and np.array_equal(a.labels, b.labels)


# ---------------------------------------------------------------- mrf_energy and validation

def test_mrf_energy_by_hand():
    U = np.array([[0.0, 1.0], [2.0, 0.5], [np.inf, 3.0]])
    ed = np.array([[0, 1], [2, 1]])
    P = np.array([[0.0, 4.0], [1.0, 0.0]])  # asymmetric: P[x_first, x_second]
    w = np.array([1.0, 10.0])
    # labels (0, 1, 1): 0 + 0.5 + 3 + 1*P[0,1] + 10*P[1,1] = 7.5
    assert mrf_energy(U, ed, P, np.array([0, 1, 1]), w) == pytest.approx(7.5)
    # labels (1, 0, 1): 1 + 2 + 3 + P[1,0] + 10*P[1,0] = 17
    assert mrf_energy(U, ed, P, np.array([1, 0, 1]), w) == pytest.approx(17.0)
    assert mrf_energy(U, ed, P, np.array([0, 0, 0]), w) == np.inf
    # -1 leaves a node and its edges out.
    assert mrf_energy(U, ed, P, np.array([0, 1, -1]), w) == pytest.approx(0 + 0.5 + 4.0)
    Pe = np.stack([P, 2 * P])
    assert mrf_energy(U, ed, Pe, np.array([0, 1, 1])) == pytest.approx(3.5 + 4.0 + 0.0)


@pytest.mark.parametrize("args, kwargs", [
    ((np.zeros(3), np.zeros((0, 2), int), np.zeros((2, 2))), {}),                        # unary 1-D
    ((np.zeros((3, 0)), np.zeros((0, 2), int), np.zeros((0, 0))), {}),                  # K = 0
    ((np.full((3, 2), np.nan), np.array([[0, 1]]), np.zeros((2, 2))), {}),               # NaN unary
    ((np.full((3, 2), -np.inf), np.array([[0, 1]]), np.zeros((2, 2))), {}),              # -inf unary
    ((np.zeros((3, 2)), np.array([[0, 3]]), np.zeros((2, 2))), {}),                      # index out of range
    ((np.zeros((3, 2)), np.array([[-1, 1]]), np.zeros((2, 2))), {}),                     # negative index
    ((np.zeros((3, 2)), np.array([[1, 1]]), np.zeros((2, 2))), {}),                      # self loop
    ((np.zeros((3, 2)), np.array([0, 1]), np.zeros((2, 2))), {}),                        # edges 1-D
    ((np.zeros((3, 2)), np.array([[0.5, 1]]), np.zeros((2, 2))), {}),                    # float index
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.zeros((3, 3))), {}),                      # pairwise K
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.zeros((2, 2, 2))), {}),                   # pairwise E
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.array([[0, np.nan], [1, 0]])), {}),      # NaN pairwise
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.array([[0, np.inf], [1, 0]])), {}),      # inf pairwise
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.full((1, 2, 2), np.nan)), {}),           # NaN per edge
    ((np.array([[0.0, 0], [np.inf, np.inf], [0, 0]]), np.array([[0, 2], [0, 1]]),
      np.stack([np.zeros((2, 2)), np.full((2, 2), np.inf)])), {}),                       # inf, dead edge
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.zeros((2, 2))), {"edge_weight": np.ones(2)}),
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.zeros((2, 2))), {"edge_weight": np.array([np.nan])}),
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.zeros((2, 2))), {"max_iterations": 0}),
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.zeros((2, 2))), {"tol": -1.0}),
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.zeros((2, 2))), {"init": np.array([0, 2, 0])}),
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.zeros((2, 2))), {"init": np.array([0, 1])}),
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.zeros((2, 2))), {"order": "random"}),
    ((np.zeros((3, 2)), np.array([[0, 1]]), np.zeros((2, 2))), {"order": np.array([0, 0, 1])}),
    ((np.array([["a", "b"]]), np.zeros((0, 2), int), np.zeros((2, 2))), {}),             # not numeric
])
def test_bad_input_raises_one_line(args, kwargs):
    with pytest.raises(InputError) as err:
        trws(*args, **kwargs)
    assert "\n" not in str(err.value) and "got" in str(err.value)


def test_mrf_energy_validates():
    with pytest.raises(InputError):
        mrf_energy(np.zeros((3, 2)), np.array([[0, 1]]), np.zeros((2, 2)), np.array([0, 2, 0]))
    with pytest.raises(InputError):
        mrf_energy(np.zeros((3, 2)), np.array([[0, 5]]), np.zeros((2, 2)), np.array([0, 1, 0]))
