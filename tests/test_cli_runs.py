"""Whole runs through the CLI as a user meets it (issue 15): two runs into one folder at once,
a store repaired after its data went missing, another --method reusing what it does not
affect, the low-coverage warning and strict JSON. Each run is a real ``consistentex texture``
process (Prefect included), so these are slow."""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .conftest import mesh_path

pytestmark = pytest.mark.slow

SMALL = ["--set", "rig.width=32", "--set", "rig.height=32", "--set", "rig.n_azimuth=4", "--set", "rig.elevations_deg=[0.0]",
         "--set", "eval.held_out_views=2", "--set", "bake.size=64", "--quiet"]


def _cli(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "consistentex.flows.cli", "texture", str(mesh_path("spot", "spot_triangulated.obj")),
            "--synthetic", "--out", str(out), *SMALL, *extra]


def _strict_json(path: Path) -> dict:
    def refuse(c):
        raise ValueError(f"not strict JSON: {c}")

    return json.loads(path.read_text(), parse_constant=refuse)


def _markers(out: Path) -> dict:
    from consistentex.tasks.store import RunStore

    s = RunStore.open_existing(out / "run.zarr")
    return {st: s.attrs(st).get("marker") for st in ("cameras", "render", "views", "select", "labels", "bake", "metrics")}


def _chunk_mtimes(out: Path, stage: str) -> dict:
    root = out / "run.zarr" / stage
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file() and "c" in p.parts}


def test_two_runs_into_one_folder_then_another_method_then_a_repair(tmp_path, cli_env):
    out = tmp_path / "D"
    env = {**cli_env, "PYTHONUNBUFFERED": "1"}
    first = subprocess.Popen(_cli(out, "--method", "average"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, env=env)
    lock = out / ".consistentex.lock"
    t0 = time.perf_counter()
    while not (lock.exists() and lock.read_text().startswith(f"pid {first.pid},")):
        assert first.poll() is None, first.communicate()
        assert time.perf_counter() - t0 < 120
        time.sleep(0.2)
    # the second run at the same time: one line, exit 2, the folder untouched
    second = subprocess.run(_cli(out, "--method", "average"), capture_output=True, text=True, env=env, timeout=300)
    assert second.returncode == 2, second.stderr
    err = [l for l in second.stderr.splitlines() if l.startswith("consistentex: error:")]
    assert len(err) == 1 and f"is in use by another consistentex run (pid {first.pid}," in err[0] and "--wait" in err[0]
    assert "Traceback" not in second.stderr
    # a third, with --wait and another method, waits for the first and then reuses its stages
    third = subprocess.Popen(_cli(out, "--method", "mvs", "--wait"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, env=env)
    o1, e1 = first.communicate(timeout=900)
    assert first.returncode == 0, e1
    after_first = _markers(out)
    first_metrics = _strict_json(out / "metrics.json")
    views_chunks = _chunk_mtimes(out, "views")
    o3, e3 = third.communicate(timeout=900)
    assert third.returncode == 0, e3
    assert "waiting for it to finish" in e3
    after_third = _markers(out)
    assert all(m and m["complete"] for m in after_third.values()), after_third
    for st in ("cameras", "render", "views", "select"):  # unaffected by --method: reused as they were
        assert after_third[st] == after_first[st], st
    assert _chunk_mtimes(out, "views") == views_chunks
    for st in ("labels", "bake", "metrics"):  # what --method changes: redone
        assert after_third[st] != after_first[st], st
    metrics = _strict_json(out / "metrics.json")
    assert metrics["method"] == "mvs"

    # low coverage (32-pixel views of spot leave most faces unseen): said in the terminal and the report
    assert first_metrics["coverage"] < 0.9
    warn = [l for l in e1.splitlines() if "warning: low coverage" in l]
    assert len(warn) == 1 and f"only {first_metrics['coverage']:.1%}" in warn[0], e1
    report = (out / "report.html").read_text()
    assert "low coverage: only" in report and "procedural" in report and "+y" in report

    # a store inconsistent anyway (a marker whose data is gone) is repaired by rerunning that stage
    import shutil

    shutil.rmtree(out / "run.zarr" / "views" / "images")
    fourth = subprocess.run(_cli(out, "--method", "mvs"), capture_output=True, text=True, env=env, timeout=900)
    assert fourth.returncode == 0, fourth.stderr
    after_fourth = _markers(out)
    assert after_fourth == after_third  # same fingerprints: the redone views are the same views
    from consistentex.tasks.store import RunStore

    s = RunStore.open_existing(out / "run.zarr")
    assert all(s.intact(st) for st in after_fourth)
    assert _chunk_mtimes(out, "views") != views_chunks  # views really were rewritten
