"""``consistentex texture MESH --prompt TEXT --model-dir DIR``: the error lines (fast) and the
whole three-phase path through the CLI with a tiny random-weight pipeline folder (slow: a real
process with Prefect)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from consistentex.flows.cli import app

from ..conftest import mesh_path


def _one_line_exit_2(args):
    r = CliRunner().invoke(app, args)
    err = r.stderr if hasattr(r, "stderr") else r.output
    lines = [l for l in err.strip().splitlines() if l.strip()]
    assert r.exit_code == 2, err
    assert len(lines) == 1 and lines[0].startswith("consistentex: error:") and "Traceback" not in err, err
    return lines[0]


def test_prompt_without_model_dir(tmp_path):
    line = _one_line_exit_2(["texture", str(mesh_path("spot", "spot_triangulated.obj")), "--out", str(tmp_path / "o"),
                             "--prompt", "a cow"])
    assert "--model-dir" in line


@pytest.mark.parametrize("what", ["missing", "empty", "no-unet"])
def test_prompt_with_a_bad_model_dir(tmp_path, what):
    d = tmp_path / "model"
    if what != "missing":
        d.mkdir()
    if what == "no-unet":
        (d / "model_index.json").write_text('{"_class_name": "StableDiffusionControlNetPipeline", "unet": '
                                            '["diffusers", "UNet2DConditionModel"]}')
    line = _one_line_exit_2(["texture", str(mesh_path("spot", "spot_triangulated.obj")), "--out", str(tmp_path / "o"),
                             "--prompt", "a cow", "--model-dir", str(d)])
    assert str(d) in line
    assert {"missing": "does not exist", "empty": "missing model_index.json", "no-unet": "missing unet/"}[what] in line


@pytest.mark.parametrize("extra, msg", [
    (["--synthetic"], "excludes --views and --synthetic"),
    (["--set", "rig.width=60"], "multiples of 8"),
])
def test_prompt_conflicts(tiny_model_dir, tmp_path, extra, msg):
    line = _one_line_exit_2(["texture", str(mesh_path("spot", "spot_triangulated.obj")), "--out", str(tmp_path / "o"),
                             "--prompt", "a cow", "--model-dir", str(tiny_model_dir), *extra])
    assert msg in line


@pytest.mark.slow
def test_three_phases_through_the_cli(tiny_model_dir, tmp_path, cli_env):
    from consistentex.tasks.store import RunStore

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "consistentex.flows.cli", "texture", str(mesh_path("spot", "spot_triangulated.obj")),
           "--prompt", "a spotted cow", "--negative-prompt", "blurry", "--model-dir", str(tiny_model_dir),
           "--out", str(out), "--method", "average", "--quiet",
           "--set", "rig.width=64", "--set", "rig.height=64", "--set", "rig.n_azimuth=4",
           "--set", "rig.elevations_deg=[10.0]", "--set", "generate.steps=5", "--set", "generate.candidates_per_pose=2",
           "--set", "eval.held_out_views=2", "--set", "bake.size=128"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=cli_env)
    assert r.returncode == 0, r.stderr[-3000:]
    s = RunStore.open_existing(out / "run.zarr")
    attrs = s.attrs("views")
    assert attrs["source"] == "diffusion" and attrs["prompt"] == "a spotted cow"
    assert attrs["generate"]["timesteps"] == [801, 601, 401, 201, 1]
    assert attrs["generate"]["phases"] == [1, 2, 2, 2, 3]
    imgs = s.read("views", "images")
    assert imgs.shape == (12, 64, 64, 3)  # (4 + top + bottom) poses x 2 candidate sets
    assert (out / "report.html").is_file() and (out / "textured.glb").is_file()
