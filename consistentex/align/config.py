"""Configuration of Stage III: SIFT Flow (b), colour adjustment (a), the joint warp (c), the
pairwise alignment, and of where distributed work runs.

Only pydantic here (no numpy, numba or scipy), so that ``import consistentex.config`` and the
CLI's checks of bad input stay fast; the algorithm modules (``sift_flow``, ``color``, ``warp``)
import their config from here under the same names.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from consistentex.errors import ConfigError
from consistentex.tolerances import ERODE_PX


class SiftFlowConfig(BaseModel):
    """Parameters of SIFT Flow. The energy's parameters (alpha, d, eta, windows, levels, cells)
    are the released code's; the descriptor floors, illumination normalization, iteration
    schedule and final refinement are this module's (see module doc). The released code's
    behaviour: ``noise_floor=0, illumination_sigma=0, iteration_schedule="original",
    n_iterations=30, n_top_iterations=60, fill_smoothness=0, bp_finest_level=0``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    cell_size: int = Field(3, ge=1, description="Side of one of the 4x4 SIFT cells, pixels (original: cellsize=3).")
    presmooth_sigma: float = Field(
        1.0, ge=0.0, description="Sigma of the 7x7 Gaussian applied to the image before SIFT (original: 1)."
    )
    sift_truncation: float = Field(
        0.2, gt=0.0, le=1.0, description="Clamp of normalized descriptor entries before renormalization (Lowe: 0.2)."
    )
    noise_floor: float = Field(
        1.0, ge=0.0,
        description="Contrast floor of the descriptor normalization in units of the image's estimated noise (dense_sift.contrast_floor); 0: the original's fixed 0.01.",
    )
    relative_floor: float = Field(
        0.0, ge=0.0, lt=1.0,
        description="Contrast floor of the descriptor normalization relative to the image's 90th-percentile descriptor norm (dense_sift); 0: off.",
    )
    illumination_sigma: float = Field(
        8.0, ge=0.0,
        description="Sigma, pixels, of the log-domain high-pass that removes smooth gain fields before SIFT (dense_sift.illumination_normalize); 0: off (original).",
    )
    n_levels: int = Field(
        4, ge=1, le=8, description="Pyramid levels (original: 4); fewer are used when the top would be too small."
    )
    min_top_size: int = Field(8, ge=2, description="Smallest side, pixels, the pyramid top may have.")
    alpha: float = Field(
        2.0, ge=0.0, description="Weight of the truncated-L1 smoothness per pixel of flow difference (original: 2*255 in 0..255 units)."
    )
    d: float = Field(
        40.0, ge=0.0, description="Truncation of each smoothness term alpha*|du| (original: 40*255 in 0..255 units)."
    )
    eta: float = Field(
        0.005, ge=0.0, description="Weight of the small-displacement term eta*(|u|+|v|) at full resolution (original gamma: 0.005*255)."
    )
    data_threshold: float | None = Field(
        None,
        gt=0.0,
        description="Truncation t of the L1 data term, in uint8/255 units; None: the median window cost of each level (as the released code's default score).",
    )
    wsize: int = Field(2, ge=1, description="Search radius around the upsampled coarse flow at lower levels, pixels (original: 2).")
    top_wsize: int = Field(10, ge=1, description="Search radius at the top level, top-level pixels (original: 10).")
    n_top_iterations: int = Field(40, ge=1, description="BP iterations at the top level (original: 60).")
    n_iterations: int = Field(
        8, ge=1, description="BP iterations at the finest level; coarser levels per iteration_schedule (original: 30)."
    )
    iteration_schedule: Literal["coarse_heavy", "original"] = Field(
        "coarse_heavy",
        description="BP iterations of the non-top levels: 'coarse_heavy' = min(n_top_iterations, n_iterations * 2**level); "
                    "'original' = linspace(n_iterations, 0.6 n_iterations).",
    )
    bp_finest_level: int = Field(
        1, ge=0, le=7,
        description="Finest pyramid level the belief propagation runs on (0: full resolution, the original). Above 0 "
                    "the flow is interpolated to full resolution and only the sub-pixel refinement runs there.")
    subpixel: bool = Field(True, description="Refine the integer flow to sub-pixel precision (not in the original).")
    subpixel_iterations: int = Field(2, ge=0, description="Gauss-Newton iterations of the sub-pixel refinement.")
    subpixel_radius: int = Field(2, ge=0, description="Radius of the window pooling the refinement's normal equations, pixels.")
    fill_smoothness: float = Field(
        1.0, ge=0.0,
        description="Weight lam of the quadratic smoothness of the final refinement (_smooth_fill): flat regions get the membrane interpolation of reliable flow; 0: off.",
    )
    fill_residual_scale: float = Field(
        0.15, ge=0.0,
        description="Scale rho0 of the Cauchy weight 1/(1+(rho/rho0)^2) of the refinement's data model, rho the normalized descriptor residual of the match; 0: unweighted.",
    )
    fill_confidence_floor: float = Field(
        1.0, ge=0.0,
        description="Soft threshold of the trace of the refinement's data curvature (pooled descriptor-gradient energy, normalized-descriptor units): weaker curvature counts as no data; 0: off.",
    )
    fill_iterations: int = Field(10, ge=0, description="Red-black Gauss-Seidel sweeps per level of the refinement's multigrid below the coarsest.")
    subpixel_max_shift: float = Field(
        1.0, gt=0.0, description="Largest change, pixels per component, the refinement may make to the integer flow."
    )


