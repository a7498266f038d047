"""Stage I by diffusion: depth-ControlNet candidate views in three phases (paper Sec. 3.1).

Light to import (no torch): the config and the model-folder check load here; the rest on
first use (``from consistentex.generate import generate_views``).
"""

from __future__ import annotations

from .config import GenerateConfig
from .model import LAYOUT, ModelError, check_model_dir

_LAZY = {
    "DiffusionModel": "model", "load_model": "model", "resolve_device": "model",
    "LatentUVMap": "latent_uv", "latent_uv_map": "latent_uv", "aggregate_latents": "latent_uv",
    "map_back": "latent_uv", "sync_latents": "latent_uv", "sync_residual": "latent_uv",
    "initial_latents": "latent_uv",
    "GeneratedViews": "diffusion", "generate_views": "diffusion", "phase_of": "diffusion",
    "depth_condition": "diffusion",
    "generate_candidates": "stage", "candidate_groups": "stage", "repeat_cameras": "stage",
    "random_components": "random_model", "save_random_pipeline": "random_model",
}

__all__ = ["GenerateConfig", "LAYOUT", "ModelError", "check_model_dir", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
