"""Sequential tree-reweighted message passing (TRW-S), the Stage IV MRF solver.

Kolmogorov, "Convergent tree-reweighted message passing for energy minimization", PAMI 2006,
for the pairwise MRF of Stage IV (the paper's Eq. ``Eq:Labeling``, solved there with OpenGM2's
TRW-S)::

    E(x) = sum_s theta_s(x_s) + sum_{e = (s, t)} w_e * theta_e(x_s, x_t)

with a general pairwise term: one ``(K, K)`` matrix shared by all edges (times a per-edge weight)
or one ``(K, K)`` matrix per edge.

The algorithm (Kolmogorov 2006, sequential TRW-S): nodes are taken in a fixed order (by default
reverse Cuthill-McKee of the graph: neighbours close in the order, which keeps the messages in
cache; on a 50k-face armadillo patch, benchmarks/bench_trws.py, it took 59 instead of 73
iterations (Potts) and 26 instead of 37 (per-edge terms) of the file's face order, at under half
the CPU time per iteration); the edges are covered by chains monotonic in that order, so node ``s`` lies on ``n_s = max(n_in(s), n_out(s))`` chains (neighbours before / after
it) and every message it sends is weighted by ``gamma_s = 1 / n_s``. One iteration is a forward
pass (nodes in increasing order; each node gathers its belief ``theta_s + sum of incoming
messages`` and sends messages to its later neighbours) and a backward pass (decreasing order,
messages to earlier neighbours)::

    m_st(x_t) = min_{x_s} gamma_s * belief_s(x_s) - m_ts(x_s) + w_e * theta_e(x_s, x_t)

normalized to minimum zero. The lower bound is gathered in the backward pass: the minimum of each
belief plus the normalization constants of the messages sent. It is a valid bound for any
messages (the energy splits exactly into one term per edge and one per node, each bounded by its
minimum) and, as Kolmogorov proves for this schedule, non-decreasing (the tests check both).
Labels are decoded in the forward pass as Kolmogorov does,
``x_s = argmin theta_s(x_s) + sum_{t<s} w_e theta_e(x_t, x_s) + sum_{t>s} m_ts(x_s)``,
conditioning on the neighbours already labelled; the best labelling of all iterations is kept.

Infeasible labels (``inf`` unary cost) are replaced inside by a finite cost larger than the
spread of every feasible energy (so the bound stays finite and valid) and masked out when
decoding, so a node is never given an infeasible label. Nodes without any feasible label get
``-1`` and are left out with their edges.

Messages and beliefs are float64: the bound is a sum over every node and edge, and the stopping
test compares its change per iteration with ``tol = 1e-6`` relative, which float32 rounding
(``6e-8`` per term, summed over 10^5 terms) would drown. Memory: ``2 E K`` float64 messages and,
for per-edge terms, one weighted copy of ``pairwise`` (``E K K``) in the processing order.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..errors import InputError

_NONFINITE_PAIRWISE = "pairwise must be finite (any sign is allowed), got NaN or inf"

# Pairwise kinds of the kernels.
_PER_EDGE, _SHARED, _POTTS = 0, 1, 2


@dataclass(frozen=True)
class TrwsResult:
    """Outcome of :func:`trws`.

    Attributes
    ----------
    labels : (N,) int32
        The best labelling found, ``-1`` for nodes without a feasible label.
    energy : float
        Its energy (float64 sum; nodes labelled ``-1`` and their edges left out).
    lower_bound : float
        The largest lower bound found (every iteration's bound is valid).
    energies : list of float
        Energy of the labelling decoded in each iteration (not the best-so-far).
    lower_bounds : list of float
        Lower bound after each iteration's backward pass.
    iterations : int
        Iterations run (forward + backward pass each).
    converged : bool
        Stopped by the gap or the bound criterion rather than by ``max_iterations``.
    seconds : float
        Wall time of the call (validation included).
    stop_reason : str
        ``"gap"``, ``"bound"``, ``"max_iterations"`` or ``"trivial"`` (no edges or no live node:
        solved exactly without message passing).
    """

    labels: np.ndarray
    energy: float
    lower_bound: float
    energies: list = field(default_factory=list)
    lower_bounds: list = field(default_factory=list)
    iterations: int = 0
    converged: bool = False
    seconds: float = 0.0
    stop_reason: str = ""


# ---------------------------------------------------------------------------- validation

def _as_float(a, name: str) -> np.ndarray:
    x = np.asarray(a)
    if x.dtype == object or not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)
                                 or x.dtype == bool):
        raise InputError(f"{name} must be a numeric array, got dtype {x.dtype}")
    return np.ascontiguousarray(x, dtype=np.float64)


def _check_problem(unary, edges, pairwise, edge_weight, keep_float32: bool = False,
                   check_per_edge: bool = True):
    """Validated ``(unary (N,K) f8, edges (E,2) i8, pairwise (K,K)|(E,K,K) f8, weight (E,) f8)``."""
    U = _as_float(unary, "unary")
    if U.ndim != 2 or U.shape[1] < 1:
        raise InputError(f"unary must have shape (N, K) with K >= 1, got {U.shape}")
    N, K = U.shape
    if np.isnan(U).any() or np.isneginf(U).any():
        raise InputError("unary must not hold NaN or -inf (use +inf for an infeasible label), got some")
    ed = np.asarray(edges)
    if ed.size == 0:
        ed = np.zeros((0, 2), dtype=np.int64)
    if ed.ndim != 2 or ed.shape[1] != 2:
        raise InputError(f"edges must have shape (E, 2), got {ed.shape}")
    if not (np.issubdtype(ed.dtype, np.integer) or (np.issubdtype(ed.dtype, np.floating)
                                                    and np.array_equal(ed, np.round(ed)))):
        raise InputError(f"edges must hold integer node indices, got dtype {ed.dtype}")
    ed = np.ascontiguousarray(ed, dtype=np.int64)
    E = len(ed)
    if E and (ed.min() < 0 or ed.max() >= N):
        raise InputError(f"edges must index nodes in [0, {N}), got values in [{ed.min()}, {ed.max()}]")
    if E and (ed[:, 0] == ed[:, 1]).any():
        i = int(np.flatnonzero(ed[:, 0] == ed[:, 1])[0])
        raise InputError(f"edges must join two different nodes, got edge {i} = ({ed[i, 0]}, {ed[i, 1]})")
    P = np.asarray(pairwise)
    P = P if keep_float32 and P.dtype == np.float32 and P.ndim == 3 else _as_float(P, "pairwise")
    if P.shape not in ((K, K), (E, K, K)):
        raise InputError(f"pairwise must have shape (K, K) = ({K}, {K}) or (E, K, K) = ({E}, {K}, {K}), got {P.shape}")
    if (P.ndim == 2 or check_per_edge) and not np.isfinite(P).all():
        raise InputError(_NONFINITE_PAIRWISE)
    if edge_weight is None:
        w = np.ones(E, dtype=np.float64)
    else:
        w = _as_float(edge_weight, "edge_weight").reshape(-1) if np.ndim(edge_weight) <= 1 else None
        if w is None or len(w) != E:
            raise InputError(f"edge_weight must have shape (E,) = ({E},), got {np.shape(edge_weight)}")
        if not np.isfinite(w).all():
            raise InputError("edge_weight must be finite (any sign is allowed), got NaN or inf")
    return U, ed, P, w


def _check_labels(labels, N: int, K: int, name: str) -> np.ndarray:
    lab = np.asarray(labels)
    if lab.shape != (N,) or not np.issubdtype(lab.dtype, np.integer):
        raise InputError(f"{name} must be an (N,) = ({N},) integer array, got shape {lab.shape} dtype {lab.dtype}")
    if N and (lab.min() < -1 or lab.max() >= K):
        raise InputError(f"{name} must hold labels in [-1, {K}), got values in [{lab.min()}, {lab.max()}]")
    return lab.astype(np.int64)


# ---------------------------------------------------------------------------- energy (reference)

def mrf_energy(unary, edges, pairwise, labels, edge_weight=None) -> float:
    """Energy of a labelling, in plain numpy (independent of the solver).

    Parameters
    ----------
    unary : (N, K) float
        Unary costs; ``inf`` = infeasible label.
    edges : (E, 2) int
        Node pairs ``(s, t)``, ``s != t``.
    pairwise : (K, K) or (E, K, K) float
        ``pairwise[x_s, x_t]`` (shared) or ``pairwise[e, x_s, x_t]`` for edge ``e = (s, t)``.
    labels : (N,) int
        Labels in ``[0, K)``, ``-1`` = node left out (its unary and edges count zero).
    edge_weight : (E,) float, optional
        Multiplies each edge's pairwise term (default 1).

    Returns
    -------
    float
        ``sum_s unary[s, x_s] + sum_e w_e * pairwise[(e,) x_s, x_t]`` over labelled nodes and edges
        with both ends labelled; ``inf`` when a labelled node has an infeasible label.
    """
    U, ed, P, w = _check_problem(unary, edges, pairwise, edge_weight)
    lab = _check_labels(labels, *U.shape, "labels")
    on = lab >= 0
    e_un = float(U[np.flatnonzero(on), lab[on]].sum())
    both = on[ed[:, 0]] & on[ed[:, 1]]
    a, b = lab[ed[both, 0]], lab[ed[both, 1]]
    vals = P[a, b] if P.ndim == 2 else P[np.flatnonzero(both), a, b]
    return e_un + float((w[both] * vals).sum())


# ---------------------------------------------------------------------------- kernels

@njit(cache=True)
def _pass(forward, kind, U, feas, P, Pe, w, ptr, nb, eid, side, twin, gamma, live, msg, labels):
    """One TRW-S pass over the live nodes (increasing index order when ``forward``).

    The edges are stored per node as slots ``p`` in ``[ptr[s], ptr[s+1])``: neighbour ``nb[p]``,
    edge ``eid[p]``, ``side[p]`` 0 when ``s`` is the edge's first node, ``twin[p]`` the same
    edge's slot at the neighbour. ``msg[p]`` is the message into ``s`` from ``nb[p]``, so a node
    reads its incoming messages contiguously and writes one row per message it sends (the
    layout is memory-bound: scattered rows cost more than the arithmetic). The forward pass
    decodes ``labels``; the backward pass returns the lower bound (the forward pass returns 0).
    ``kind`` 0: ``Pe[e]`` already holds ``w_e * theta_e``; 1: ``w[e] * P``; 2: Potts ``w[e]``.
    """
    N, K = U.shape
    theta = np.empty(K)
    h = np.empty(K)
    out = np.empty(K)
    cost = np.empty(K)
    bound = 0.0
    for idx in range(N):
        s = idx if forward else N - 1 - idx
        if not live[s]:
            continue
        p0, p1 = ptr[s], ptr[s + 1]
        for k in range(K):
            theta[k] = U[s, k]
        for p in range(p0, p1):
            for k in range(K):
                theta[k] += msg[p, k]
        if forward:
            # Decode: the actual terms of already labelled (earlier) neighbours, the messages of
            # the later ones.
            for k in range(K):
                cost[k] = U[s, k]
            for p in range(p0, p1):
                t = nb[p]
                if t > s:
                    for k in range(K):
                        cost[k] += msg[p, k]
                    continue
                e = eid[p]
                lt = labels[t]
                we = w[e]
                if kind == 2:
                    for k in range(K):
                        cost[k] += we
                    cost[lt] -= we
                elif kind == 1:
                    if side[p] == 0:
                        for k in range(K):
                            cost[k] += we * P[k, lt]
                    else:
                        for k in range(K):
                            cost[k] += we * P[lt, k]
                else:
                    if side[p] == 0:
                        for k in range(K):
                            cost[k] += Pe[e, k, lt]
                    else:
                        for k in range(K):
                            cost[k] += Pe[e, lt, k]
            best = -1
            for k in range(K):
                if feas[s, k] and (best < 0 or cost[k] < cost[best]):
                    best = k
            labels[s] = best
        else:
            vmin = theta[0]
            for k in range(1, K):
                vmin = min(vmin, theta[k])
            bound += vmin
            for k in range(K):
                theta[k] -= vmin
        g = gamma[s]
        for p in range(p0, p1):
            if (nb[p] > s) != forward:
                continue
            e = eid[p]
            q = twin[p]
            we = w[e]
            # m_st(x_t) = min_{x_s} h(x_s) + w_e theta_e(x_s, x_t), h = gamma_s belief_s - m_ts
            hmin = np.inf
            for k in range(K):
                h[k] = g * theta[k] - msg[p, k]
                hmin = min(hmin, h[k])
            if kind == 2:  # Potts: min(h(x_t), min h + w_e), normalized by min h
                for k in range(K):
                    msg[q, k] = min(h[k] - hmin, we)
                c = hmin
            else:
                if side[p] == 0:  # term [x_s, x_t]: rows contiguous
                    for k in range(K):
                        out[k] = np.inf
                    for xs in range(K):
                        hs = h[xs]
                        if kind == 1:
                            for xt in range(K):
                                out[xt] = min(out[xt], hs + we * P[xs, xt])
                        else:
                            for xt in range(K):
                                out[xt] = min(out[xt], hs + Pe[e, xs, xt])
                else:  # term [x_t, x_s]
                    for xt in range(K):
                        m = np.inf
                        if kind == 1:
                            for xs in range(K):
                                m = min(m, h[xs] + we * P[xt, xs])
                        else:
                            for xs in range(K):
                                m = min(m, h[xs] + Pe[e, xt, xs])
                        out[xt] = m
                c = out[0]
                for k in range(1, K):
                    c = min(c, out[k])
                for k in range(K):
                    msg[q, k] = out[k] - c
            if not forward:
                bound += c
    return bound


@njit(cache=True)
def _gather_edges(P, w, se, out):
    """``out[i] = w[se[i]] * P[se[i]]``; returns (all finite, the sum of the ranges of ``out[i]``),
    in one pass over the (large) per-edge array."""
    K = P.shape[1]
    finite = True
    spread = 0.0
    for i in range(se.shape[0]):
        e = se[i]
        lo, hi = np.inf, -np.inf
        for a in range(K):
            for b in range(K):
                v = w[e] * P[e, a, b]
                out[i, a, b] = v
                if not np.isfinite(v):
                    finite = False
                lo = min(lo, v)
                hi = max(hi, v)
        spread += hi - lo
    return finite, spread


@njit(cache=True)
def _energy(kind, U, ea, eb, P, Pe, w, labels):
    """Energy of ``labels`` (every live node labelled feasibly, every edge between live nodes)."""
    tot = 0.0
    for s in range(U.shape[0]):
        if labels[s] >= 0:
            tot += U[s, labels[s]]
    for e in range(ea.shape[0]):
        a, b = labels[ea[e]], labels[eb[e]]
        if kind == 2:
            if a != b:
                tot += w[e]
        elif kind == 1:
            tot += w[e] * P[a, b]
        else:
            tot += Pe[e, a, b]
    return tot


# ---------------------------------------------------------------------------- driver

def _is_potts(P: np.ndarray) -> tuple[bool, float]:
    """``P == c * (1 - I)``: zero diagonal, one off-diagonal value ``c``."""
    K = len(P)
    if K == 1:
        return True, 0.0
    off = P[~np.eye(K, dtype=bool)]
    return bool((np.diag(P) == 0).all() and (off == off[0]).all()), float(off[0])


def _node_order(order, N: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Processing order of the nodes: ``perm[r]`` is the ``r``-th node."""
    if isinstance(order, str) and (order == "index" or (order == "rcm" and len(a) == 0)):
        return np.arange(N)  # (without edges the order does not matter)
    if isinstance(order, str) and order == "rcm":
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        g = coo_matrix((np.ones(2 * len(a), dtype=np.int8), (np.r_[a, b], np.r_[b, a])), shape=(N, N)).tocsr()
        return np.asarray(reverse_cuthill_mckee(g, symmetric_mode=True), dtype=np.int64)
    if isinstance(order, str):
        raise InputError(f"order must be 'rcm', 'index' or an (N,) permutation, got {order!r}")
    perm = np.asarray(order)
    if (perm.shape != (N,) or not np.issubdtype(perm.dtype, np.integer)
            or not np.array_equal(np.sort(perm), np.arange(N))):
        raise InputError(f"order must be a permutation of range({N}), "
                         f"got an array of shape {perm.shape} dtype {perm.dtype}")
    return perm.astype(np.int64)


def trws(unary, edges, pairwise, edge_weight=None, max_iterations: int = 100, tol: float = 1e-6,
         init=None, order="rcm") -> TrwsResult:
    """Minimize a pairwise MRF energy by sequential TRW-S (Kolmogorov 2006).

    Parameters
    ----------
    unary : (N, K) float
        Unary costs ``theta_s(x_s)``; ``+inf`` marks an infeasible label, never chosen for a node
        that has a feasible one. NaN and ``-inf`` are rejected.
    edges : (E, 2) int
        Node pairs ``(s, t)``, ``s != t``, in ``[0, N)``. Duplicates are separate terms.
    pairwise : (K, K) or (E, K, K) float
        Pairwise term ``theta_e(x_s, x_t)``, shared by all edges or per edge; any finite values
        (no metric or submodularity assumption; negative entries allowed). A shared
        ``c * (1 - I)`` (Potts) matrix with ``c * edge_weight >= 0`` uses an O(K) message. A
        float32 per-edge array is used as float32 (half the memory traffic; sums in float64).
    edge_weight : (E,) float, optional
        Multiplies each edge's pairwise term (default 1); any finite values.
    max_iterations : int
        Iterations (one forward and one backward pass each), at least 1.
    tol : float
        Stop when ``(energy - bound) / |energy| < tol`` (best energy and bound so far) or when the
        bound rose by less than ``tol * |bound|`` over the last iteration.
    init : (N,) int, optional
        A labelling to start from: the result is never worse than it. Entries that are ``-1`` or
        infeasible at a node with a feasible label are replaced by that node's cheapest feasible
        label. (Messages start at zero regardless.)
    order : "rcm", "index" or (N,) int
        The node ordering of the monotonic chains: reverse Cuthill-McKee of the graph (default;
        neighbours close in the order, so the messages stay in cache and long chains carry
        information far), the node indices, or an explicit permutation (``order[r]`` is the
        ``r``-th node).

    Returns
    -------
    TrwsResult
        ``labels (N,) int32``, its ``energy``, the ``lower_bound`` and the per-iteration history.

    Notes
    -----
    Deterministic: same inputs, same result bit for bit (one thread, fixed order, ties to the
    lowest label). Memory: the messages (``2 E K`` float64) and, for per-edge terms, one copy of
    ``pairwise`` in the processing order.
    """
    t0 = time.perf_counter()
    # (A per-edge pairwise array is checked for finiteness while it is copied, below.)
    U, ed, P, w = _check_problem(unary, edges, pairwise, edge_weight, keep_float32=True, check_per_edge=False)
    _check_stopping(max_iterations, tol)
    N, K = U.shape
    feas = np.isfinite(U)
    live = feas.any(axis=1)
    active = live[ed[:, 0]] & live[ed[:, 1]]
    ae = np.flatnonzero(active)
    A = len(ae)
    init_lab = None if init is None else _check_labels(init, N, K, "init")

    # The internal problem: nodes in processing order, edges sorted by their ends' ranks.
    perm, se, ea, eb = _chain_order(order, N, ed, ae)
    # Pairwise kind: Potts O(K) messages when the shared matrix is c (1 - I) and c w >= 0.
    kind, Pk, wk, Pe, spread_pw = _pairwise_kind(P, w, se, active, ae, K)
    feas_i, live_i, Ui = _internal_unary(U, feas, live, perm, spread_pw)
    wi = np.ascontiguousarray(wk[se])
    # Slots: each edge twice, once at each end, grouped by node (see _pass).
    ptr, nb, eid, side, twin, gamma = _slots(ea, eb, N)

    # Starting labelling: init (repaired) or the cheapest feasible unary label.
    cheapest, best_lab = _start_labels(init_lab, perm, feas_i, live_i, Ui)
    best_e = float(_energy(kind, Ui, ea, eb, Pk, Pe, wi, best_lab))

    if A == 0:
        # No pairwise terms: the cheapest feasible label is optimal.
        best_lab = cheapest
        best_e = best_b = float(_energy(kind, Ui, ea, eb, Pk, Pe, wi, cheapest))
        energies, bounds, reason, it = [best_e], [best_b], "trivial", 0
    else:
        best_lab, best_e, best_b, energies, bounds, it, reason = _iterate(
            kind, Ui, feas_i, Pk, Pe, wi, ptr, nb, eid, side, twin, gamma, live_i, ea, eb,
            best_lab, best_e, max_iterations, tol)
    out = np.full(N, -1, dtype=np.int32)
    out[perm] = best_lab
    return TrwsResult(out, best_e, best_b, energies, bounds, it, reason != "max_iterations",
                      time.perf_counter() - t0, reason)


def _check_stopping(max_iterations, tol) -> None:
    """``InputError`` unless ``max_iterations`` is an int >= 1 and ``tol`` a finite number >= 0."""
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 1:
        raise InputError(f"max_iterations must be an integer >= 1, got {max_iterations!r}")
    if not isinstance(tol, (int, float, np.floating, np.integer)) or not np.isfinite(tol) or tol < 0:
        raise InputError(f"tol must be a finite number >= 0, got {tol!r}")


def _chain_order(order, N: int, ed: np.ndarray, ae: np.ndarray):
    """Nodes in processing order and the active edges sorted by their ends' ranks.

    ``ed`` (E, 2) int64, ``ae`` (A,) int64 the active edges. Returns ``perm`` (N,) int64 (the
    ``r``-th node), ``se`` (A,) int64 (original edge of each sorted edge) and ``ea, eb`` (A,)
    int64 (the ranks of its two ends, C-contiguous).
    """
    perm = _node_order(order, N, ed[ae, 0], ed[ae, 1])
    rank = np.empty(N, dtype=np.int64)
    rank[perm] = np.arange(N)
    ra, rb = rank[ed[ae, 0]], rank[ed[ae, 1]]
    eo = np.argsort(np.minimum(ra, rb) * N + np.maximum(ra, rb), kind="stable")
    se = ae[eo]
    ea, eb = np.ascontiguousarray(ra[eo]), np.ascontiguousarray(rb[eo])
    return perm, se, ea, eb


def _pairwise_kind(P, w, se, active, ae, K: int):
    """The message kind and its pairwise data.

    ``P`` (K, K) or (E, K, K) float, ``w`` (E,) float64, ``se`` (A,) int64 sorted active edges,
    ``active`` (E,) bool, ``ae`` (A,) int64. Returns ``kind`` (``_PER_EDGE``, ``_POTTS`` or
    ``_SHARED``), ``Pk`` (K, K) shared matrix (or a (1, 1) placeholder), ``wk`` (E,) float64
    edge weights (``c w`` for Potts), ``Pe`` (A, K, K) weighted per-edge terms in processing
    order (float32 only when exact: float32 input, unit weights; else a (1, 1, 1) placeholder)
    and ``spread_pw``, a bound on the spread of the pairwise energy.
    """
    Pe = np.zeros((1, 1, 1))
    if P.ndim == 3:
        kind, Pk, wk = _PER_EDGE, np.zeros((1, 1)), w
        # The weighted terms, in processing order (float32 kept only when exact: unit weights).
        dt = np.float32 if P.dtype == np.float32 and (w == 1).all() else np.float64
        Pe = np.empty((len(se), K, K), dtype=dt)
        finite, spread_pw = _gather_edges(P, w, se, Pe)
        inactive = np.flatnonzero(~active)
        if not finite or (len(inactive) and not np.isfinite(P[inactive]).all()):
            raise InputError(_NONFINITE_PAIRWISE)
    else:
        potts, c = _is_potts(P)
        if potts and (c * w >= 0).all():
            kind, Pk, wk = _POTTS, np.zeros((1, 1)), c * w
        else:
            kind, Pk, wk = _SHARED, P, w
        spread_pw = float(np.abs(w[ae]).sum() * (P.max() - P.min()))
    return kind, Pk, wk, Pe, spread_pw


def _internal_unary(U, feas, live, perm, spread_pw: float):
    """Unaries in processing order with infeasible labels at a finite high cost.

    ``U`` (N, K) float64 (``+inf`` infeasible), ``feas`` (N, K) bool, ``live`` (N,) bool (has a
    feasible label). Returns ``feas_i`` (N, K) bool, ``live_i`` (N,) bool and ``Ui`` (N, K)
    float64, all in the order ``perm``.
    """
    # Infeasible cost: above the spread of any feasible energy, so the LP never profits from it.
    hi_r = np.where(feas, U, -np.inf).max(axis=1)[live]
    lo_r = np.where(feas, U, np.inf).min(axis=1)[live]
    spread = float(np.sum(hi_r - lo_r)) + spread_pw
    high = float(max(np.abs(hi_r).max(initial=0.0), np.abs(lo_r).max(initial=0.0)))
    feas_i = np.ascontiguousarray(feas[perm])
    live_i = np.ascontiguousarray(live[perm])
    Ui = np.where(feas_i, U[perm], high + 1.0 + 2.0 * spread)
    return feas_i, live_i, Ui


def _slots(ea: np.ndarray, eb: np.ndarray, N: int):
    """Each edge twice, once at each end, grouped by node (the layout :func:`_pass` walks).

    ``ea, eb`` (A,) int64 end ranks. Returns ``ptr`` (N + 1,) int64 (node r's slots are
    ``ptr[r]:ptr[r+1]``) and, per slot, ``nb`` (2A,) int64 the other end, ``eid`` (2A,) int64
    the edge, ``side`` (2A,) int64 (0: the slot's node is ``ea``), ``twin`` (2A,) int64 the
    slot at the other end; ``gamma`` (N,) float64 = 1 / max(in-, out-degree, 1).
    """
    A = len(ea)
    owner = np.concatenate([ea, eb])
    nbr = np.concatenate([eb, ea])
    so = np.argsort(owner * N + nbr, kind="stable")
    inv = np.empty(2 * A, dtype=np.int64)
    inv[so] = np.arange(2 * A)
    twin = np.ascontiguousarray(inv[(so + A) % max(2 * A, 1)])
    nb = np.ascontiguousarray(nbr[so])
    eid = np.ascontiguousarray(np.concatenate([np.arange(A), np.arange(A)])[so])
    side = np.ascontiguousarray((so >= A).astype(np.int64))
    owner = owner[so]
    ptr = np.zeros(N + 1, dtype=np.int64)
    np.cumsum(np.bincount(owner, minlength=N), out=ptr[1:])
    n_out = np.bincount(owner[nb > owner], minlength=N)
    n_in = np.bincount(owner[nb < owner], minlength=N)
    gamma = 1.0 / np.maximum(np.maximum(n_in, n_out), 1)
    return ptr, nb, eid, side, twin, gamma


def _start_labels(init_lab, perm, feas_i, live_i, Ui):
    """The cheapest feasible unary label per node, ``(N,) int64`` in processing order (-1 for
    a node without one), and the starting labelling: ``init_lab`` ((N,) int or None, original
    order) with its ``-1`` and infeasible entries replaced by the cheapest label."""
    N = len(perm)
    cheapest = np.where(live_i, np.argmin(Ui, axis=1), -1).astype(np.int64)
    if init_lab is None:
        best_lab = cheapest
    else:
        li = init_lab[perm]
        ok = (li >= 0) & feas_i[np.arange(N), np.maximum(li, 0)]
        best_lab = np.ascontiguousarray(np.where(ok, li, cheapest))
    return cheapest, best_lab


def _iterate(kind, Ui, feas_i, Pk, Pe, wi, ptr, nb, eid, side, twin, gamma, live_i, ea, eb,
             best_lab, best_e, max_iterations: int, tol: float):
    """TRW-S iterations (a forward pass, then a backward pass that returns the bound) until the
    gap or the bound's rise falls under ``tol`` or ``max_iterations`` is reached.

    The arrays are the internal problem (see :func:`_pass`); ``best_lab`` (N,) int64 and
    ``best_e`` the starting labelling and its energy. Returns ``(best_lab, best_e, best_b,
    energies, bounds, it, reason)``.
    """
    N, K = Ui.shape
    A = len(ea)
    energies: list[float] = []
    bounds: list[float] = []
    best_b = -np.inf
    reason = "max_iterations"
    it = 0
    msg = np.zeros((2 * A, K), dtype=np.float64)
    labels = np.full(N, -1, dtype=np.int64)
    for it in range(1, max_iterations + 1):
        _pass(True, kind, Ui, feas_i, Pk, Pe, wi, ptr, nb, eid, side, twin, gamma, live_i, msg, labels)
        e_it = float(_energy(kind, Ui, ea, eb, Pk, Pe, wi, labels))
        b_it = float(_pass(False, kind, Ui, feas_i, Pk, Pe, wi, ptr, nb, eid, side, twin, gamma, live_i,
                           msg, labels))
        energies.append(e_it)
        bounds.append(b_it)
        if e_it < best_e:
            best_e, best_lab = e_it, labels.copy()
        prev_b, best_b = best_b, max(best_b, b_it)
        if best_e - best_b <= tol * max(abs(best_e), 1e-300):
            reason = "gap"
            break
        if it > 1 and best_b - prev_b <= tol * max(abs(best_b), 1e-300):
            reason = "bound"
            break
    return best_lab, best_e, best_b, energies, bounds, it, reason