class ColorConfig(BaseModel):
    """Stage III a: colour adjustment of the selected views (paper Sec. 3.3, "Color adjustment")."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    L: int = Field(20, ge=4, le=256, description="Control points per side of the FFD lattice spanning each image (the paper: 20).")
    mu: float = Field(1.0, ge=0.0, description="Weight of the lattice Laplacian smoothness term c^T L c (per active control; the paper's mu, value not given).")
    mu1: float = Field(
        0.05, gt=0.0,
        description="Weight of the fidelity term |c|^2 pulling the controls towards the identity c0 = c1 = 0 (per active "
                    "control); excludes the QP's trivial flat-image minimiser. Must be > 0.")
    expand: float = Field(
        0.5, ge=0.0, le=1.0,
        description="Lower bound -expand of the control weights c0, c1 (the paper: 0). Above 0 a view can also be "
                    "brightened by a gain (up to 1 + 2 expand) and offsets may be negative; colours are clipped to [0, 1].")
    color_space: Literal["srgb", "linear"] = Field(
        "srgb", description="Where the model and the residuals live: 'srgb' (the images' own values) or 'linear' (linear light).")
    stride: int | None = Field(
        None, ge=1, le=64,
        description="Step, pixels, of the grid of overlap pixels sampled for the data term. None: max(1, min(H, W) // 32).")
    erode_px: int = Field(ERODE_PX, ge=1, le=64, description="Band, pixels, along both silhouettes left out of the overlap samples (>= 1: bilinear lookups stay on the object).")
    min_overlap: float = Field(
        0.05, ge=0.0, le=1.0,
        description="A pair of views counts when one of them sees at least this fraction of the other's foreground (as align.min_overlap).")
    edge_gradient: float | None = Field(
        0.05, gt=0.0,
        description="Gradient scale of the sample weights 1 / (1 + (|grad I_i|^2 + |grad I_j|^2) / edge_gradient^2): samples on "
                    "edges weigh less. None: every sample weighs 1 (the paper's plain sum).")
    restore_global: bool = Field(
        True,
        description="After the QP, apply one per-channel gain and offset, shared by all views, that maps the adjusted "
                    "foregrounds back onto the input ones (least squares).")
    robust_scale: float | None = Field(
        0.05, gt=0.0, le=1.0,
        description="Colour distance s (working space, [0, 1]) of the Cauchy weights 1 / (1 + (e / s)^2) in the reweighted "
                    "rounds after the first solve. None: plain least squares (the paper).")
    robust_rounds: int = Field(2, ge=0, le=10, description="Reweighted solves after the first (robust_scale).")
    max_iter: int = Field(2000, ge=1, le=100000, description="Most iterations of the accelerated projected gradient solver.")
    tol: float = Field(1e-5, gt=0.0, le=1.0, description="Stop when no control changes by more than this in one iteration (control units, [0, 1]).")
    saturated: int | None = Field(
        None, ge=1, le=255,
        description="Treat a channel at or above this uint8 value as clipped: its true colour is a lower bound, so such a "
                    "sample may pull the other view's colour up, never down (a censored residual). None: every sample "
                    "two-sided (the default: censoring did not lower the error to the clean views, benchmarks/README.md).")

    def __init__(self, **data):
        try:
            super().__init__(**data)
        except ValidationError as e:
            parts = [f"{'.'.join(str(p) for p in err['loc']) or 'config'}: {err['msg']}, got {err.get('input')!r}" for err in e.errors()]
            raise ConfigError("ColorConfig " + "; ".join(parts)) from None

    def stride_for(self, height: int, width: int) -> int:
        """The effective sample stride at ``height x width``."""
        return int(self.stride) if self.stride is not None else max(1, min(height, width) // 32)


class WarpConfig(BaseModel):
    """Joint FFD warp of the selected views (Stage III c)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    L: int = Field(40, ge=4, le=256, description="Control points per side of the FFD lattice (paper: 40).")
    mu1: float = Field(2.0, ge=0.0, description="Weight of |c_i - c_i^(0)|^2, closeness to the identity (paper: 2).")
    mu2: float = Field(200.0, ge=0.0, description="Weight of Tr(d_i Lap d_i^T), lattice smoothness (paper: 200).")
    reference_pixels: int = Field(
        512 * 512, ge=1,
        description="The data term is scaled to a sum over this many pixels per view (stride^2 * reference_pixels "
                    "/ (H W) per sample), so mu1, mu2 mean the same at any resolution and stride.")
    stride: int | None = Field(
        None, ge=1, le=64,
        description="Step of the pixel grid sampled for the data term; None: max(1, round(min(hx, hy) / 4)), h the "
                    "lattice spacing.")
    gn_iterations: int = Field(5, ge=1, le=100, description="Most Gauss-Newton iterations.")
    tol: float = Field(1e-2, ge=0.0, description="Stop when an iteration lowers the objective by less than this fraction.")
    step_tol_px: float = Field(0.01, ge=0.0, description="Stop when no control moves by more than this, pixels.")
    warm_start: bool = Field(
        False, description="In iterations t >= 1, start each view's deformation from iteration t-1's and regularize "
                          "towards it (c_i^(0) of Eq. Obj:Func). false: every iteration starts at the identity (the paper).")
    confidence: Literal["none", "fb", "texture", "both"] = Field(
        "both", description="Per-pixel weight of the flow terms: forward-backward consistency ('fb'), image structure "
                            "('texture'), their product ('both') or none.")
    fb_sigma_px: float = Field(1.0, gt=0.0, description="Forward-backward error, pixels, at which the 'fb' weight is exp(-1/2).")
    texture_sigma_px: float = Field(3.0, gt=0.0, description="Gaussian window, pixels, of the structure tensor.")
    texture_tau: float = Field(
        1e-4, gt=0.0,
        description="Smallest structure-tensor eigenvalue ((intensity / px)^2, intensity in [0, 1]) at which the "
                    "'texture' weight is 1/2.")
    max_cell_jump_px: float = Field(
        4.0, gt=0.0, description="A correspondence-field cell whose corners differ by more than this (pixels) straddles "
                                 "a depth edge: terms looking it up are dropped.")
    solver: Literal["cg", "splu"] = Field(
        "cg", description="Linear solver of the normal equations: block-Jacobi preconditioned CG or SuperLU.")
    cg_rtol: float = Field(1e-3, gt=0.0, lt=1.0, description="Relative residual at which CG stops, in each Gauss-Newton step.")
    cg_maxiter: int = Field(1000, ge=1, description="Most CG iterations per Gauss-Newton step.")
    min_overlap: float = Field(
        0.05, ge=0.0, le=1.0, description="With flows=None: overlap fraction above which a pair is aligned "
                                          "(overlapping_pairs).")

    def __init__(self, **data):
        try:
            super().__init__(**data)
        except ValidationError as e:
            parts = [f"{'.'.join(str(p) for p in err['loc']) or 'config'}: {err['msg']}, got {err.get('input')!r}"
                     for err in e.errors()]
            raise ConfigError("WarpConfig " + "; ".join(parts)) from None


