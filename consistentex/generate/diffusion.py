"""Stage I by diffusion: depth-conditioned candidate views in three phases (paper Sec. 3.1).

One deterministic DDIM loop denoises all candidates together, conditioned on the prompt and on
each view's rendered depth through a depth ControlNet (Stable Diffusion 1.5 + its depth
ControlNet, as SyncMVD and Paint3D use). A step evaluated at timestep ``t`` is in

* phase 1 (``t > phase2_start``, the paper: above 800): the 3D prior. The paper applies a
  fine-tuned multi-view model there, which is not public. The stand-in here is honest and
  data-free: every view starts from one shared Gaussian *latent texture* seen through the
  mesh's UVs (``generate.phase1 = "noise_texture"``, as SyncMVD's latent texture), so the
  views start consistent; the phase-1 steps then run every view on its own. What it changes is
  measured in ``benchmarks/bench_generate.py`` (against i.i.d. noise per view).
* phase 2 (``phase3_start <= t <= phase2_start``, the paper: 800 to 200): latent UV mapping.
  After every DDIM step the views' latents are aggregated into the latent texture (weighted by
  view angle) and mapped back to every view (:func:`.latent_uv.sync_latents`), so after the
  last phase-2 step latent pixels that share a texel are equal.
* phase 3 (``t < phase3_start``): each view denoised on its own (details, no averaging).

Deterministic DDIM (``eta = 0``) is used whatever scheduler the folder names: its steps add no
fresh noise, so aggregating the stepped latents averages no independent noise away.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..cameras import Camera
from ..errors import InputError
from ..mesh import Mesh
from ..render import GBuffers
from .config import GenerateConfig
from .latent_uv import LatentUVMap, initial_latents, latent_uv_map, sync_latents


def phase_of(t: int, config: GenerateConfig) -> int:
    """The phase (1, 2 or 3) of a denoising step evaluated at timestep ``t`` (0 .. 999)."""
    if t > config.phase2_start:
        return 1
    if t >= config.phase3_start:
        return 2
    return 3


def depth_condition(depth: np.ndarray, mask: np.ndarray, near: float = 1.0, far: float = 0.25) -> np.ndarray:
    """The ControlNet depth image of every view: inverse depth, normalised per view.

    Parameters
    ----------
    depth : (n, H, W) float camera-z (G-buffer depth, any positive unit)
    mask : (n, H, W) bool foreground
    near, far : values of the nearest and farthest visible point (MiDaS-like: near is bright)

    Returns
    -------
    (n, H, W, 3) float32 in [0, 1], grey, background 0.
    """
    depth = np.asarray(depth, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if depth.ndim != 3 or mask.shape != depth.shape:
        raise InputError(f"depth condition: expected depth and mask (n, H, W) of one shape, got {depth.shape} and {mask.shape}")
    out = np.zeros(depth.shape, np.float32)
    for i in range(len(depth)):
        m = mask[i] & (depth[i] > 0)
        if not m.any():
            continue
        disp = 1.0 / depth[i][m]
        lo, hi = disp.min(), disp.max()
        a = (disp - lo) / (hi - lo) if hi > lo else np.ones_like(disp)
        out[i][m] = far + (near - far) * a
    return np.repeat(out[..., None], 3, axis=-1)


@dataclass(frozen=True, eq=False)
class GeneratedViews:
    """Candidate views made by :func:`generate_views`.

    Attributes
    ----------
    images : (n, H, W, 3) uint8 sRGB
    masks : (n, H, W) bool, the G-buffer foreground
    groups : (n,) int64, candidate set of each view (its own seed and latent texture)
    timesteps : (steps,) int64, the timestep of each denoising step
    phases : (steps,) int8, the phase (1, 2, 3) of each step
    texture_size : side of the latent texture in texels
    duplicate_fraction, shared_fraction : of the latent UV map (see :class:`LatentUVMap`)
    device, dtype : where and in which precision the networks ran
    seconds : wall time of the denoising loop and decoding
    """

    images: np.ndarray
    masks: np.ndarray
    groups: np.ndarray
    timesteps: np.ndarray
    phases: np.ndarray
    texture_size: int
    duplicate_fraction: float
    shared_fraction: float
    device: str
    dtype: str
    seconds: float

    def record(self) -> dict:
        """JSON-able summary for the run store."""
        return {"timesteps": self.timesteps.tolist(), "phases": self.phases.tolist(),
                "steps_per_phase": {str(p): int((self.phases == p).sum()) for p in (1, 2, 3)},
                "latent_texture_size": self.texture_size, "duplicate_fraction": round(self.duplicate_fraction, 4),
                "shared_fraction": round(self.shared_fraction, 4), "device": self.device, "dtype": self.dtype,
                "sets": int(self.groups.max()) + 1 if len(self.groups) else 0, "seconds": round(self.seconds, 3)}


def _encode_prompts(model, prompt: str, negative: str):
    """(2, L, D) text embeddings: [negative, prompt]."""
    import torch

    tok = model.tokenizer
    ids = tok([negative, prompt], padding="max_length", max_length=tok.model_max_length, truncation=True,
              return_tensors="pt").input_ids.to(model.device)
    with torch.no_grad():
        return model.text_encoder(ids)[0].to(model.dtype)


def generate_views(model, mesh: Mesh, cameras: list[Camera], gbuffers: GBuffers, config: GenerateConfig,
                   uv: np.ndarray, uv_faces: np.ndarray, seed: int = 0, groups: np.ndarray | None = None,
                   callback: Callable[[int, int, int, object], None] | None = None) -> GeneratedViews:
    """Generate one candidate view per camera in three phases (module docstring).

    Parameters
    ----------
    model : :class:`.model.DiffusionModel`
    mesh, cameras, gbuffers : the mesh and its ``n`` views (``H x W``, multiples of the VAE factor)
    config : the ``generate`` section (``prompt`` must be non-empty)
    uv, uv_faces : the UV atlas the latent textures live in (``atlas.uv``, ``atlas.faces``)
    seed : seed of the initial noise (sets and views derive theirs from it)
    groups : (n,) int candidate set of each view (default one set)
    callback : called after every step as ``callback(step, t, phase, latents)`` with the
        (n, C, h, w) latents after the step (after the latent UV mapping in phase 2)

    Returns
    -------
    GeneratedViews
    """
    import torch
    from diffusers import DDIMScheduler

    if not isinstance(config.prompt, str) or not config.prompt.strip():
        raise InputError("generate_views: the prompt is empty; expected text (generate.prompt / --prompt)")
    n = gbuffers.n_views
    if n == 0:
        raise InputError("generate_views: no views; expected at least one camera")
    t0 = time.perf_counter()
    uvmap = latent_uv_map(mesh, uv, uv_faces, gbuffers, cameras, factor=model.vae_scale_factor,
                          texture_scale=config.texture_scale, exponent=config.weight_exponent, groups=groups)
    dev, dtype = model.device, model.dtype
    cond = torch.from_numpy(depth_condition(gbuffers.depth, gbuffers.mask, config.depth_near, config.depth_far))
    cond = cond.permute(0, 3, 1, 2).contiguous()
    embeds = _encode_prompts(model, config.prompt, config.negative_prompt)
    cfg_on = config.guidance > 1.0
    sched = DDIMScheduler.from_config(model.scheduler.config)
    sched.set_timesteps(config.steps, device="cpu")
    timesteps = [int(t) for t in sched.timesteps]
    phases = np.array([phase_of(t, config) for t in timesteps], np.int8)
    z = (initial_latents(uvmap, model.latent_channels, seed, config.phase1) * sched.init_noise_sigma).to(dev)
    B = config.batch_size
    with torch.no_grad():
        for k, t in enumerate(timesteps):
            tt = torch.tensor(t, device=dev)
            out = []
            for s in range(0, n, B):
                zb = z[s:s + B]
                b = len(zb)
                x = torch.cat([zb, zb]) if cfg_on else zb
                x = sched.scale_model_input(x, t).to(dtype)
                emb = embeds.repeat_interleave(b, 0) if cfg_on else embeds[1:].expand(b, -1, -1)
                c = cond[s:s + B].to(dev, dtype)
                c = torch.cat([c, c]) if cfg_on else c
                down, mid = model.controlnet(x, tt, encoder_hidden_states=emb, controlnet_cond=c,
                                             conditioning_scale=config.controlnet_scale, return_dict=False)
                eps = model.unet(x, tt, encoder_hidden_states=emb, down_block_additional_residuals=down,
                                 mid_block_additional_residual=mid, return_dict=False)[0].float()
                if cfg_on:
                    e_neg, e_pos = eps.chunk(2)
                    eps = e_neg + config.guidance * (e_pos - e_neg)
                # the scheduler's tables live on the CPU: index them with a Python int
                out.append(sched.step(eps, t, zb.float(), eta=0.0, return_dict=False)[0])
            z = torch.cat(out)
            if phases[k] == 2:
                z = sync_latents(z, uvmap)
            if callback is not None:
                callback(k, t, int(phases[k]), z)
        images = []
        sf = model.vae.config.scaling_factor
        for s in range(0, n, B):
            x = model.vae.decode((z[s:s + B] / sf).to(dtype), return_dict=False)[0].float()
            x = ((x.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)
            images.append(x.permute(0, 2, 3, 1).cpu().numpy())
    return GeneratedViews(np.concatenate(images), gbuffers.mask.copy(), uvmap.groups.copy(), np.array(timesteps, np.int64),
                          phases, uvmap.texture_size, uvmap.duplicate_fraction(), uvmap.shared_fraction(), str(dev),
                          str(dtype).removeprefix("torch."), time.perf_counter() - t0)
