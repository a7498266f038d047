"""The resolved configuration of one texturing run: one frozen model per stage, assembled here.

Every field is documented where it is defined (``RigConfig`` in :mod:`consistentex.rig`,
``PerturbConfig`` in :mod:`consistentex.perturb`, ``SelectConfig`` in
:mod:`consistentex.select.config`, ``StitchConfig`` and ``MvsConfig`` in
:mod:`consistentex.stitch.config`, ``AlignConfig`` in :mod:`consistentex.align.config`); the
defaults are the paper's values where it gives one. The defaults that differ from the paper, and
the measurements behind them, are listed in ``benchmarks/README.md``. The resolved config is
written to ``config.yaml`` of every run and each stage's hash is part of its completion marker in
the run store.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from . import __version__
# Each config model from its light module (pydantic only): importing this module loads no
# numba, scipy or cv2, so the CLI answers bad input fast.
from .align.config import AlignConfig, ColorConfig, RuntimeConfig, WarpConfig
from .errors import ConfigError
from .hashing import stable_hash
from .generate.config import GenerateConfig
from .perturb import PerturbConfig
from .presets import METHOD_DEFAULTS, method_default
from .rig import RigConfig
from .select.config import SelectConfig
from .stitch.config import MvsConfig, StitchConfig

METHODS = ("full", "average", "best-view", "mvs")


class BakeConfig(BaseModel):
    """Texture atlas and baking."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    size: int = Field(1024, ge=64, le=8192, description="Texture atlas width and height in texels.")
    gutter: int = Field(4, ge=0, le=64, description="Texels of padding grown around every UV island.")
    use_existing_uv: bool = Field(True, description="Keep the mesh's own UVs when they are valid; otherwise unwrap with xatlas.")
    blend_sigma: float | None = Field(
        None, ge=0.0, le=1.0,
        description="Colour distance (sRGB, [0, 1]) within which other selected views are blended into a face's "
                    "labelled view; 0: the labelled view alone (the paper). Unset: 0.1 for 'full', 0 for the baselines.")
    through_warp: bool = Field(
        True,
        description="Method 'full': sample the colour-adjusted views through the final warp's displacement field (one "
                    "resampling per texel) instead of the warped images (two). false: the warped images.")
    seam_leveling: bool | None = Field(None, description="For the methods that bake one view per face ('mvs', 'full', 'best-view'): MVS-Texturing's global seam leveling (per-vertex colour offsets) after the labels. Unset: on for 'mvs', off for the others.")


class EvalConfig(BaseModel):
    """Measurement against ground truth (synthetic runs)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    held_out_views: int = Field(8, ge=0, le=64, description="Held-out viewpoints (not among the candidates) rendered for PSNR/SSIM.")
    consensus: bool = Field(True, description="Synthetic runs with illumination or drift: also score the truth with only the selected views' common illumination and drift (consistentex.consensus): metrics.json 'consensus_psnr'.")


class AlternationConfig(BaseModel):
    """The bounded loop of Stage III (alignment) and Stage IV (stitching), paper Sec. 3.4."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    iterations: int = Field(1, ge=1, le=10, description="At most this many alternations of alignment and stitching (the paper: typically 2-3; 3 restores it). 1 = no alternation, the default: on the 60-case sweep one iteration measured +0.09 dB [-0.03, +0.21] against three, at less cost (benchmarks/README.md).")
    tol: float = Field(0.005, ge=0.0, le=1.0, description="Stop early when the labels change on fewer than this fraction of the labelled faces between two alternations.")
    align: bool = Field(True, description="Run Stage III (colour adjustment, pairwise flows, joint warp) before each stitching; false = labels on the raw selected views (the 'no alignment' ablation).")
    reflow: bool = Field(False, description="Recompute the pairwise SIFT flows in every alternation over the focused overlaps (the paper's loop). false: iterations t >= 1 reuse iteration 0's flows, restricted to the focused overlaps.")
    residual: bool = Field(False, description="Iterations t >= 1 refine iteration t-1's warp: the pairwise SIFT flows are computed again on the focused overlaps between the views as t-1 warped them (the residual misalignment at the cuts), and t's displacement is t-1's composed with the correction the joint warp solves from them. false: every iteration warps the adjusted views afresh.")

    @property
    def flows_each_iteration(self) -> bool:
        """Whether iterations t >= 1 compute pair flows of their own (``reflow`` or ``residual``)."""
        return self.reflow or self.residual


