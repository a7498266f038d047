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
    gives one (t = 20) and measured choices elsewhere (benchmarks/README.md says why)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    lam: float = Field(
        LAM_DEFAULT,
        ge=0.0,
        description="lambda of Eq. (View:Select:Form): weight of the consistency term "
        "z^T S z against the image scores s^T z (the paper gives no value).",
    )
    percentile: float = Field(
        20.0,
        gt=0.0,
        lt=100.0,
        description="t of the image score: s'(I) is the t-th percentile of p(v, c(v, I)) over "
        "the reliably seen vertices of I; the paper's t = 20.",
    )
    score_domain: Literal["log", "density"] = Field(
        "log",
        description="Which values of p enter the min-max normalization of s(I): 'log' takes "
        "the percentile of log p (the same ranking), 'density' that of p itself (the paper verbatim).",
    )
    score_min_cos: float = Field(
        0.5,
        ge=-1.0,
        le=1.0,
        description="Reliable samples: a vertex's colour in view I enters mean shift, s(I) and "
        "S only when the cosine between its normal and the ray to the camera is at least this.",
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
        300, ge=1, description="Maximum mean-shift iterations per seed (sklearn's default).",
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
        "largest mean colour difference over overlapping pairs (others stay 0); 'none': raw mean RGB distances.",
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
        description="Fraction of the visible surface (area-weighted) that the coverage constraint "
        "may leave out, faces with the fewest covering views first; they are still textured, reported as uncovered.",
    )
    min_cos: float = Field(
        0.3,
        ge=-1.0,
        le=1.0,
        description="... and the cosine between its normal and the ray to the camera is at "
        "least this (0.3 is about 73 degrees from head-on).",
    )
    solver: Literal["SCS", "CLARABEL"] = Field(
        "SCS",
        description="cvxpy solver of the SDP: SCS (first order, the fast one here) or CLARABEL "
        "(interior point).",
    )
    formulation: Literal["reduced", "masked"] = Field(
        "reduced",
        description="SDP formulation per round: 'masked', the paper's program with the fixed "
        "set as a cvxpy Parameter; 'reduced' eliminates the fixed views (same optimum, fewer iterations).",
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
        "cover every face, fix them all at once instead of one per round (the same views, fewer rounds).",
    )
    integral_tol: float = Field(
        1e-3, gt=0.0, lt=0.5, description="Tolerance of batch_integral.",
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
        description="Cover every face this many times where its candidates allow (1 = the paper): "
        "each pass after the first reruns the SDP with the views selected so far fixed, over the faces covered fewer times.",
    )

    outlier_z: float | None = Field(
        6.0,
        gt=0.0,
        description="Leave out candidates whose median colour difference to the views they overlap is "
        "more than this many robust standard deviations above the median view's. None: all enter the SDP (the paper).",
    )

    views: bool | None = Field(
        None,
        description="Whether the sequential SDP (and the outlier rule before it) drops whole views (the paper). false: every "
                    "candidate is kept and only their regions are selected (selection.regions). Unset: false for 'full' "
                    "(measured better: benchmarks/README.md, 'Selection of view regions'), true for a baseline run with --select.")
    regions: bool = Field(
        True,
        description="Selection of view regions (not in the paper): after the colour adjustment, the regions of a selected view "
                    "whose colour a strict majority of the other views contradicts are cut out of that view for the flows, the warp, "
                    "the labels and the bake, and the colours are adjusted again without them (consistentex.select.regions). "
                    "Runs with the selection ('--no-select' turns both off) and Stage III (not with '--no-align').")
    region_threshold: float = Field(
        0.1, gt=0.0, le=1.0,
        description="Two views disagree at a surface point when their blurred, colour-adjusted colours there are more than "
                    "this far apart (Euclidean RGB distance, sRGB in [0, 1]; 0.1 is the mean-shift bandwidth).")
    region_blur_px: float = Field(
        2.5, ge=0.0, le=20.0,
        description="Gaussian sigma (pixels) of the blur before the comparison: a drift of a few pixels moves edges, "
                    "not the local mean colour; regions thinner than about 4 sigma are dropped as drift at edges.")
    region_tolerance_px: int = Field(
        2, ge=0, le=32,
        description="A view agrees with another at a point when its colour is within region_threshold of any colour the "
                    "other has within this many pixels (views drift against each other by a few pixels).")
    region_min_fraction: float = Field(
        0.01, gt=0.0, lt=1.0,
        description="A region is cut out only when it covers at least this fraction of the view's object pixels.")
    region_min_others: int = Field(
        2, ge=2, le=16,
        description="A point is judged only where at least this many other views see it (two views alone cannot say "
                    "which of them is wrong).")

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