class RuntimeConfig(BaseModel):
    """Where the work runs, not what it computes: part of no stage's hash (nerfstudio keeps machine
    config apart the same way), so moving a run to another cluster reuses every finished stage."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    workers: int = Field(2, ge=1, le=512, description="Worker processes of the local Dask cluster (one thread each); ignored with dask_address.")
    dask_address: str | None = Field(
        None, description="Scheduler address of an existing Dask cluster (tcp://host:8786); None starts a local cluster.")
    pairs_per_task: int = Field(
        4, ge=1, le=64, description="Pairwise flows computed by one Prefect task (Stage III b); each pair still "
        "completes, and is redone after a kill, on its own.")

    warp_blocks: Literal["threads", "serial", "dask"] = Field(
        "threads", description="Where the joint warp (Stage III c) assembles its per-view normal-equation blocks: 'threads' "
        "on a thread per core of the stage's process, 'serial' in one thread, 'dask' one task per view and "
        "Gauss-Newton iteration on the run's cluster. The same result in each.")

    @field_validator("dask_address")
    @classmethod
    def _address(cls, v: str | None) -> str | None:
        if v is not None and "://" not in v:
            raise ValueError("expected a scheduler address such as tcp://host:8786")
        return v or None


class AlignConfig(BaseModel):
    """Pairwise dense alignment f_ij / f_ji of the selected views."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sift_flow: SiftFlowConfig = Field(default_factory=SiftFlowConfig, description="SIFT Flow parameters (consistentex.align.sift_flow).")
    adjusted_illumination_sigma: float | None = Field(
        0.0, ge=0.0,
        description="The sift_flow.illumination_sigma used instead when the flows see colour-adjusted views (method "
                    "'full'; flow_config); 0: plain descriptors. None: sift_flow.illumination_sigma for all views.")
    min_overlap: float = Field(
        0.05, ge=0.0, le=1.0,
        description="A pair of selected views is aligned when one of them sees at least this fraction of the other's foreground.")
    max_neighbours: int | None = Field(
        8, ge=1, le=64,
        description="Align a pair only when it is among this many largest overlaps of one of its views "
                    "(overlapping_pairs); None: every pair above min_overlap.")
    erode_px: int = Field(ERODE_PX, ge=0, le=64, description="Band, pixels, along both silhouettes left out of the flow masks.")
    flow_max_side: int | None = Field(
        None, ge=32, le=8192,
        description="A speed knob for large views: SIFT Flow on the views reduced by the smallest power of two that "
                    "brings their longer side to at most this many pixels, the flows interpolated back. None: full resolution.")

    def flow_config(self, adjusted: bool) -> SiftFlowConfig:
        """The SIFT Flow parameters for views that are colour-adjusted (``adjusted``) or raw."""
        if adjusted and self.adjusted_illumination_sigma is not None:
            return self.sift_flow.model_copy(update={"illumination_sigma": float(self.adjusted_illumination_sigma)})
        return self.sift_flow

    def stage_dict(self) -> dict:
        """What the flows depend on."""
        return self.model_dump(mode="json")
