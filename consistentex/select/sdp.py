"""Stage II: view selection by sequential semidefinite programming.

Paper, Eq. (View:Select:Form): choose ``z in {0, 1}^n`` minimizing ``s^T z + lam z^T S z``
subject to ``C z >= 1`` (every face covered by a selected view). Relaxation, Eq. (SDP:Cons)::

    minimize    <s, z> + lam <S, Y>
    subject to  C z >= 1,  0 <= z <= 1,  Y >= 0 (elementwise),  diag(Y) = z,
                z_i = 1 for i in I_f,  [[Y, z], [z^T, 1]] PSD

Starting from ``I_f = {}`` (or ``fixed``), each round solves the SDP and adds
``argmax_{i not in I_f} z_i`` to ``I_f``, until the views of ``I_f`` cover every coverable face.

Two equivalent formulations: ``"masked"`` builds the cvxpy problem once with the fixed set as a
Parameter (DPP: later rounds skip canonicalization and warm-start); ``"reduced"`` (default)
eliminates the fixed views each round, which SCS solves in far fewer iterations. Identical
coverage rows are merged and rows implied by others dropped before building C.

:func:`greedy_select` (weighted set cover) and :func:`brute_force_select` (integer optimum by
enumeration, n <= 16) solve the same integer problem for comparison.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Iterable, Literal

import numpy as np

from ..errors import InputError, SolverError
from .config import LAM_DEFAULT
from .scores import compress_coverage, relax_coverage

__all__ = [
    "SelectionResult",
    "select_views",
    "select_views_redundant",
    "recover_coverage",
    "greedy_select",
    "brute_force_select",
    "selection_objective",
]

_SOLVERS = ("SCS", "CLARABEL")
BRUTE_FORCE_MAX_N = 16


@dataclass(frozen=True, eq=False)
class SelectionResult:
    """The views chosen by one selection method.

    Attributes
    ----------
    indices : tuple[int, ...]
        Selected views, in the order they were fixed (``fixed`` first).
    objective : float
        Integer objective ``s^T z + lam z^T S z`` of the selected set.
    z_rounds : (rounds, n) float64
        Relaxed ``z`` of each SDP round (empty for greedy / brute force).
    relaxed_objectives : (rounds,) float64
        SDP optimum of each round; the first is a lower bound of the integer optimum (up to
        the solver's tolerance) when ``fixed`` is empty.
    statuses : tuple[str, ...]
        cvxpy status of each round.
    timings : dict[str, float | tuple[float, ...]]
        Seconds: ``"prepare"`` (validation, coverage compression), ``"build"`` (cvxpy problem),
        ``"rounds"`` (per round, solve incl. first-round canonicalization), ``"total"``.
    uncovered_faces : (U,) int64
        Faces that no candidate sees; left out of the constraint.
    n_rows : int
        Coverage constraints after merging identical and implied rows.
    method : str
        ``"sdp"``, ``"greedy"`` or ``"brute_force"``.
    n_views : int
        Number of candidate views n.
    lam : float
        The lambda used.
    solver : str
        cvxpy solver name ("" when none was used).
    """

    indices: tuple[int, ...]
    objective: float
    z_rounds: np.ndarray
    relaxed_objectives: np.ndarray
    statuses: tuple[str, ...]
    timings: dict
    uncovered_faces: np.ndarray
    n_rows: int
    method: str
    n_views: int
    lam: float
    solver: str = ""

    @property
    def mask(self) -> np.ndarray:
        """(n,) bool, True for selected views."""
        m = np.zeros(self.n_views, dtype=bool)
        m[list(self.indices)] = True
        return m

    @property
    def lower_bound(self) -> float:
        """First round's SDP optimum (NaN when no round ran)."""
        return float(self.relaxed_objectives[0]) if self.relaxed_objectives.size else float("nan")


def selection_objective(scores, consistency, lam, indices: Iterable[int]) -> float:
    """``s^T z + lam z^T S z`` for the 0/1 vector ``z`` with ones at ``indices``."""
    idx = np.asarray(list(indices), dtype=np.int64)
    s = np.asarray(scores, dtype=np.float64)
    S = np.asarray(consistency, dtype=np.float64)
    if idx.size == 0:
        return 0.0
    return float(s[idx].sum() + lam * S[np.ix_(idx, idx)].sum())


# --------------------------------------------------------------------------------------------
# validation


def _validate(fn, scores, consistency, coverage, lam, fixed):
    s = np.asarray(scores)
    if s.ndim != 1:
        raise InputError(f"{fn}: scores must be a 1-D array (n,), got shape {s.shape}")
    n = s.shape[0]
    if n == 0:
        raise InputError(f"{fn}: empty candidate set: scores has shape (0,), expected n >= 1 views")
    if not np.issubdtype(s.dtype, np.number) or np.issubdtype(s.dtype, np.complexfloating):
        raise InputError(f"{fn}: scores must be real numbers, got dtype {s.dtype}")
    s = s.astype(np.float64)
    bad = ~np.isfinite(s)
    if bad.all():
        raise InputError(
            f"{fn}: all {n} candidate views have non-finite scores (all views corrupted?); "
            "expected finite scores"
        )
    if bad.any():
        raise InputError(
            f"{fn}: scores has {int(bad.sum())} NaN/inf entries (views "
            f"{np.nonzero(bad)[0][:10].tolist()}); expected finite scores (drop corrupted views "
            "before selection)"
        )
    S = np.asarray(consistency)
    if S.shape != (n, n):
        raise InputError(
            f"{fn}: consistency must be (n, n) = ({n}, {n}) to match scores, got shape {S.shape}"
        )
    if not np.issubdtype(S.dtype, np.number) or np.issubdtype(S.dtype, np.complexfloating):
        raise InputError(f"{fn}: consistency must be real numbers, got dtype {S.dtype}")
    S = S.astype(np.float64)
    if not np.isfinite(S).all():
        raise InputError(
            f"{fn}: consistency has {int((~np.isfinite(S)).sum())} NaN/inf entries; expected "
            "finite values (0 for pairs that do not overlap)"
        )
    try:
        lam_f = float(lam)
    except (TypeError, ValueError):
        raise InputError(f"{fn}: lam must be a finite number >= 0, got {lam!r}") from None
    if not (np.isfinite(lam_f) and lam_f >= 0):
        raise InputError(f"{fn}: lam must be a finite number >= 0, got {lam!r}")
    C = np.asarray(coverage)
    if C.ndim != 2 or C.shape[1] != n:
        raise InputError(
            f"{fn}: coverage must be (faces, n) with n = {n} columns (one per view), got shape "
            f"{C.shape}"
        )
    if C.shape[0] == 0:
        raise InputError(f"{fn}: coverage has no rows (0 faces); expected at least one face to cover")
    rows = compress_coverage(C)
    if rows.rows.shape[0] == 0:
        raise InputError(
            f"{fn}: no candidate view covers any of the {C.shape[0]} faces (every coverage row "
            "is all False); expected at least one coverable face"
        )
    try:
        fx = [int(i) for i in fixed]
    except (TypeError, ValueError):
        raise InputError(f"{fn}: fixed must be an iterable of view indices, got {fixed!r}") from None
    if any(i < 0 or i >= n for i in fx):
        raise InputError(f"{fn}: fixed indices must be in [0, {n}), got {fx}")
    if len(set(fx)) != len(fx):
        raise InputError(f"{fn}: fixed indices must be distinct, got {fx}")
    return s, S, lam_f, rows, fx


def _covers(rows: np.ndarray, chosen: Iterable[int]) -> bool:
    idx = list(chosen)
    if not idx:
        return rows.shape[0] == 0
    return bool(rows[:, idx].any(axis=1).all())


# --------------------------------------------------------------------------------------------
# sequential SDP


def _build_problem(s, S, lam, Crows):
    import cvxpy as cp

    n = s.shape[0]
    M = cp.Variable((n + 1, n + 1), PSD=True)  # [[Y, z], [z^T, 1]]
    Y = M[:n, :n]
    z = M[:n, n]
    fix = cp.Parameter(n, nonneg=True, name="fixed_mask")
    cons = [
        M[n, n] == 1,
        M >= 0,  # Y >= 0 elementwise and z >= 0
        z <= 1,
        cp.diag(Y) == z,
        Crows.astype(np.float64) @ z >= 1,
        z >= fix,  # with z <= 1: z_i = 1 for i in I_f
    ]
    obj = cp.Minimize(s @ z + lam * cp.sum(cp.multiply(S, Y)))
    return cp.Problem(obj, cons), z, fix


def _solver_kwargs(solver: str, eps: float) -> dict:
    if solver == "SCS":
        return dict(eps_abs=eps, eps_rel=eps, max_iters=20000)
    return dict(tol_gap_abs=eps, tol_gap_rel=eps, tol_feas=eps)


def _reduced_round(s, S, lam, Crows, chosen):
    """The round's SDP with the fixed views eliminated (exactly equivalent, better conditioned).

    With z_i = 1 = Y_ii for i in I_f, the PSD constraint forces Y_ij = z_j for every j (the Gram
    vectors of i and of the last row coincide), so Y_ff = 1, Y_fj = z_j: the fixed views drop
    out, adding ``lam (S_fj + S_jf)`` to the linear cost of every free j, and the rows they
    already cover drop out of C.
    """
    n = s.shape[0]
    free = np.ones(n, dtype=bool)
    free[chosen] = False
    U = np.nonzero(free)[0]
    F_ = np.asarray(chosen, dtype=np.int64)
    lin = s[U].copy()
    const = 0.0
    if F_.size:
        lin += lam * (S[np.ix_(F_, U)].sum(axis=0) + S[np.ix_(U, F_)].sum(axis=1))
        const = float(s[F_].sum() + lam * S[np.ix_(F_, F_)].sum())
        rows = Crows[~Crows[:, F_].any(axis=1)][:, U]
        comp = compress_coverage(rows)
        rows = comp.rows[comp.minimal]
    else:
        rows = Crows
    return U, lin, S[np.ix_(U, U)], rows, const


def _pick(zv, free, s, S, lam, Crows, chosen, tie_tol):
    """argmax_{i free} z_i; ties within ``tie_tol`` go to the smallest objective increase."""
    uncovered = ~Crows[:, chosen].any(axis=1) if chosen else np.ones(Crows.shape[0], dtype=bool)
    useful = free & Crows[uncovered].any(axis=0)
    cand = useful if useful.any() else free
    zc = np.where(cand, zv, -np.inf)
    top = np.nonzero(cand & (zc >= zc.max() - tie_tol))[0]
    if top.size == 1:
        return int(top[0])
    F_ = np.asarray(chosen, dtype=np.int64)
    cost = s[top] + lam * np.diag(S)[top]
    if F_.size:
        cost = cost + lam * (S[np.ix_(F_, top)].sum(axis=0) + S[np.ix_(top, F_)].sum(axis=1))
    return int(top[np.argmin(cost)])


def select_views(
    scores: np.ndarray,
    consistency: np.ndarray,
    coverage: np.ndarray,
    lam: float = LAM_DEFAULT,
    *,
    solver: Literal["SCS", "CLARABEL"] = "SCS",
    fixed: Iterable[int] = (),
    formulation: Literal["reduced", "masked"] = "reduced",
    eps: float = 1e-4,
    max_rounds: int | None = None,
    batch_integral: bool = True,
    integral_tol: float = 1e-3,
    accept_inaccurate: bool = True,
    tie_tol: float = 0.05,
    prune: bool = True,
) -> SelectionResult:
    """Select views by the paper's sequential SDP (Eq. SDP:Cons).

    Parameters
    ----------
    scores : (n,) float
        Image scores ``s(I_i)`` (small = good), e.g. from
        :func:`consistentex.select.scores.image_scores`.
    consistency : (n, n) float
        ``S_ij = s(I_i, I_j)`` (small = consistent, 0 where the views do not overlap).
    coverage : (faces, n) bool
        ``C_fi`` = face f is seen well by view i. Faces with an all-False row are left out and
        reported in ``uncovered_faces``.
    lam : float >= 0
        Weight of the consistency term.
    solver : 'SCS' | 'CLARABEL'
    fixed : iterable of int
        Views selected from the start (``I_f``'s initial value).
    formulation : 'reduced' | 'masked'
        'masked' is the paper's program verbatim, built once with the fixed set as a cvxpy
        Parameter (DPP; later rounds skip canonicalization and warm-start). 'reduced' (default)
        solves the same program with the fixed views eliminated (see :func:`_reduced_round`):
        the same optimum, but SCS needs 2-10x fewer iterations in later rounds, where the
        masked program's optimum sits on a degenerate face of the PSD cone.
    eps : float
        Solver tolerance (SCS eps_abs = eps_rel; Clarabel gap and feasibility tolerances).
    max_rounds : int or None
        Raise ``SolverError`` if coverage is not reached after this many rounds (None: n).
    batch_integral : bool
        When a round's z is integral within ``integral_tol`` and its ones cover every face,
        fix all of them at once (the sequential procedure would reach the same set, up to ties).
    accept_inaccurate : bool
        Accept cvxpy's 'optimal_inaccurate' (only argmax z is used); otherwise it raises.
    tie_tol : float >= 0
        Views whose relaxed z is within ``tie_tol`` of the round's largest free z count as tied
        for the argmax; among them the round fixes the one whose addition raises the integer
        objective least (``s_i + lam sum_{j in I_f} (S_ij + S_ji)``), lowest index on equal
        cost. Set-cover relaxations are typically half-integral (many z_i = 0.5 exactly, e.g.
        two views sharing a face), where a plain argmax picks by index. Only views that cover
        a not yet covered face are candidates.
    prune : bool
        After coverage is reached, drop fixed views (not in ``fixed``) whose removal keeps
        every face covered, costliest first (each removal lowers the objective since s, S >=
        0): views fixed early can become redundant once later views cover their faces.

    Returns
    -------
    SelectionResult
    """
    t0 = time.perf_counter()
    fn = "select_views"
    s, S, lam, rows, fx = _validate(fn, scores, consistency, coverage, lam, fixed)
    solver_u = _check_solver(fn, solver, formulation)
    n = s.shape[0]
    Crows = rows.rows[rows.minimal]
    max_rounds = n if max_rounds is None else int(max_rounds)
    chosen = list(fx)
    log = _RoundLog()
    t_prep = time.perf_counter() - t0
    t_build = 0.0
    if not _covers(Crows, chosen):
        # Eq. (SDP:Cons), one round per fixed view until every coverable face is covered
        t_build = _sequential_rounds(
            fn, s, S, lam, Crows, chosen, log, solver_u=solver_u, formulation=formulation,
            eps=eps, max_rounds=max_rounds, batch_integral=batch_integral,
            integral_tol=integral_tol, accept_inaccurate=accept_inaccurate, tie_tol=tie_tol,
        )
    if prune and len(chosen) > len(fx):
        # views fixed early can become redundant once later views cover their faces
        chosen = _reverse_delete(s, S, lam, Crows, chosen, set(fx), ties=True)
    total = time.perf_counter() - t0
    return SelectionResult(
        indices=tuple(chosen),
        objective=selection_objective(s, S, lam, chosen),
        z_rounds=np.asarray(log.z_rounds, dtype=np.float64).reshape(len(log.z_rounds), n),
        relaxed_objectives=np.asarray(log.objs, dtype=np.float64),
        statuses=tuple(log.statuses),
        timings={"prepare": t_prep, "build": t_build, "rounds": tuple(log.round_s), "total": total},
        uncovered_faces=rows.uncovered_faces,
        n_rows=int(Crows.shape[0]),
        method="sdp",
        n_views=n,
        lam=lam,
        solver=solver_u,
    )


def _check_solver(fn: str, solver: str, formulation: str) -> str:
    """The solver's upper-case name (one of ``_SOLVERS``); ``InputError`` on an unknown solver
    or formulation."""
    solver_u = str(solver).upper()
    if solver_u not in _SOLVERS:
        raise InputError(f"{fn}: solver must be one of {_SOLVERS}, got {solver!r}")
    if formulation not in ("reduced", "masked"):
        raise InputError(f"{fn}: formulation must be 'reduced' or 'masked', got {formulation!r}")
    return solver_u


@dataclass
class _RoundLog:
    """What each SDP round of :func:`select_views` left: its ``(n,) float64`` z (fixed views
    at 1), its relaxed objective, cvxpy status and wall seconds."""

    z_rounds: list = field(default_factory=list)
    objs: list = field(default_factory=list)
    statuses: list = field(default_factory=list)
    round_s: list = field(default_factory=list)


def _sequential_rounds(fn, s, S, lam, Crows, chosen, log, *, solver_u, formulation, eps,
                       max_rounds, batch_integral, integral_tol, accept_inaccurate,
                       tie_tol) -> float:
    """Run the SDP rounds until the views of ``chosen`` cover every row of ``Crows``.

    ``s`` (n,) float64, ``S`` (n, n) float64, ``Crows`` (rows, n) bool; ``chosen`` (list of
    int) is extended in place, ``log`` (:class:`_RoundLog`) gets one entry per round. Returns
    the seconds spent building the masked problem (0.0 for 'reduced').
    """
    import cvxpy as cp

    n = s.shape[0]
    kw = _solver_kwargs(solver_u, eps)
    ok_status = {cp.OPTIMAL} | ({cp.OPTIMAL_INACCURATE} if accept_inaccurate else set())
    t_build = 0.0
    if formulation == "masked":
        tb = time.perf_counter()
        prob, z, fix = _build_problem(s, S, lam, Crows)
        t_build = time.perf_counter() - tb
    while not _covers(Crows, chosen):
        r = len(log.z_rounds) + 1
        if r > max_rounds:
            raise SolverError(
                f"{fn}: coverage not reached after max_rounds = {max_rounds} SDP rounds "
                f"(fixed {len(chosen)} of {n} views); expected max_rounds >= the views needed"
            )
        tr = time.perf_counter()
        if formulation == "masked":
            mask = np.zeros(n)
            mask[chosen] = 1.0
            fix.value = mask
            U, const = np.arange(n), 0.0
        else:
            U, lin, S_UU, rows_U, const = _reduced_round(s, S, lam, Crows, chosen)
            prob, z, fix = _build_problem(lin, S_UU, lam, rows_U)
            fix.value = np.zeros(U.shape[0])
        zu = _solve_round(fn, r, prob, z, solver_u, kw, ok_status, accept_inaccurate, log, tr)
        zv = np.ones(n)
        zv[U] = zu
        zv[chosen] = 1.0
        log.z_rounds.append(zv)
        log.objs.append(float(prob.value) + const)
        free = np.ones(n, dtype=bool)
        free[chosen] = False
        if batch_integral:
            cand = _integral_batch(zv, free, Crows, chosen, integral_tol)
            if cand is not None:
                chosen.extend(cand)
                break
        chosen.append(_pick(zv, free, s, S, lam, Crows, chosen, tie_tol))
    return t_build


def _solve_round(fn, r, prob, z, solver_u, kw, ok_status, accept_inaccurate, log, tr) -> np.ndarray:
    """Solve round ``r``'s problem and check it; returns z of its (free) views, ``(m,)
    float64``. Logs the round's wall seconds (since ``tr``) and status; ``SolverError`` when
    the solver fails or returns no finite optimum."""
    try:
        prob.solve(solver=solver_u, warm_start=True, **kw)
    except Exception as exc:  # cvxpy.SolverError and anything the solver binding raises
        text = str(exc).strip()
        msg = text.splitlines()[0] if text else ""
        raise SolverError(
            f"{fn}: round {r}: solver {solver_u} failed ({type(exc).__name__}: {msg}); "
            "expected a solved SDP"
        ) from None
    log.round_s.append(time.perf_counter() - tr)
    log.statuses.append(str(prob.status))
    zu = None if z.value is None else np.asarray(z.value, dtype=np.float64).reshape(-1)
    if prob.status not in ok_status or zu is None or not np.isfinite(zu).all():
        raise SolverError(
            f"{fn}: round {r}: solver {solver_u} returned status {prob.status!r}; "
            "expected 'optimal'" + (" or 'optimal_inaccurate'" if accept_inaccurate else "")
        )
    return zu


def _integral_batch(zv, free, Crows, chosen, integral_tol) -> list[int] | None:
    """The free views with z near 1, largest z first, when the round's ``zv`` ((n,) float64) is
    integral within ``integral_tol`` and those views complete the cover; else None."""
    near1 = zv >= 1.0 - integral_tol
    integral = bool(np.all((zv <= integral_tol) | near1))
    cand = [int(i) for i in np.argsort(-zv, kind="stable") if free[i] and near1[i]]
    if integral and _covers(Crows, chosen + cand):
        return cand
    return None


def recover_coverage(coverage: np.ndarray, chosen: Iterable[int], k: int) -> np.ndarray:
    """Coverage of the k-th covering pass: ``(F, n) bool``, True where view i (not among
    ``chosen``) covers face f and fewer than ``k`` of the ``chosen`` views cover f. Every other
    entry is False: faces already covered k times, or that no further candidate covers, drop
    out of the constraint (``select_views`` leaves all-False rows out)."""
    C = np.asarray(coverage, dtype=bool)
    idx = np.asarray(list(chosen), dtype=np.int64)
    have = C[:, idx].sum(axis=1) if idx.size else np.zeros(C.shape[0], dtype=np.int64)
    out = C.copy()
    out[:, idx] = False
    out[have >= k] = False
    return out


def select_views_redundant(
    scores: np.ndarray,
    consistency: np.ndarray,
    coverage: np.ndarray,
    redundancy: int = 1,
    *,
    face_weight: np.ndarray | None = None,
    slack: float = 0.0,
    fixed: Iterable[int] = (),
    **kwargs,
) -> SelectionResult:
    """The sequential SDP of :func:`select_views`, repeated until every face is covered
    ``redundancy`` times where its candidates allow (``redundancy = 1``: the paper exactly).

    Pass k >= 2 solves the same program (same ``s``, ``S``, ``lam``) with the views selected so
    far fixed and the constraint :func:`recover_coverage` ``(coverage, selected, k)``: every
    face that fewer than k selected views cover needs one more among its other candidates.
    So each pass adds the cheapest, most mutually consistent views that raise the coverage by
    one, and never drops a view an earlier pass chose. ``slack`` (with ``face_weight``)
    exempts the faces with the fewest further candidates in every pass >= 2, as
    :func:`~consistentex.select.scores.relax_coverage` does for the first (the caller relaxes
    ``coverage`` itself). The result carries the last pass's rounds and timings; ``timings``
    ``"passes"`` holds every pass's total. ``kwargs`` go to :func:`select_views`.

    Why more than the paper's single cover: the joint warp (Stage III c) aligns the views to
    one another, not to the geometry, so the drift left after it is the mean drift of the
    views that see a point; where one selected view sees a face its drift stays whole.
    """
    try:
        r = int(redundancy)
    except (TypeError, ValueError):
        raise InputError(f"select_views_redundant: redundancy must be an integer >= 1, got {redundancy!r}") from None
    if r < 1 or r != redundancy:
        raise InputError(f"select_views_redundant: redundancy must be an integer >= 1, got {redundancy!r}")
    res = select_views(scores, consistency, coverage, fixed=fixed, **kwargs)
    passes = [res.timings["total"]]
    C = np.asarray(coverage, dtype=bool)
    for k in range(2, r + 1):
        Ck = recover_coverage(C, res.indices, k)
        if slack > 0 and Ck.any():
            w = np.ones(C.shape[0]) if face_weight is None else face_weight
            Ck = relax_coverage(Ck, w, slack)
        if not Ck.any():
            break
        res = select_views(scores, consistency, Ck, fixed=res.indices, **kwargs)
        passes.append(res.timings["total"])
    res.timings["passes"] = tuple(passes)
    res.timings["total"] = float(sum(passes))
    return res


# --------------------------------------------------------------------------------------------
# baselines


def greedy_select(
    scores: np.ndarray,
    consistency: np.ndarray,
    coverage: np.ndarray,
    lam: float = LAM_DEFAULT,
    *,
    fixed: Iterable[int] = (),
    prune: bool = True,
) -> SelectionResult:
    """Greedy weighted set cover of the same objective (baseline).

    Repeatedly adds the view minimizing
    ``(s_i + lam (S_ii + sum_{j selected} (S_ij + S_ji))) / (faces it newly covers)``
    (faces counted with multiplicity, i.e. identical coverage rows weighted by how many faces
    share them) until every coverable face is covered. Ties: lowest index. With ``prune``,
    a reverse-delete pass then drops selected views (not in ``fixed``), costliest marginal
    contribution first, while coverage holds and the objective decreases.
    """
    t0 = time.perf_counter()
    s, S, lam, rows, fx = _validate("greedy_select", scores, consistency, coverage, lam, fixed)
    R = rows.rows
    w = rows.face_counts.astype(np.float64)
    chosen = list(fx)
    covered = R[:, chosen].any(axis=1) if chosen else np.zeros(R.shape[0], dtype=bool)
    pair = np.zeros(s.shape[0])
    for j in chosen:
        pair += S[:, j] + S[j, :]
    while not covered.all():
        gain = (R & ~covered[:, None]).T.astype(np.float64) @ w  # (n,)
        cost = s + lam * (np.diag(S) + pair)
        gain[chosen] = 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(gain > 0, cost / gain, np.inf)
        i = int(np.argmin(ratio))
        chosen.append(i)
        covered |= R[:, i]
        pair += S[:, i] + S[i, :]
    if prune:
        chosen = _reverse_delete(s, S, lam, R, chosen, set(fx))
    return SelectionResult(
        indices=tuple(chosen),
        objective=selection_objective(s, S, lam, chosen),
        z_rounds=np.zeros((0, s.shape[0])),
        relaxed_objectives=np.zeros(0),
        statuses=(),
        timings={"total": time.perf_counter() - t0},
        uncovered_faces=rows.uncovered_faces,
        n_rows=int(R.shape[0]),
        method="greedy",
        n_views=int(s.shape[0]),
        lam=lam,
    )


def _reverse_delete(s, S, lam, R, chosen, keep, ties: bool = False):
    """Drop views while coverage holds and the objective decreases (``ties``: or stays equal,
    preferring fewer views), largest decrease first."""
    chosen = list(chosen)
    while True:
        best_gain, best_i = (-1e-12 if ties else 0.0), None
        for i in chosen:
            if i in keep:
                continue
            rest = [j for j in chosen if j != i]
            if not _covers(R, rest):
                continue
            gain = selection_objective(s, S, lam, chosen) - selection_objective(s, S, lam, rest)
            if gain > best_gain + (0.0 if ties and best_i is None else 1e-15):
                best_gain, best_i = gain, i
        if best_i is None:
            return chosen
        chosen.remove(best_i)


def brute_force_select(
    scores: np.ndarray,
    consistency: np.ndarray,
    coverage: np.ndarray,
    lam: float = LAM_DEFAULT,
    *,
    fixed: Iterable[int] = (),
) -> SelectionResult:
    """Integer optimum of Eq. (View:Select:Form) by enumerating all 2^n subsets (n <= 16).

    Ties between optimal subsets go to the one enumerated first (fewest views, then
    lexicographically smallest indices). ``indices`` are sorted, ``fixed`` first.
    """
    t0 = time.perf_counter()
    fn = "brute_force_select"
    s, S, lam, rows, fx = _validate(fn, scores, consistency, coverage, lam, fixed)
    n = s.shape[0]
    if n > BRUTE_FORCE_MAX_N:
        raise InputError(f"{fn}: n = {n} views is too many to enumerate; expected n <= {BRUTE_FORCE_MAX_N}")
    R = rows.rows[rows.minimal].astype(np.float64)
    best_set = None
    fset = set(fx)
    codes = np.arange(1 << n, dtype=np.int64)
    Z = ((codes[:, None] >> np.arange(n)) & 1).astype(np.float64)  # (2^n, n)
    feasible = ((Z @ R.T) >= 1).all(axis=1)
    if fx:
        feasible &= Z[:, fx].all(axis=1)
    obj = Z @ s + lam * np.einsum("ki,ij,kj->k", Z, S, Z)
    obj[~feasible] = np.inf
    size = Z.sum(axis=1)
    # lexicographic tie-break: by objective (within 1e-12), then size, then index tuple
    cand = np.nonzero(obj <= obj.min() + 1e-12)[0]
    best_key = None
    for k in cand:
        idx = tuple(int(i) for i in np.nonzero(Z[k])[0])
        key = (size[k], idx)
        if best_key is None or key < best_key:
            best_key, best_set = key, idx
    ordered = list(fx) + [i for i in best_set if i not in fset]
    return SelectionResult(
        indices=tuple(ordered),
        objective=selection_objective(s, S, lam, ordered),
        z_rounds=np.zeros((0, n)),
        relaxed_objectives=np.zeros(0),
        statuses=(),
        timings={"total": time.perf_counter() - t0},
        uncovered_faces=rows.uncovered_faces,
        n_rows=int(R.shape[0]),
        method="brute_force",
        n_views=n,
        lam=lam,
    )
