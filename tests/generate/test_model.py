"""Model folders: the layout check (one line naming what is missing) and offline loading."""

from __future__ import annotations

import os
import shutil

import pytest

from consistentex.generate import ModelError, check_model_dir


def test_offline_mode_is_on_before_hugging_face_loads():
    import consistentex.generate  # noqa: F401

    assert os.environ["HF_HUB_OFFLINE"] == "1" and os.environ["TRANSFORMERS_OFFLINE"] == "1"


@pytest.mark.parametrize("breakage, msg", [
    (None, "no model folder given"),
    ("missing", "does not exist"),
    ("file", "is not a folder"),
    ("no-index", "missing model_index.json"),
    ("bad-index", "model_index.json is not valid JSON"),
    ("no-controlnet", "has no 'controlnet' component"),
    ("no-unet-weights", "unet/ holds no weights"),
    ("no-tokenizer", "tokenizer/ holds neither"),
    ("no-scheduler", "missing scheduler/"),
])
def test_broken_folders_are_named_in_one_line(tiny_model_dir, tmp_path, breakage, msg):
    d = tmp_path / "m"
    if breakage is None:
        d = None
    elif breakage == "file":
        d.write_text("x")
    elif breakage != "missing":
        shutil.copytree(tiny_model_dir, d)
        if breakage == "no-index":
            (d / "model_index.json").unlink()
        elif breakage == "bad-index":
            (d / "model_index.json").write_text("{nope")
        elif breakage == "no-controlnet":
            import json

            idx = json.loads((d / "model_index.json").read_text())
            del idx["controlnet"]
            (d / "model_index.json").write_text(json.dumps(idx))
        elif breakage == "no-unet-weights":
            for p in (d / "unet").glob("diffusion_pytorch_model*"):
                p.unlink()
        elif breakage == "no-tokenizer":
            for p in (d / "tokenizer").iterdir():
                p.unlink()
        elif breakage == "no-scheduler":
            shutil.rmtree(d / "scheduler")
    with pytest.raises(ModelError, match=msg) as e:
        check_model_dir(d)
    assert "\n" not in str(e.value)
    if d is not None:
        assert str(d) in str(e.value)


def test_load_model_loads_the_saved_folder_offline(tiny_model_dir, tiny_model):
    import torch

    from consistentex.generate import load_model

    m = load_model(tiny_model_dir, device="cpu")
    assert m.device == "cpu" and m.dtype == torch.float32 and m.vae_scale_factor == 8 and m.latent_channels == 4
    for name in ("unet", "controlnet", "vae", "text_encoder"):
        a = dict(getattr(m, name).state_dict())
        b = dict(getattr(tiny_model, name).state_dict())
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name


def test_a_corrupt_component_is_one_line(tiny_model_dir, tmp_path):
    from consistentex.generate import load_model

    d = tmp_path / "m"
    shutil.copytree(tiny_model_dir, d)
    (d / "unet" / "config.json").write_text('{"_class_name": "UNet2DConditionModel", "block_out_channels": "x"}')
    with pytest.raises(ModelError, match="cannot load unet/") as e:
        load_model(d, device="cpu")
    assert "\n" not in str(e.value)


def test_cuda_without_a_gpu_is_refused():
    import torch

    from consistentex.errors import InputError
    from consistentex.generate import resolve_device

    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="no CUDA device"):
            resolve_device("cuda")
