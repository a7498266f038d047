"""The ``generate`` config section: Stage I by depth-conditioned diffusion in three phases."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class GenerateConfig(BaseModel):
    """Stage I, text prompt -> over-complete candidate views (paper Sec. 3.1).

    Timesteps are on diffusion's 1000-step training scale (999 = pure noise, 0 = clean). A
    denoising step evaluated at timestep ``t`` belongs to phase 1 when ``t > phase2_start``,
    phase 2 when ``phase3_start <= t <= phase2_start``, phase 3 when ``t < phase3_start``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    prompt: str = Field("", description="Text prompt (set by --prompt); empty: no diffusion, views come from --views or --synthetic.")
    negative_prompt: str = Field("", description="Negative prompt of classifier-free guidance (set by --negative-prompt).")
    model_dir: str | None = Field(None, description="Local diffusers folder written by StableDiffusionControlNetPipeline.save_pretrained; set by --model-dir. Nothing is ever downloaded.")
    steps: int = Field(30, ge=1, le=1000, description="Denoising steps (DDIM, deterministic), spread over the 1000 training timesteps.")
    guidance: float = Field(7.5, ge=0.0, le=50.0, description="Classifier-free guidance scale; <= 1 turns guidance off (one UNet pass per view and step instead of two).")
    controlnet_scale: float = Field(1.0, ge=0.0, le=5.0, description="Weight of the depth ControlNet's residuals in the UNet.")
    phase2_start: int = Field(800, ge=0, le=1000, description="Timestep where phase 2 (latent UV mapping every step) begins; above it, phase 1.")
    phase3_start: int = Field(200, ge=0, le=1000, description="Timestep where phase 3 (every view denoised on its own) begins; the paper: 200.")
    phase1: Literal["noise_texture", "independent"] = Field("noise_texture", description="The 3D prior of phase 1: 'noise_texture' = one shared Gaussian latent texture seen by every view through the UVs (a stand-in for the paper's multi-view model); 'independent' = i.i.d. noise per view.")
    candidates_per_pose: int = Field(1, ge=1, le=16, description="Candidates generated per rig pose, each set with its own seed and latent texture (n candidates = rig views x this).")
    weight_exponent: float = Field(4.0, ge=0.0, le=32.0, description="Aggregation weight of a view's latent pixel in the latent texture: cos(angle between surface normal and view ray) to this power.")
    texture_scale: float = Field(1.5, gt=0.0, le=16.0, description="Side of the latent texture in texels = this x the latent view side (view side / 8 for SD): coarser ties more views together, finer gives fewer pixels of one view the same texel.")
    depth_near: float = Field(1.0, ge=0.0, le=1.0, description="Value of the nearest surface point in the depth condition image (inverse depth, per view normalised; background is 0).")
    depth_far: float = Field(0.25, ge=0.0, le=1.0, description="Value of the farthest visible surface point in the depth condition image.")
    batch_size: int = Field(8, ge=1, le=256, description="Views per UNet/ControlNet call (classifier-free guidance doubles it).")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="Where the networks run: 'auto' = CUDA when available, else CPU. CUDA runs in float16, CPU in float32 (bit-for-bit reproducible).")

    @model_validator(mode="after")
    def _phases_ordered(self) -> "GenerateConfig":
        if self.phase3_start > self.phase2_start:
            raise ValueError(f"phase3_start ({self.phase3_start}) must be <= phase2_start ({self.phase2_start})")
        return self
