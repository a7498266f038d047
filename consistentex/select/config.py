"""Configuration of Stage II (view selection): pydantic only (no numba), so that ``import
consistentex.config`` stays fast; :mod:`consistentex.select.scores` imports it from here under
the same name."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

#: lambda of Eq. (View:Select:Form) that ships (SelectConfig.lam).
LAM_DEFAULT = 0.25


class SelectConfig(BaseModel):
    """Configuration of Stage II (view selection). Defaults are the paper's values where it
    gives one (t = 20) and measured choices elsewhere (documented per field)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    lam: float = Field(
        LAM_DEFAULT,
        ge=0.0,
        description="lambda of Eq. (View:Select:Form): weight of the consistency term "
        "z^T S z against the image scores s^T z. With consistency_normalize='minmax' both s and "
        "the overlapping entries of S lie in [0, 1]; a selected view then pays s_i plus "
        "2 lam sum_j S_ij over the selected views it overlaps (typically 3-8 of them), so "
        "lam = 0.25 gives the two terms about equal weight (measured in "
        "benchmarks/bench_select.py, section 'real').",
    )
    percentile: float = Field(
        20.0,
        gt=0.0,
        lt=100.0,
        description="t of the image score: s'(I) is the t-th percentile of p(v, c(v, I)) over "
        "the reliably seen vertices of I; the paper's t = 20. A region of changed content "
        "that covers fewer than t % of a view's vertices barely moves the t-th percentile: on "
        "the synthetic candidates (15 % of the object changed, 3-27 % of a view's vertices) "
        "t = 10 separated corrupted from clean views better (ROC AUC 0.84 against 0.76 at "
        "t = 20; benchmarks/bench_select.py). That is measured on our own perturbation, so the "
        "default stays the paper's value.",
    )
    score_domain: Literal["log", "density"] = Field(
        "log",
        description="Which values of p enter the min-max normalization of s(I). 'density' is "
        "the paper verbatim: s'(I) is the percentile of p itself. p is a Gaussian density whose "
        "exponent spans tens of units across views, so one view's s' dominates s_max and every "
        "other view scores ~1 (measured on spot: 20 of 26 views at s = 1.00). 'log' takes the "
        "same percentile of log p (the percentile commutes with the monotone log, so every "
        "view's ranking of its vertices is unchanged) and normalizes that.",
    )
    score_min_cos: float = Field(
        0.5,
        ge=-1.0,
        le=1.0,
        description="Reliable samples: a vertex's color in view I enters mean shift, s(I) and "
        "S only when the cosine between its normal and the ray to the camera is at least this. "
        "Grazing vertices sample the silhouette, where colors mix with the background or the "
        "neighbouring surface (measured on clean renders of spot: median error 0.12 at "
        "cos < 0.2, 0.00 at cos >= 0.4).",
    )
    silhouette_margin_px: int = Field(
        1,
        ge=0,
        le=8,
        description="Reliable samples: also drop vertices that project within this many pixels "
        "of a depth discontinuity or of the background (bilinear samples there mix surfaces).",
    )
    bandwidth: float = Field(
        0.1,
        gt=0.0,
        description="Mean-shift bandwidth in sRGB [0, 1] units (radius of the flat kernel, "
        "standard deviation of the Gaussian kernel); 0.1 is about 25 / 255.",
    )
    kernel: Literal["flat", "gaussian"] = Field(
        "flat",
        description="Mean-shift kernel: 'flat' (the mean of the samples within the bandwidth, "
        "the same procedure as sklearn.cluster.MeanShift) or 'gaussian'.",
    )
    max_iter: int = Field(
        300, ge=1, description="Maximum mean-shift iterations per seed (sklearn's default)."
    )
    sigma_min: float = Field(
        0.02,
        gt=0.0,
        description="Floor of the per-vertex cluster spread sigma_v (sRGB units), so that "
        "p(v, c) does not blow up for vertices whose dominant cluster is (nearly) one color.",
    )
    min_overlap: int = Field(
        20,
        ge=1,
        description="Minimum number of vertices visible in both views i and j for the pair to "
        "count as overlapping; below it S_ij = 0 (the paper's 'do not overlap').",
    )
    consistency_normalize: Literal["minmax", "none"] = Field(
        "minmax",
        description="'minmax': S_ij of overlapping pairs mapped to [0, 1] by the smallest and "
        "largest mean color difference over overlapping pairs (the same normalization the "
        "paper gives s(I)), non-overlapping pairs stay 0; 'none': raw mean RGB distances. Raw "
        "values on renders are 0.05-0.3 with a floor set by illumination differences that "
        "every pair has, so their scale depends on the data, not on consistency.",
    )
    consistency_metric: Literal["l2", "l1"] = Field(
        "l2",
        description="Per-vertex color difference averaged into S_ij: Euclidean RGB distance "
        "('l2', in [0, sqrt(3)]) or mean absolute channel difference ('l1', in [0, 1]).",
    )
    min_area_px: float = Field(
        1.0,
        ge=0.0,
        description="Coverage: a face counts as seen by a view when its visible projected area "
        "is at least this many pixels ...",
    )
    coverage_rel_area: float = Field(
        0.25,
        ge=0.0,
        le=1.0,
        description="... and at least this fraction of its largest area over the views that see "
        "it at cos >= min_cos (resolution-relative: 0.25 = at least half the best view's "
        "linear resolution) ...",
    )
    coverage_slack: float = Field(
        0.01,
        ge=0.0,
        lt=1.0,
        description="Fraction of the visible surface (faces weighted by their best view's "
        "pixel area) that the coverage constraint may leave out: faces with the fewest covering "
        "views go first (groups of faces with the same covering views together, smaller "
        "groups first). Without it a sliver of a few faces that only one candidate sees well "
        "forces that candidate in, whatever its scores (measured: 10 of spot's 26 views were "
        "forced this way, most by fewer than 1 % of the surface). Left-out faces are still "
        "textured from any selected view that sees them; they are reported as uncovered.",
    )
    min_cos: float = Field(
        0.3,
        ge=-1.0,
        le=1.0,
        description="... and the cosine between its normal and the ray to the camera is at "
        "least this (0.3 is about 73 degrees from head-on). An absolute area threshold "
        "alone does not scale with the image size: at 256 px, 4 px left 12 % of spot's faces "
        "uncovered and let 337 faces force single views in; relative to the best view, 16 and "
        "62.",
    )
    solver: Literal["SCS", "CLARABEL"] = Field(
        "SCS",
        description="cvxpy solver of the SDP. SCS (first order) is the default: at n = 48 it "
        "solves a round in tens of milliseconds while Clarabel (interior point) takes seconds "
        "(see benchmarks/bench_select.py).",
    )
    formulation: Literal["reduced", "masked"] = Field(
        "reduced",
        description="SDP formulation per round: 'masked' is the paper's program with the fixed "
        "set as a cvxpy Parameter (built once); 'reduced' eliminates the fixed views (same "
        "optimum, fewer solver iterations). See select_views.",
    )
    solver_eps: float = Field(
        1e-4,
        gt=0.0,
        description="Relative and absolute tolerance passed to the solver.",
    )
    max_rounds: int | None = Field(
        None,
        ge=1,
        description="Maximum number of SDP rounds (None: n, which always suffices because each "
        "round fixes one more view).",
    )
    batch_integral: bool = Field(
        True,
        description="When a round's relaxed z is integral (within integral_tol) and its ones "
        "cover every face, fix them all at once instead of one per round. The sequential "
        "procedure would fix the same views (an integral optimum stays optimal when the "
        "feasible set shrinks to it), up to ties between optima; it only saves rounds.",
    )
    integral_tol: float = Field(
        1e-3, gt=0.0, lt=0.5, description="Tolerance of batch_integral."
    )
    tie_tol: float = Field(
        0.05,
        ge=0.0,
        lt=1.0,
        description="Round's argmax z: views within this of the largest z are tied and the "
        "one adding least to the objective is fixed (the relaxation is often half-integral, "
        "z = 0.5 on many views; see select_views).",
    )
    prune: bool = Field(
        True,
        description="After coverage, drop selected views that have become redundant (their "
        "removal keeps coverage and, with s, S >= 0, never raises the objective).",
    )

    redundancy: int = Field(
        3,
        ge=1,
        le=8,
        description="Cover every face this many times where its candidates allow: after the "
        "paper's sequential SDP covers the mesh once (redundancy 1 = the paper), each further "
        "pass runs the same SDP with the views selected so far fixed, over the faces that fewer "
        "than k selected views cover and only their other candidates (coverage_slack applies "
        "again). The joint warp aligns the views to one another, not to the geometry, so what "
        "remains of the drift is the mean drift of the views that see a point: where one "
        "selected view sees a face, its drift stays whole (192 px, all perturbations, seed 0: mean "
        "held-out PSNR over spot, mug, duck and bell pepper 29.22 dB against 27.73 with the "
        "single cover; benchmarks/results/ablation_redundant.json).",
    )

    outlier_z: float | None = Field(
        6.0,
        gt=0.0,
        description="Candidates whose median colour difference to the views they overlap lies "
        "more than this many robust standard deviations (1.4826 MAD, at least 0.01) above the "
        "median view's are left out of the selection, all its passes "
        "(consistentex.select.scores.outlier_views; metrics.json 'outlier_views'); faces that "
        "only they cover are left uncovered (filled from their neighbours in the bake). None: "
        "every candidate enters the SDP (the paper). Why: the triple cover kept every "
        "candidate, wrong ones included: on bench_foreign.py's views (spot, 192 px) with 3 of "
        "26 views of another texture, Stage II scored those 3 views worst, yet all 26 were "
        "selected; on the duck the paper's first cover needed one of them. Robust scores of "
        "that case: the 3 wrong views 89-146, the others at most 2.2; over clean views, "
        "whole-view exposure, gamma, shift and blur and our synthetic perturbations at most "
        "4.7, except one view with a changed region at 8.2.",
    )

    def sdp_kwargs(self) -> dict:
        """Keyword arguments of :func:`consistentex.select.sdp.select_views` from this config."""
        return dict(
            lam=self.lam,
            solver=self.solver,
            formulation=self.formulation,
            eps=self.solver_eps,
            max_rounds=self.max_rounds,
            batch_integral=self.batch_integral,
            integral_tol=self.integral_tol,
            tie_tol=self.tie_tol,
            prune=self.prune,
        )
