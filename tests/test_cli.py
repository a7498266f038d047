"""CLI error paths: one line on stderr, exit code 2, no traceback (no flow is started)."""

import pytest
from typer.testing import CliRunner

from consistentex.cli import app

from .conftest import mesh_path


def _run(args):
    r = CliRunner().invoke(app, args)
    return r.exit_code, (r.stderr if hasattr(r, "stderr") else r.output)


@pytest.mark.parametrize("args, msg", [
    (["texture", "nope.obj", "--out", "o", "--synthetic"], "mesh file not found: nope.obj"),
    (["texture", "{spot}", "--out", "o"], "give --views"),
    (["texture", "{spot}", "--out", "o", "--synthetic", "--views", "{spot}"], "exclude each other"),
    (["texture", "{spot}", "--out", "o", "--views", "missing.json"], "views file not found"),
    (["texture", "{spot}", "--out", "o", "--synthetic", "--set", "rig.width=-3"], "config rig.width"),
    (["texture", "{spot}", "--out", "o", "--synthetic", "--set", "nonsense"], "must look like key.sub=value"),
    (["texture", "{spot}", "--out", "o", "--synthetic", "--config", "missing.yaml"], "config file not found"),
    (["texture", "{spot}", "--out", "o", "--synthetic", "--method", "magic"], "config method"),
    (["texture", "{spot}", "--out", "o", "--prompt", "a cow"], "--prompt needs a diffusion generator"),
    (["texture", "{readme}", "--out", "o", "--synthetic"], "unsupported mesh format '.md'"),
])
def test_bad_input_is_one_line_exit_2(args, msg, tmp_path):
    spot = str(mesh_path("spot", "spot_triangulated.obj"))
    args = [a.replace("{spot}", spot).replace("{readme}", str(mesh_path("MANIFEST.md"))) for a in args]
    args = [str(tmp_path / a) if a == "o" else a for a in args]
    code, err = _run(args)
    assert code == 2, err
    lines = [l for l in err.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("consistentex: error:"), err
    assert msg in lines[0]
    assert "Traceback" not in err
