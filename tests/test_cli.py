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


# --- issue 15: first contact ------------------------------------------------------------------

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _one_line(err: str) -> str:
    lines = [l for l in err.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("consistentex: error:") and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def no_flow(monkeypatch):
    """The CLI with the flow replaced by a recorder: what reaches it, and what was said first."""
    import consistentex.flows.cli as cli

    calls = []

    def fake(mesh, out, views, texture, cfg, progress=True):
        calls.append({"mesh": mesh, "out": out, "views": views, "texture": texture, "cfg": cfg})
        return {"method": cfg.method, "coverage": 1.0}

    monkeypatch.setattr(cli, "run_texture", fake)
    return calls


def _spot():
    return str(mesh_path("spot", "spot_triangulated.obj"))


def test_out_that_is_a_file_or_unwritable_is_one_line(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    for args in (["texture", _spot(), "--synthetic", "--out", str(f)], ["demo", "--out", str(f)],
                 ["texture", _spot(), "--synthetic", "--out", str(f / "sub")]):
        code, err = _run(args)
        assert code == 2
        assert "is not a folder" in _one_line(err)


def test_demo_with_a_bad_method_writes_nothing(tmp_path):
    code, err = _run(["demo", "--out", str(tmp_path / "d"), "--method", "foo"])
    assert code == 2 and "config method" in _one_line(err)
    assert not (tmp_path / "d").exists()


def test_a_directory_or_an_empty_file_says_what_is_wrong(tmp_path):
    (tmp_path / "m.obj").mkdir()
    (tmp_path / "empty.glb").write_bytes(b"")
    (tmp_path / "trunc.glb").write_bytes(b"glTF\x02\x00\x00\x00")
    for name, msg in (("m.obj", "is a directory; expected a mesh file"), ("empty.glb", "is empty (0 bytes)"),
                      ("trunc.glb", "cannot read mesh")):
        code, err = _run(["texture", str(tmp_path / name), "--synthetic", "--out", str(tmp_path / "o")])
        assert code == 2 and msg in _one_line(err), err
        assert "face indices out of range" not in err


def _missing_mtl_texture(tmp_path) -> Path:
    d = tmp_path / "fuze"
    d.mkdir()
    src = mesh_path("fuze", "fuze.obj")
    (d / "fuze.obj").write_bytes(src.read_bytes())
    (d / "fuze.obj.mtl").write_bytes((src.parent / "fuze.obj.mtl").read_bytes())  # no 'fuze uv.jpg'
    return d / "fuze.obj"


def test_a_missing_mtl_texture_is_an_error_unless_allowed(tmp_path, no_flow):
    obj = _missing_mtl_texture(tmp_path)
    code, err = _run(["texture", str(obj), "--synthetic", "--out", str(tmp_path / "o")])
    assert code == 2 and "texture 'fuze uv.jpg' named in fuze.obj.mtl is missing" in _one_line(err)
    assert not no_flow
    r = CliRunner().invoke(app, ["texture", str(obj), "--synthetic", "--up", "z", "--out", str(tmp_path / "o"),
                                 "--allow-missing-texture"])
    assert r.exit_code == 0, r.output
    assert "warning: mesh" in r.stderr and "'fuze uv.jpg'" in r.stderr and "base colour" in r.stderr
    assert "ground truth: the mesh's own texture, with its material's base colour where it is missing" in r.stderr
    assert no_flow[0]["cfg"].allow_missing_texture is True


def test_ground_truth_is_said_in_one_line(tmp_path, no_flow):
    tex = str(mesh_path("spot", "spot_texture.png"))
    cases = [
        ([_spot()], "ground truth: procedural (the mesh has no texture"),
        ([_spot(), "--texture", tex], f"ground truth: {tex} through the mesh's UVs"),
        ([str(mesh_path("suzanne", "suzanne.obj")), "--texture", tex], f"ground truth: {tex} through xatlas UVs (the mesh has no UVs)"),
        ([str(mesh_path("duck", "Duck.glb"))], "ground truth: the mesh's own texture"),
    ]
    for args, line in cases:
        r = CliRunner().invoke(app, ["texture", *args, "--synthetic", "--out", str(tmp_path / "o")])
        assert r.exit_code == 0, r.output
        said = [l for l in r.stderr.splitlines() if l.startswith("consistentex: ground truth:")]
        assert said == [f"consistentex: {line}"] or (said and said[0].startswith(f"consistentex: {line}")), r.stderr


def test_views_that_see_nothing_exit_2_before_prefect(tmp_path):
    """Every imported camera looks away from the mesh: one line, exit 2, and Prefect never loads."""
    from consistentex.cameras import look_at
    from consistentex.mesh import load_mesh
    from consistentex.rig import RigConfig, default_rig
    from consistentex.views_io import save_transforms, views_seeing_mesh

    m = load_mesh(_spot())
    cams = default_rig(RigConfig(width=32, height=32, n_azimuth=3, elevations_deg=(0.0,), top=False, bottom=False))
    assert views_seeing_mesh(m, cams).all()
    away = []
    for c in cams:
        eye = -c.R.T @ c.t
        R, t = look_at(eye, 2 * eye, np.array([0.0, 1.0, 0.0]))  # looking straight away from the origin
        away.append(type(c)(c.K, R, t, c.width, c.height, name=c.name))
    assert not views_seeing_mesh(m, away).any()
    imgs = np.zeros((len(away), 32, 32, 3), np.uint8)
    save_transforms(tmp_path / "v" / "transforms.json", m, away, imgs)
    code = (
        "import sys\n"
        "from consistentex.flows.cli import app\n"
        "try:\n"
        f"    app([\"texture\", {_spot()!r}, \"--views\", {str(tmp_path / 'v' / 'transforms.json')!r}, \"--out\", {str(tmp_path / 'o')!r}])\n"
        "except SystemExit as e:\n"
        "    print('prefect loaded' if 'prefect' in sys.modules else 'no prefect', e.code)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.split() == ["no", "prefect", "2"], (r.stdout, r.stderr)
    assert "none of the 3 views of" in _one_line(r.stderr) and "sees the mesh" in r.stderr


def test_bad_input_answers_before_prefect_starts(tmp_path):
    """NaN vertex, empty file, bad --set, missing --texture, missing MTL texture, --out a file:
    each answered in one line with exit 2 by a process that never imports prefect (measured
    times in the report: 1-5 s on the shared 2-core machine, most of it importing trimesh)."""
    (tmp_path / "nan.obj").write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "empty.obj").write_text("")
    (tmp_path / "afile").write_text("x")
    spot = _spot()
    cases = [
        [str(tmp_path / "nan.obj"), "--synthetic"],
        [str(tmp_path / "empty.obj"), "--synthetic"],
        [spot, "--synthetic", "--set", "rig.width=-3"],
        [spot, "--synthetic", "--texture", str(tmp_path / "missing.png")],
        [str(_missing_mtl_texture(tmp_path)), "--synthetic"],
    ]
    code = (
        "import json, sys, time\n"
        "from consistentex.flows.cli import app\n"
        "out = []\n"
        f"for args in {cases!r}:\n"
        "    t0 = time.perf_counter()\n"
        "    try:\n"
        f"        app(['texture', *args, '--out', {str(tmp_path / 'o')!r}])\n"
        "    except SystemExit as e:\n"
        "        out.append([e.code, round(time.perf_counter() - t0, 2)])\n"
        "print(json.dumps({'results': out, 'prefect': 'prefect' in sys.modules}))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert [c for c, _ in res["results"]] == [2] * len(cases), r.stderr
    assert res["prefect"] is False
    errs = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(errs) == len(cases) and all(l.startswith("consistentex: error:") for l in errs), r.stderr
    for needle, line in zip(["not finite", "is empty", "config rig.width", "--texture image not found", "is missing"], errs):
        assert needle in line


def test_version_help_defaults_and_examples():
    from consistentex import __version__

    r = CliRunner().invoke(app, ["--version"])
    assert r.exit_code == 0 and r.output.strip() == f"consistentex {__version__}"
    r = CliRunner().invoke(app, ["-h"])
    assert r.exit_code == 0 and "texture" in r.output and "config" in r.output
    import re

    h = CliRunner().invoke(app, ["texture", "-h"]).output
    flat = " ".join(h.split())
    for flag, default in (("--method", "[default: (full)]"), ("--select / --no-select", "[default: (on for full, off for the baselines)]"),
                          ("--seed", "[default: (0)]"), ("--iterations", "[default: (1)"), ("--up", "[default: (y")):
        assert re.search(re.escape(flag + " ") + r"[^\[]*" + re.escape(default), flat), (flag, flat)
    for flag in ("--no-align", "--wait", "--allow-missing-texture", "--views", "--synthetic", "--texture", "--set", "--config", "--prompt", "--quiet"):
        assert flag in h
    assert "Examples:" in h and "consistentex texture spot.obj --synthetic" in h
    h = " ".join(CliRunner().invoke(app, ["demo", "-h"]).output.split())
    assert "[default: consistentex-demo]" in h and "[default: (full)]" in h


def test_config_lists_every_key_and_prints_a_default_file():
    from consistentex.config import RunConfig

    def leaves(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from leaves(v, prefix + k + ".")
            else:
                yield prefix + k

    keys = set(leaves(RunConfig().model_dump(mode="json")))
    out = CliRunner().invoke(app, ["config"]).output
    listed = {l.split("  (")[0] for l in out.splitlines() if l and not l.startswith(" ")}
    assert listed == keys
    assert "rig.width  (int, default 512)\n    Image width in pixels." in out
    assert "select  (bool, default null: follows method" in out
    text = CliRunner().invoke(app, ["config", "--yaml"]).output
    import yaml

    data = yaml.safe_load(text)
    assert RunConfig.model_validate(data) == RunConfig()
    assert RunConfig.model_validate({**data, "method": "mvs"}).select is False  # select left to follow method
    assert "# Image width in pixels.\n  width: 512" in text


def test_flags_land_in_the_config(tmp_path, no_flow):
    r = CliRunner().invoke(app, ["texture", _spot(), "--synthetic", "--out", str(tmp_path / "o"), "--method", "mvs",
                                 "--no-select", "--seed", "3", "--up", "z"])
    assert r.exit_code == 0, r.output
    cfg = no_flow[-1]["cfg"]
    assert (cfg.method, cfg.select, cfg.seed, cfg.rig.up) == ("mvs", False, 3, "+z")
    from consistentex.config import RunConfig

    if "alternation" in RunConfig.model_fields:
        r = CliRunner().invoke(app, ["texture", _spot(), "--synthetic", "--out", str(tmp_path / "o"), "--no-align",
                                     "--iterations", "2"])
        assert r.exit_code == 0, r.output
        cfg = no_flow[-1]["cfg"]
        assert (cfg.method, cfg.select, cfg.alternation.align, cfg.alternation.iterations) == ("full", True, False, 2)


def test_up_axis_stands_a_z_up_bottle_upright(tmp_path, no_flow):
    """fuze.obj is Z-up: with --up z the rig's equator cameras see it standing (taller than
    wide), with the default +y lying on its side; glTF refuses another up axis; the choice is said."""
    from consistentex.mesh import load_mesh
    from consistentex.render import render_gbuffers
    from consistentex.rig import default_rig

    fuze = str(mesh_path("fuze", "fuze.obj"))
    aspects = {}
    for up in (None, "z"):
        args = ["texture", fuze, "--synthetic", "--out", str(tmp_path / "o"), "--set", "rig.width=64", "--set", "rig.height=64"]
        r = CliRunner().invoke(app, args + (["--up", up] if up else []))
        assert r.exit_code == 0, r.output
        cfg = no_flow[-1]["cfg"]
        said = [l for l in r.stderr.splitlines() if "up axis:" in l]
        assert said == [f"consistentex: up axis: {cfg.rig.up}" + ("" if up else " (the default; OBJ files carry none: pass --up z for a Z-up file)")]
        n = cfg.rig.n_azimuth
        cams = default_rig(cfg.rig)[n:2 * n]  # the ring at 5 degrees elevation
        masks = render_gbuffers(load_mesh(fuze), cams).mask
        asp = []
        for mask in masks:
            rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
            asp.append((rows[-1] - rows[0] + 1) / (cols[-1] - cols[0] + 1))
        aspects[up] = min(asp)  # height / width in the image of the flattest-looking view
    assert aspects["z"] > 1.5 and aspects[None] < 1.0, aspects  # standing in every view / lying in some
    code, err = _run(["texture", str(mesh_path("duck", "Duck.glb")), "--synthetic", "--up", "z", "--out", str(tmp_path / "o")])
    assert code == 2 and "glTF is Y-up by its specification" in _one_line(err)


def test_flows_on_a_store_with_missing_data_is_one_line(tmp_path):
    """A marker whose data is gone: `flows` says so and how to repair it, before any cluster."""
    import shutil

    from consistentex.config import RunConfig
    from consistentex.mesh import load_mesh
    from consistentex.tasks.context import RunContext

    mesh = mesh_path("spot", "spot_triangulated.obj")
    ctx = RunContext.create(tmp_path / "run.zarr", load_mesh(mesh), str(mesh), RunConfig(), tmp_path)
    s = ctx.store
    for st in ("render", "views", "select"):
        s.write_stage(st, {"x": np.ones((2, 2), np.uint8)}, "h")
    shutil.rmtree(tmp_path / "run.zarr" / "views" / "x")
    code, err = _run(["flows", str(tmp_path)])
    assert code == 2 and "the data of stage 'views' is missing or incomplete" in _one_line(err)
    assert "CancelledError" not in err


def test_prefect_files_live_in_a_bounded_home(tmp_path, monkeypatch):
    import consistentex.flows.cli as cli

    for k in ("PREFECT_HOME", "PREFECT_API_URL", "PREFECT_RESULTS_PERSIST_BY_DEFAULT"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    home = tmp_path / "cache" / "consistentex" / "prefect"
    (home / "storage").mkdir(parents=True)
    (home / "storage" / "exc.pickle").write_bytes(b"x")
    with open(home / "prefect.db", "wb") as fh:
        fh.truncate(int((cli.PREFECT_DB_LIMIT_MB + 1) * 2**20))
    monkeypatch.setattr(cli, "_HOME_LOCK", {})
    cli._prefect_env()
    assert os.environ["PREFECT_HOME"] == str(home)
    assert os.environ["PREFECT_RESULTS_PERSIST_BY_DEFAULT"] == "false"
    assert not (home / "storage").exists() and not (home / "prefect.db").exists()
    # a second run while another process uses the home: nothing is pruned under it
    import subprocess as sp

    (home / "storage").mkdir()
    holder = sp.Popen([sys.executable, "-c", "import fcntl, os, sys, time\n"
                       f"fd = os.open({str(home / '.in-use')!r}, os.O_RDWR)\n"
                       "fcntl.flock(fd, fcntl.LOCK_SH); print('held', flush=True); time.sleep(30)"],
                      stdout=sp.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        for fd in cli._HOME_LOCK.values():  # this process lets go of the home: only the holder holds it
            os.close(fd)
        cli._HOME_LOCK.clear()
        cli._prefect_env()
        assert (home / "storage").exists()
    finally:
        holder.kill()
        holder.wait()
    for fd in cli._HOME_LOCK.values():
        os.close(fd)
    cli._HOME_LOCK.clear()
    # a PREFECT_HOME the user chose is used as it is, never pruned
    mine = tmp_path / "mine"
    (mine / "storage").mkdir(parents=True)
    monkeypatch.setenv("PREFECT_HOME", str(mine))
    cli._prefect_env()
    assert os.environ["PREFECT_HOME"] == str(mine) and (mine / "storage").exists()


def test_sweep_refuses_an_unknown_fanout_in_one_line(tmp_path):
    code, err = _run(["sweep", str(tmp_path / "cases.csv"), "--out", str(tmp_path / "out"), "--fanout", "threads"])
    assert code == 2 and "--fanout 'threads' is not one of cases, pairs" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_a_mesh_with_non_finite_vertices_is_refused_before_the_mesh_libraries_load(tmp_path):
    """The first-contact check of a broken OBJ answers without importing trimesh, scipy or the
    config models (what made it take seconds on a loaded machine)."""
    import subprocess
    import sys

    bad = tmp_path / "nan.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 nan 0\nv 1 1 -inf  # two\nf 1 2 3\nf 2 3 4\n")
    code = ("import sys\nfrom consistentex.flows.cli import main\n"
            f"sys.argv = ['consistentex', 'texture', {str(bad)!r}, '--synthetic', '--out', {str(tmp_path / 'o')!r}]\n"
            "try:\n    main()\nexcept SystemExit as e:\n    code = e.code\n"
            "print(code, sorted(m for m in ('trimesh', 'scipy', 'consistentex.config') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.split("\n")[0] == "2 []", (r.stdout, r.stderr)
    assert r.stderr.strip() == f"consistentex: error: {bad}: 2 vertices are not finite (first at index 2)"
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("command", ["texture", "sweep"])
def test_prefect_is_not_imported_before_the_engine_session(tmp_path, command):
    """Prefect reads its settings (the kept server's URL among them) when it is imported: every
    command must reach its engine session with Prefect not yet imported."""
    import subprocess
    import sys

    spot = mesh_path("spot", "spot_triangulated.obj")
    if command == "texture":
        args = ["texture", str(spot), "--synthetic", "--out", str(tmp_path / "o")]
    else:
        (tmp_path / "m.csv").write_text(f"id,mesh,synthetic\na,{spot},true\n")
        args = ["sweep", str(tmp_path / "m.csv"), "--out", str(tmp_path / "o"), "--method", "average"]
    code = ("import sys\nfrom contextlib import contextmanager\nimport consistentex.flows.cli as cli\n"
            "@contextmanager\ndef probe(folder, **kw):\n    print('prefect imported:', 'prefect' in sys.modules, flush=True)\n"
            "    sys.exit(0)\n    yield\n"
            "cli.engine_session = probe\n"
            f"sys.argv = ['consistentex', *{args!r}]\ncli.main()\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "prefect imported: False" in r.stdout, (r.stdout, r.stderr[-2000:])
