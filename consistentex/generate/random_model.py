"""Random-weight diffusion components built from configs in code, for tests and benchmarks.

No weights are downloaded: every module is initialised at random. ``"tiny"`` is small enough to
run the whole three-phase path on a CPU in seconds (a VAE with the real 8x downsampling, a
two-block UNet and ControlNet, a two-layer CLIP text encoder and a byte-level tokenizer written
here); ``"sd15"`` has the sizes of Stable Diffusion 1.5 and its ControlNet (860 M + 361 M UNet
and ControlNet parameters, the real VAE and CLIP ViT-L/14 text encoder), for timing only.
Images made with these models are noise shaped by the depth condition: they test the
machinery, never the look.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError

SIZES = ("tiny", "sd15")


def _byte_vocab() -> tuple[dict[str, int], list[str]]:
    """A CLIP-style byte-level BPE vocabulary with no merges: every byte is a token, alone or
    ending a word (``"a</w>"``), plus the start/end tokens."""
    # GPT-2/CLIP's reversible byte -> printable character table: printable Latin-1 bytes map to
    # themselves, the others to code points from 256 on.
    keep = [*range(ord("!"), ord("~") + 1), *range(ord("\u00a1"), ord("\u00ac") + 1), *range(ord("\u00ae"), 256)]
    extra = iter(range(256, 512))
    chars = [chr(b) if b in keep else chr(next(extra)) for b in range(256)]
    tokens = chars + [c + "</w>" for c in chars] + ["<|startoftext|>", "<|endoftext|>"]
    return {t: i for i, t in enumerate(tokens)}, []


def random_components(size: str = "tiny", seed: int = 0) -> dict:
    """The components of a ``StableDiffusionControlNetPipeline`` with random weights.

    Parameters
    ----------
    size : ``"tiny"`` or ``"sd15"`` (see the module docstring)
    seed : torch seed of the weight initialisation

    Returns
    -------
    dict with ``vae``, ``text_encoder``, ``tokenizer``, ``unet``, ``controlnet``, ``scheduler``
    (``DDIMScheduler`` with Stable Diffusion's beta schedule), all on the CPU in float32.
    """
    import torch
    from diffusers import AutoencoderKL, ControlNetModel, DDIMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    if size not in SIZES:
        raise InputError(f"random model size must be one of {SIZES}, got {size!r}")
    torch.manual_seed(seed)
    vocab, merges = _byte_vocab()
    tokenizer = CLIPTokenizer(vocab=vocab, merges=merges, model_max_length=77)
    if size == "tiny":
        text = CLIPTextConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_attention_heads=4,
                              num_hidden_layers=2, max_position_embeddings=77, projection_dim=32,
                              bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"],
                              pad_token_id=vocab["<|endoftext|>"])
        blocks = dict(block_out_channels=(32, 64), layers_per_block=1, cross_attention_dim=32, attention_head_dim=8,
                      norm_num_groups=32)
        unet = UNet2DConditionModel(sample_size=8, in_channels=4, out_channels=4,
                                    down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
                                    up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), **blocks)
        controlnet = ControlNetModel(in_channels=4, down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
                                     conditioning_embedding_out_channels=(8, 8, 16, 16), **blocks)
        vae = AutoencoderKL(in_channels=3, out_channels=3, latent_channels=4, block_out_channels=(8, 8, 16, 16),
                            down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
                            layers_per_block=1, norm_num_groups=8, sample_size=64)
    else:
        text = CLIPTextConfig(vocab_size=len(vocab), hidden_size=768, intermediate_size=3072, num_attention_heads=12,
                              num_hidden_layers=12, max_position_embeddings=77, projection_dim=768,
                              hidden_act="quick_gelu", bos_token_id=vocab["<|startoftext|>"],
                              eos_token_id=vocab["<|endoftext|>"], pad_token_id=vocab["<|endoftext|>"])
        unet = UNet2DConditionModel(sample_size=64, cross_attention_dim=768)  # diffusers' defaults are SD 1.5's
        controlnet = ControlNetModel(cross_attention_dim=768)
        vae = AutoencoderKL(in_channels=3, out_channels=3, latent_channels=4, block_out_channels=(128, 256, 512, 512),
                            down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
                            layers_per_block=2, sample_size=512)
    text_encoder = CLIPTextModel(text)
    scheduler = DDIMScheduler(beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear", clip_sample=False,
                              set_alpha_to_one=False, steps_offset=1)
    comps = dict(vae=vae, text_encoder=text_encoder, tokenizer=tokenizer, unet=unet, controlnet=controlnet,
                 scheduler=scheduler)
    for m in (vae, text_encoder, unet, controlnet):
        m.eval()
    return comps


def save_random_pipeline(folder: str | Path, size: str = "tiny", seed: int = 0) -> Path:
    """Write a random-weight ``StableDiffusionControlNetPipeline`` folder (what
    ``save_pretrained`` writes: ``model_index.json``, ``unet/``, ``controlnet/``, ``vae/``,
    ``text_encoder/``, ``tokenizer/``, ``scheduler/``) and return its path."""
    from diffusers import StableDiffusionControlNetPipeline

    pipe = StableDiffusionControlNetPipeline(**random_components(size, seed), safety_checker=None,
                                             feature_extractor=None, requires_safety_checker=False)
    folder = Path(folder)
    pipe.save_pretrained(folder)
    return folder
