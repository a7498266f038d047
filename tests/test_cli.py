"""CLI error paths: one line on stderr, exit code 2, no traceback (no flow is started)."""

import pytest
from typer.testing import CliRunner

from consistentex.flows.cli import app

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


def test_flows_refuses_a_folder_without_a_run_store(tmp_path):
    code, err = _run(["flows", str(tmp_path)])
    assert code == 2 and "no run store at" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_flows_refuses_a_bad_dask_address(tmp_path):
    (tmp_path / "run.zarr").mkdir()
    code, err = _run(["flows", str(tmp_path), "--dask-address", "myhost:8786"])
    assert code == 2 and "is not a scheduler address" in err


def test_flows_refuses_an_unfinished_run(tmp_path):
    """A store whose stages stop after the cameras: one line naming the missing stage."""
    from consistentex.config import RunConfig
    from consistentex.mesh import load_mesh
    from consistentex.tasks.context import RunContext
    from consistentex.tasks.stages import cameras_task

    mesh = mesh_path("spot", "spot_triangulated.obj")
    cfg = RunConfig.model_validate({"rig": {"width": 32, "height": 32, "n_azimuth": 2, "elevations_deg": [0.0],
                                            "top": False, "bottom": False}})
    ctx = RunContext.create(tmp_path / "run.zarr", load_mesh(mesh), str(mesh), cfg, tmp_path)
    cameras_task.fn(str(ctx.store.path))
    code, err = _run(["flows", str(tmp_path)])
    assert code == 2 and "no complete 'render' stage" in err, err
    assert len(err.strip().splitlines()) == 1


def test_unreachable_scheduler_fails_fast_in_one_line(capsys):
    import socket
    import time

    import typer

    from consistentex.flows.cli import _check_scheduler

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    with pytest.raises(typer.Exit) as exc:
        _check_scheduler(f"tcp://127.0.0.1:{port}")
    assert exc.value.exit_code == 2 and time.perf_counter() - t0 < 6
    err = capsys.readouterr().err
    assert err.startswith("consistentex: error: cannot reach the Dask scheduler at tcp://127.0.0.1:") and err.count("\n") == 1
