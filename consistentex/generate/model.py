"""Loading a depth-ControlNet Stable Diffusion model from a local diffusers folder, offline.

The folder is what ``StableDiffusionControlNetPipeline(...).save_pretrained(DIR)`` writes. Made
once, elsewhere, from the public checkpoints (SD 1.5 and the SD 1.5 depth ControlNet)::

    python -c "from diffusers import StableDiffusionControlNetPipeline as P, ControlNetModel as C; \\
    P.from_pretrained('stable-diffusion-v1-5/stable-diffusion-v1-5', safety_checker=None, \\
    controlnet=C.from_pretrained('lllyasviel/control_v11f1p_sd15_depth')).save_pretrained('sd15-depth')"

Layout checked here (:func:`check_model_dir`; weights as ``*.safetensors`` or ``*.bin``, whole,
sharded or as the ``fp16`` variant)::

    DIR/model_index.json
    DIR/unet/config.json          + diffusion_pytorch_model*.{safetensors,bin}
    DIR/controlnet/config.json    + diffusion_pytorch_model*.{safetensors,bin}
    DIR/vae/config.json           + diffusion_pytorch_model*.{safetensors,bin}
    DIR/text_encoder/config.json  + model*.safetensors | pytorch_model*.bin
    DIR/tokenizer/                  tokenizer.json | vocab.json + merges.txt
    DIR/scheduler/scheduler_config.json

Only these components are loaded (a safety checker or feature extractor in the folder is
ignored). The scheduler's beta schedule is read from ``scheduler/`` and used by a
:class:`diffusers.DDIMScheduler` (deterministic steps; see :mod:`.diffusion`). Hugging Face's
offline mode is switched on before diffusers or transformers are imported, so nothing here ever
contacts a hub.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError

# Offline before any Hugging Face library is imported (they read these at import time).
for _v in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "HF_DATASETS_OFFLINE"):
    os.environ[_v] = "1"
os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")

_NETS = {"unet": "diffusion_pytorch_model", "controlnet": "diffusion_pytorch_model", "vae": "diffusion_pytorch_model",
         "text_encoder": ("model", "pytorch_model")}
LAYOUT = "model_index.json, unet/, controlnet/, vae/, text_encoder/, tokenizer/, scheduler/"


class ModelError(InputError):
    """A model folder that is missing or is not a depth-ControlNet Stable Diffusion pipeline."""


def _weights(folder: Path, stems) -> list[Path]:
    stems = (stems,) if isinstance(stems, str) else stems
    return sorted(p for p in folder.iterdir() if p.is_file() and p.name.startswith(stems)
                  and p.name.endswith((".safetensors", ".bin", ".safetensors.index.json", ".bin.index.json")))


def _variant(files: list[Path]) -> str | None:
    """``"fp16"`` when only the fp16 variant of the weights is there."""
    plain = [p for p in files if ".fp16." not in p.name]
    return "fp16" if files and not plain else None


def check_model_dir(model_dir: str | Path | None) -> Path:
    """Check that ``model_dir`` is a saved depth-ControlNet Stable Diffusion pipeline (files only:
    fast, no torch). Returns the resolved path.

    Raises
    ------
    ModelError
        One line naming the folder and the first thing missing.
    """
    if model_dir is None or str(model_dir).strip() == "":
        raise ModelError(f"no model folder given; expected a diffusers folder ({LAYOUT}) written by "
                         "StableDiffusionControlNetPipeline.save_pretrained")
    d = Path(model_dir).expanduser()
    where = f"model folder {d}"
    if not d.exists():
        raise ModelError(f"{where} does not exist; expected a diffusers folder ({LAYOUT})")
    if not d.is_dir():
        raise ModelError(f"{where} is not a folder; expected a diffusers folder ({LAYOUT})")
    idx = d / "model_index.json"
    if not idx.is_file():
        raise ModelError(f"{where}: missing model_index.json; expected what StableDiffusionControlNetPipeline."
                         f"save_pretrained writes ({LAYOUT})")
    try:
        index = json.loads(idx.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(f"{where}: model_index.json is not valid JSON ({exc})") from None
    if not isinstance(index, dict):
        raise ModelError(f"{where}: model_index.json holds {type(index).__name__}, expected a mapping")
    for name in ("unet", "controlnet", "vae", "text_encoder", "tokenizer", "scheduler"):
        entry = index.get(name)
        if not (isinstance(entry, list) and len(entry) == 2 and entry[1]):
            raise ModelError(f"{where}: model_index.json has no '{name}' component (class {index.get('_class_name')!r}); "
                             "expected a StableDiffusionControlNetPipeline (a depth ControlNet with SD 1.5)")
        sub = d / name
        if not sub.is_dir():
            raise ModelError(f"{where}: missing {name}/ ({LAYOUT})")
    for name, stems in _NETS.items():
        sub = d / name
        if not (sub / "config.json").is_file():
            raise ModelError(f"{where}: missing {name}/config.json")
        if not _weights(sub, stems):
            raise ModelError(f"{where}: {name}/ holds no weights (expected {stems if isinstance(stems, str) else stems[0]}"
                             "*.safetensors or *.bin)")
    tok = d / "tokenizer"
    if not ((tok / "tokenizer.json").is_file() or ((tok / "vocab.json").is_file() and (tok / "merges.txt").is_file())):
        raise ModelError(f"{where}: tokenizer/ holds neither tokenizer.json nor vocab.json + merges.txt")
    if not (d / "scheduler" / "scheduler_config.json").is_file():
        raise ModelError(f"{where}: missing scheduler/scheduler_config.json")
    return d.resolve()


def resolve_device(device: str = "auto") -> str:
    """``"cuda"`` or ``"cpu"`` for a ``generate.device`` value (``auto``: CUDA when available).

    Raises
    ------
    InputError
        ``cuda`` asked for where torch sees no CUDA device, or an unknown value.
    """
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        if not torch.cuda.is_available():
            raise InputError("generate.device=cuda but torch sees no CUDA device (this torch build: "
                             f"{torch.__version__}); use generate.device=auto or cpu")
        return "cuda"
    if device == "cpu":
        return "cpu"
    raise InputError(f"generate.device must be auto, cpu or cuda, got {device!r}")


@dataclass(eq=False)
class DiffusionModel:
    """The networks of a depth-ControlNet Stable Diffusion model, on one device and dtype.

    Attributes
    ----------
    vae, text_encoder, tokenizer, unet, controlnet, scheduler
        diffusers/transformers modules (``scheduler``: a :class:`diffusers.DDIMScheduler`).
    device : ``"cpu"`` or ``"cuda"``
    dtype : torch dtype of the networks (float16 on CUDA, float32 on CPU)
    source : the folder it was loaded from, or a description (random weights)
    """

    vae: object
    text_encoder: object
    tokenizer: object
    unet: object
    controlnet: object
    scheduler: object
    device: str
    dtype: object
    source: str = ""

    @property
    def vae_scale_factor(self) -> int:
        """Image pixels per latent pixel along each axis (8 for Stable Diffusion)."""
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    @property
    def latent_channels(self) -> int:
        return int(self.unet.config.in_channels)

    @classmethod
    def from_components(cls, components: dict, device: str = "auto", source: str = "in memory") -> "DiffusionModel":
        """Wrap in-memory components (e.g. :func:`.random_model.random_components`), moved to the
        device and its dtype."""
        import torch
        from diffusers import DDIMScheduler

        dev = resolve_device(device)
        dtype = torch.float16 if dev == "cuda" else torch.float32
        nets = {}
        for k in ("vae", "text_encoder", "unet", "controlnet"):
            net = components[k].to(dev)
            nets[k] = (net if dtype == torch.float32 else net.to(dtype)).eval()
        sched = DDIMScheduler.from_config(components["scheduler"].config)
        return cls(tokenizer=components["tokenizer"], scheduler=sched, device=dev, dtype=dtype, source=source, **nets)


def load_model(model_dir: str | Path, device: str = "auto") -> DiffusionModel:
    """Load the networks of a saved depth-ControlNet pipeline folder, offline.

    Parameters
    ----------
    model_dir : folder in the layout of the module docstring
    device : ``auto``, ``cpu`` or ``cuda`` (float16 on CUDA, float32 on CPU)

    Raises
    ------
    ModelError
        The folder is missing something (:func:`check_model_dir`) or a component fails to load
        (one line naming the component and the folder).
    """
    d = check_model_dir(model_dir)
    import torch
    from diffusers import AutoencoderKL, ControlNetModel, DDIMScheduler, UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    dev = resolve_device(device)
    dtype = torch.float16 if dev == "cuda" else torch.float32
    loaders = {"unet": UNet2DConditionModel, "controlnet": ControlNetModel, "vae": AutoencoderKL,
               "text_encoder": CLIPTextModel}
    nets = {}
    for name, klass in loaders.items():
        variant = _variant(_weights(d / name, _NETS[name]))
        try:
            net = klass.from_pretrained(d / name, torch_dtype=dtype, local_files_only=True, variant=variant,
                                      low_cpu_mem_usage=False)
        except Exception as exc:  # any library error -> one line naming the component
            raise ModelError(f"model folder {d}: cannot load {name}/ as {klass.__name__}: "
                             f"{str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}") from None
        nets[name] = net.to(dev).eval()
    try:
        tokenizer = CLIPTokenizer.from_pretrained(d / "tokenizer", local_files_only=True)
        scheduler = DDIMScheduler.from_pretrained(d / "scheduler", local_files_only=True)
    except Exception as exc:
        raise ModelError(f"model folder {d}: cannot load tokenizer/ or scheduler/: "
                         f"{str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}") from None
    if nets["unet"].config.in_channels != nets["vae"].config.latent_channels:
        raise ModelError(f"model folder {d}: unet takes {nets['unet'].config.in_channels} latent channels, the vae "
                         f"makes {nets['vae'].config.latent_channels}")
    return DiffusionModel(tokenizer=tokenizer, scheduler=scheduler, device=dev, dtype=dtype, source=str(d), **nets)