class RunConfig(BaseModel):
    """Everything one run of ``texture_mesh`` depends on."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    method: Literal["full", "average", "best-view", "mvs"] = Field(
        "full", description="How faces get their colour: 'full' (the paper: selection, then alignment alternating with TRW-S stitching) or a baseline: 'average', 'best-view', 'mvs' (MVS-Texturing).")
    select: bool = Field(False, description="Whether Stage II runs: for 'full' the selection of view regions (and with selection.views the sequential SDP's of whole views), for a baseline the SDP; its parameters are the 'selection' section. Unset: on for 'full', off for the baselines ('--no-select' is the 'no selection' ablation of 'full').")
    seed: int = Field(0, ge=0, description="Seed of everything random (synthetic perturbations, procedural texture).")
    max_faces: int = Field(2_000_000, ge=1, description="Refuse meshes with more faces than this.")
    allow_missing_texture: bool = Field(False, description="A texture image named in an OBJ's MTL but missing: give those faces the material's base colour (with a warning) instead of refusing the mesh.")
    rig: RigConfig = Field(default_factory=RigConfig, description="Candidate cameras (synthetic runs).")
    perturb: PerturbConfig = Field(default_factory=PerturbConfig, description="Synthetic inconsistencies of the candidates.")
    generate: GenerateConfig = Field(default_factory=GenerateConfig, description="Stage I by depth-conditioned diffusion in three phases (--prompt).")
    selection: SelectConfig = Field(default_factory=SelectConfig, description="Stage II view selection.")
    mvs: MvsConfig = Field(default_factory=MvsConfig, description="MVS-Texturing labeling (method 'mvs' and 'best-view' data term).")
    alternation: AlternationConfig = Field(default_factory=AlternationConfig, description="The bounded alternation of Stage III and Stage IV (method 'full').")
    color: ColorConfig = Field(default_factory=ColorConfig, description="Stage III a colour adjustment (method 'full').")
    align: AlignConfig = Field(default_factory=AlignConfig, description="Stage III b only: the pairwise SIFT flows (Stage III a is 'color', III c 'warp'; whether Stage III runs: alternation.align).")
    warp: WarpConfig = Field(default_factory=WarpConfig, description="Stage III c joint FFD warp (method 'full').")
    stitch: StitchConfig = Field(default_factory=StitchConfig, description="Stage IV per-face MRF (TRW-S) and focused overlaps (method 'full').")
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig, description="Where distributed work runs (Dask workers or scheduler address); part of no stage's hash.")
    bake: BakeConfig = Field(default_factory=BakeConfig, description="Atlas and baking.")
    eval: EvalConfig = Field(default_factory=EvalConfig, description="Evaluation against ground truth.")

    @model_validator(mode="before")
    @classmethod
    def _defaults_follow_method(cls, data: Any) -> Any:
        # Fields left unset (None) take their method's default (consistentex.presets.METHOD_DEFAULTS).
        if not isinstance(data, dict):
            return data
        method = data.get("method", "full")
        data = dict(data)
        for field in METHOD_DEFAULTS:
            section, _, leaf = field.rpartition(".")
            if not section:
                if data.get(leaf) is None:
                    data[leaf] = method_default(field, method)
                continue
            sub = data.get(section) or {}
            sub = sub.model_dump() if isinstance(sub, BaseModel) else dict(sub)
            if sub.get(leaf) is None:
                sub[leaf] = method_default(field, method)
            data[section] = sub
        return data

    def stage_hash(self, *parts: str) -> str:
        """Hash of the named sub-configs (and top-level fields) and of the package version, for a
        stage's completion marker: a new version of the code reruns every stage."""
        from . import __version__ as version  # read now: a new (or patched) package version counts

        d = self.model_dump(mode="json")
        sel = {p: d[p] for p in parts}
        sel["__version__"] = version
        return stable_hash(sel)

    def hash(self) -> str:
        return stable_hash(self.model_dump(mode="json"))

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


def _set_path(d: dict, dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    cur = d
    for k in keys[:-1]:
        cur = cur.setdefault(k, {})
        if not isinstance(cur, dict):
            raise ConfigError(f"override {dotted!r}: {k!r} is not a section")
    cur[keys[-1]] = value


def load_config(path: str | Path | None = None, overrides: list[str] | None = None, **fields: Any) -> RunConfig:
    """Build a :class:`RunConfig` from an optional YAML file, ``key.sub=value`` overrides (values
    parsed as YAML) and keyword fields. Raises :class:`ConfigError` with one line per problem."""
    data: dict = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file {p} is not valid YAML: {str(exc).splitlines()[0]}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {p} must hold a mapping, got {type(data).__name__}")
    for ov in overrides or []:
        if "=" not in ov:
            raise ConfigError(f"override {ov!r} must look like key.sub=value")
        k, v = ov.split("=", 1)
        _set_path(data, k.strip(), yaml.safe_load(v))
    for k, v in fields.items():
        if v is not None:
            _set_path(data, k, v)
    try:
        return RunConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(x) for x in first["loc"])
        raise ConfigError(f"config {loc or '(root)'}: {first['msg']} (got {first.get('input')!r})") from None
