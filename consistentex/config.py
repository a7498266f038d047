"""The resolved configuration of one texturing run: one frozen model per stage, assembled here.

Every field is documented where it is defined (``RigConfig`` in :mod:`consistentex.rig`,
``PerturbConfig`` in :mod:`consistentex.perturb`, ``SelectConfig`` in
:mod:`consistentex.select.scores`, ``MvsConfig`` in :mod:`consistentex.stitch.mvs`,
``AlignConfig`` in :mod:`consistentex.align.config`); the
defaults are the paper's values. The resolved config is written to ``config.yaml`` of every run
and each stage's hash is part of its completion marker in the run store.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .align.config import AlignConfig
from .errors import ConfigError
from .perturb import PerturbConfig
from .rig import RigConfig
from .select.scores import SelectConfig
from .stitch.mvs import MvsConfig

METHODS = ("average", "best-view", "mvs")


class BakeConfig(BaseModel):
    """Texture atlas and baking."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    size: int = Field(1024, ge=64, le=8192, description="Texture atlas width and height in texels.")
    gutter: int = Field(4, ge=0, le=64, description="Texels of padding grown around every UV island.")
    use_existing_uv: bool = Field(True, description="Keep the mesh's own UVs when they are valid; otherwise unwrap with xatlas.")
    seam_leveling: bool = Field(True, description="For 'mvs': MVS-Texturing's global seam leveling (per-vertex colour offsets).")


class EvalConfig(BaseModel):
    """Measurement against ground truth (synthetic runs)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    held_out_views: int = Field(8, ge=0, le=64, description="Held-out viewpoints (not among the candidates) rendered for PSNR/SSIM.")


class RunConfig(BaseModel):
    """Everything one run of ``texture_mesh`` depends on."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    method: Literal["average", "best-view", "mvs"] = Field(
        "mvs", description="How faces get their colour: 'average' (weighted mean of all views), 'best-view' (per-face best data term), 'mvs' (MVS-Texturing: Potts MRF + seam leveling). The paper's Stage III/IV join as they land.")
    select: bool = Field(False, description="Run Stage II (sequential-SDP view selection) and texture from the selected views only.")
    seed: int = Field(0, ge=0, description="Seed of everything random (synthetic perturbations, procedural texture).")
    max_faces: int = Field(2_000_000, ge=1, description="Refuse meshes with more faces than this.")
    rig: RigConfig = Field(default_factory=RigConfig, description="Candidate cameras (synthetic runs).")
    perturb: PerturbConfig = Field(default_factory=PerturbConfig, description="Synthetic inconsistencies of the candidates.")
    selection: SelectConfig = Field(default_factory=SelectConfig, description="Stage II view selection.")
    mvs: MvsConfig = Field(default_factory=MvsConfig, description="MVS-Texturing labeling (method 'mvs' and 'best-view' data term).")
    align: AlignConfig = Field(default_factory=AlignConfig, description="Stage III b pairwise SIFT Flow, and the Dask cluster it runs on.")
    bake: BakeConfig = Field(default_factory=BakeConfig, description="Atlas and baking.")
    eval: EvalConfig = Field(default_factory=EvalConfig, description="Evaluation against ground truth.")

    def stage_hash(self, *parts: str) -> str:
        """Hash of the named sub-configs (and top-level fields), for a stage's completion marker."""
        d = self.model_dump(mode="json")
        sel = {p: d[p] for p in parts}
        return hashlib.sha256(json.dumps(sel, sort_keys=True).encode()).hexdigest()[:16]

    def hash(self) -> str:
        return hashlib.sha256(json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()[:16]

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
