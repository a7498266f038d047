"""Configuration of Stage IV (the per-face MRF and its TRW-S solve) and of the MVS-Texturing
baseline: pydantic only (no numpy, cv2 or gco), so that ``import consistentex.config`` stays
fast; :mod:`consistentex.stitch.labels` and :mod:`consistentex.stitch.mvs` import them from here
under the same names."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class StitchConfig(BaseModel):
    """Stage IV: the per-face MRF (Eq. Labeling), its TRW-S solve and the focused overlaps."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    smoothness: float = Field(1.0, ge=0.0, le=100.0, description="mu of Eq. Labeling: weight of the pairwise (seam) terms against the data terms (both in [0, ~1] units per face / per mean-length edge).")
    consistency_weight: float = Field(1.0, ge=0.0, description="w_c: weight of the colour-consistency part of phi_f (1 - Gaussian of Eq. GMM:Model relative to its peak).")
    quality_weight: float = Field(0.25, ge=0.0, description="w_q: weight of the resolution/obliqueness part of phi_f (1 - normalized projected area x cosine).")
    min_cos: float = Field(0.2, ge=-1.0, le=1.0, description="A view is infeasible for a face it sees at a cosine (normal vs ray to the camera) below this; grazing samples mix surfaces.")
    seam_cost: float = Field(0.02, ge=0.0, description="Constant part of phi_ff' for different labels: even colour-identical seams cost a little, which keeps the labeling from fragmenting.")
    edge_samples: int = Field(3, ge=1, le=16, description="Points per shared edge (equally spaced, endpoints excluded) where the two labels' colours are compared.")
    sharpness_weight: float = Field(
        0.0, ge=0.0, le=100.0,
        description="w_s: weight of a per-view sharpness part w_s * (1 - rho_k) of phi_f, rho_k the view's contrast over "
                    "sharpness_scale_px relative to the other views' (labels.view_sharpness). 0: off.")
    sharpness_scale_px: float = Field(2.0, gt=0.0, le=16.0, description="Distance in pixels (median over the views) between the two surface points of a sharpness sample.")
    bandwidth: float = Field(0.1, gt=0.0, description="Mean-shift bandwidth (sRGB [0, 1]) of the per-face colour modes (Stage II's value).")
    sigma_min: float = Field(0.03, gt=0.0, description="Floor of the per-face colour spread sigma_f (sRGB units): views within about 2 sigma_min of the face's mode cost little.")
    max_iterations: int = Field(60, ge=1, le=10_000, description="TRW-S iteration limit.")
    tol: float = Field(1e-5, ge=0.0, description="TRW-S stops when (energy - lower bound) / |energy| or the bound's relative gain per iteration is below this.")
    cut_dilation_px: int = Field(20, ge=0, le=256, description="l of Sec. 3.4: pixels by which the rendered cut between two views is dilated to make the next focused overlaps O_ij.")


class MvsConfig(BaseModel):
    """MVS-Texturing view selection. Defaults are the authors' values except data_term,
    outlier_removal and outlier_init (benchmarks/README.md says why)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    data_term: Literal["gmi", "area"] = Field(
        "area", description="Face quality per view: 'area' = the face's pixel count (texrecon -d area); 'gmi' = the integral of "
                            "the gradient magnitude over its pixels (the MVS-Texturing paper's term, texrecon's default).")
    smoothness: float = Field(
        1.0, ge=0.0, le=100.0, description="Potts weight w per pair of adjacent faces with different labels, relative to the data cost in [0, 1].")
    quality_percentile: float = Field(
        0.995, gt=0.0, le=1.0, description="Qualities are clamped to this quantile over all feasible (face, view) pairs before normalizing to [0, 1].")
    outlier_removal: Literal["none", "gauss_clamping", "gauss_damping"] = Field(
        "gauss_damping", description="Photo-consistency check (Sec. 3.1): 'gauss_clamping' makes rejected views infeasible, "
                                     "'gauss_damping' scales qualities by the Gaussian of a 5x wider covariance; the authors' CLI default is 'none'.")
    outlier_threshold: float = Field(
        6e-3, gt=0.0, lt=1.0, description="Views whose unnormalized Gaussian value exp(-d^2/2) of the Mahalanobis distance d is below this are outliers (6e-3 <=> d > 3.2).")
    outlier_min_covariance: float = Field(
        5e-4, ge=0.0, description="When every entry of the inliers' colour covariance is below this, stop and reject the current outliers.")
    outlier_iterations: int = Field(10, ge=1, le=100, description="Iterations of the inlier-set refinement.")
    outlier_min_inliers: int = Field(4, ge=2, le=100, description="Fewer inliers than this: give up on the face and reject nothing.")
    outlier_init: Literal["all", "median"] = Field(
        "median", description="Start set of inliers: 'all' views that see the face (the authors'; then fewer than 12 views reject "
                    "nothing) or 'median', those within 3.2 robust standard deviations of the per-channel median.")
    outlier_color_space: Literal["ycbcr", "rgb"] = Field(
        "ycbcr", description="Colour space of the per-face mean colours (the authors' code uses YCbCr, BT.601, in [0, 1]).")
    subpixel_faces: bool = Field(
        True, description="Faces smaller than a pixel of a view are still seen there when their centroid passes the depth test, with analytic area and centroid colour (as the authors' code does). Needs cameras.")
    erode_silhouette: bool = Field(
        True, description="For 'gmi', ignore the gradient at pixels next to background, where the silhouette edge would reward grazing views (the authors erode the validity mask for the same reason).")
    solver: Literal["alpha_expansion", "icm"] = Field(
        "alpha_expansion", description="MRF solver: GCO alpha-expansion (gco-wrapper) or iterated conditional modes (reference, weaker).")
    max_iterations: int = Field(-1, ge=-1, description="Alpha-expansion cycles (-1: until no move lowers the energy); ICM sweeps when >0, else 50.")
    cost_scale: int = Field(10_000, ge=100, le=1_000_000, description="Integer units per unit of cost in GCO (it solves on int32 costs); lowered automatically when a term would overflow.")
