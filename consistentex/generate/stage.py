"""Stage I from a prompt, as the run's candidates: load the model, build the latent atlas, generate."""

from __future__ import annotations

import numpy as np

from ..cameras import Camera
from ..errors import InputError
from ..mesh import Mesh
from ..render import GBuffers
from .config import GenerateConfig


def candidate_groups(n_views: int, candidates_per_pose: int) -> np.ndarray:
    """(n,) int64 candidate set of each view when the cameras are the rig repeated
    ``candidates_per_pose`` times, set-major (views ``k * poses .. (k + 1) * poses - 1`` are
    set ``k``)."""
    if candidates_per_pose < 1 or n_views % candidates_per_pose:
        raise InputError(f"{n_views} candidate views do not split into {candidates_per_pose} sets of equal size")
    return np.arange(n_views, dtype=np.int64) // (n_views // candidates_per_pose)


def repeat_cameras(cameras: list[Camera], candidates_per_pose: int) -> list[Camera]:
    """The rig repeated ``candidates_per_pose`` times, set-major, names suffixed ``_s<k>``
    (one set per seed; set 0 keeps the names)."""
    from dataclasses import replace

    if candidates_per_pose == 1:
        return list(cameras)
    return [c if k == 0 else replace(c, name=f"{c.name}_s{k}") for k in range(candidates_per_pose) for c in cameras]


def generate_candidates(mesh: Mesh, cameras: list[Camera], gbuffers: GBuffers, config: GenerateConfig,
                        seed: int = 0, use_existing_uv: bool = True, model=None):
    """The candidate views of Stage I from ``config.prompt``.

    Loads ``config.model_dir`` on ``config.device`` (unless ``model`` is given), unwraps the mesh
    (its own UVs when usable, else xatlas) for the latent textures and runs
    :func:`.diffusion.generate_views` with one candidate set per ``candidates_per_pose``.

    Returns
    -------
    :class:`.diffusion.GeneratedViews`
    """
    from ..bake.atlas import uv_atlas
    from .diffusion import generate_views
    from .model import load_model

    if model is None:
        model = load_model(config.model_dir, config.device)
    groups = candidate_groups(gbuffers.n_views, config.candidates_per_pose)
    f = model.vae_scale_factor
    side = int(np.ceil(config.texture_scale * max(gbuffers.face_id.shape[1:]) / f))
    atlas = uv_atlas(mesh, use_existing_uv, size=max(8, side), padding=1)
    return generate_views(model, mesh, cameras, gbuffers, config, atlas.uv, atlas.faces, seed=seed, groups=groups)
