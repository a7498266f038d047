"""Reliability of the run store (issue 9): a run killed with SIGKILL during a stage and rerun gives
the ``textured.png`` of an uninterrupted run, bit for bit; changing one config field reruns
exactly the stages that depend on it; a new package version reruns every stage.

The killed runs are ``consistentex texture`` processes pointed at this session's Prefect test
server (``PREFECT_API_URL``: no temporary server per process). Which stages a rerun redid is read
from the store itself: a stage that is skipped never rewrites its group's ``zarr.json`` (its
attrs hold the completion marker), one that reruns clears and rewrites it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import mesh_path

pytestmark = pytest.mark.slow

#: Stage groups of a baseline ('average') run, in order, with the config sections each one's
#: marker names (tasks/stages.py, tasks/finish.py): a changed field reruns its stage and every
#: later one (each stage's inputs are the previous one's fingerprint).
AVERAGE_STAGES = ("cameras", "render", "views", "select", "labels", "bake", "metrics")

SMALL = ["--set", "rig.width=64", "--set", "rig.height=64", "--set", "bake.size=256", "--set", "eval.held_out_views=2"]
FEW_CAMERAS = ["--set", "rig.n_azimuth=6", "--set", "rig.elevations_deg=[0, 30]", "--set", "rig.top=false",
               "--set", "rig.bottom=false", "--set", "runtime.workers=1"]


def _spot_args() -> list[str]:
    spot = mesh_path("spot")
    return [str(spot / "spot_triangulated.obj"), "--synthetic", "--texture", str(spot / "spot_texture.png")]


def _cmd(out: Path, method: str, extra: list[str]) -> list[str]:
    return [sys.executable, "-m", "consistentex.flows.cli", "texture", *_spot_args(), "--out", str(out),
            "--method", method, "--quiet", *SMALL, *extra]


def _run(env, out: Path, method: str, extra: list[str] = ()) -> None:
    r = subprocess.run(_cmd(out, method, list(extra)), env=env, capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, r.stderr[-3000:]


def _marker(store: Path, group: str) -> dict | None:
    try:
        return json.loads((store / group / "zarr.json").read_text()).get("attributes", {}).get("marker")
    except (OSError, ValueError):
        return None


def _complete(store: Path, group: str) -> bool:
    m = _marker(store, group)
    return bool(m and m.get("complete"))


def _run_and_kill(env, out: Path, method: str, extra: list[str], when) -> dict:
    """Start a run, SIGKILL its process group as soon as ``when(store)`` holds (polled every
    10 ms); returns what the store looked like then. Fails when the run ended first."""
    store = out / "run.zarr"
    proc = subprocess.Popen(_cmd(out, method, list(extra)), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        t0 = time.perf_counter()
        while not when(store):
            if proc.poll() is not None:
                pytest.fail(f"the run ended (code {proc.returncode}) before the kill point: {proc.stderr.read()[-2000:]}")
            if time.perf_counter() - t0 > 1500:
                pytest.fail("kill point not reached in 1500 s")
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(30)
    assert proc.returncode == -signal.SIGKILL
    return {g: _complete(store, g) for g in (*AVERAGE_STAGES, "iter/0/flow", "iter/0/warp", "iter/0/labels")}


def _png(out: Path) -> bytes:
    return (out / "textured.png").read_bytes()


@pytest.fixture(scope="module")
def average_reference(cli_env, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref-average")
    _run(cli_env, out, "average")
    return out


def _after(stage: str):
    """Kill point: ``stage`` has just been marked complete (the next stage is running)."""
    return lambda store: _complete(store, stage)


# Killed while the views stage writes its zarr chunks, and while bake writes the output files:
# the two kinds of write a kill can leave half done (the full method's fan-out is the next test).
@pytest.mark.parametrize("after", ["render", "labels"])
def test_average_killed_during_a_stage_then_rerun_matches(cli_env, average_reference, tmp_path, after):
    nxt = AVERAGE_STAGES[AVERAGE_STAGES.index(after) + 1]
    seen = _run_and_kill(cli_env, tmp_path, "average", [], _after(after))
    assert seen[after] and not seen["metrics"], seen  # killed after `after`, before the end
    _run(cli_env, tmp_path, "average")
    assert all(_complete(tmp_path / "run.zarr", g) for g in AVERAGE_STAGES), nxt
    assert _png(tmp_path) == _png(average_reference)


def test_full_killed_during_the_pair_fan_out_then_rerun_matches(cli_env, tmp_path_factory):
    ref = tmp_path_factory.mktemp("ref-full")
    _run(cli_env, ref, "full", FEW_CAMERAS)
    ref_store = ref / "run.zarr"
    assert _complete(ref_store, "iter/0/flow") and _complete(ref_store, "iter/0/labels")

    out = tmp_path_factory.mktemp("killed-full")

    def in_fan_out(store: Path) -> bool:
        # the flow stage is prepared (its group and arrays exist) but not complete
        return (store / "iter" / "0" / "flow" / "zarr.json").exists() and not _complete(store, "iter/0/flow")

    seen = _run_and_kill(cli_env, out, "full", FEW_CAMERAS, in_fan_out)
    assert not seen["iter/0/flow"] and not seen["bake"], seen
    # the rerun finishes the missing pairs and is killed in turn during the joint warp of
    # iteration 0 (the flows complete, the labels not yet); a second rerun finishes the run
    seen = _run_and_kill(cli_env, out, "full", FEW_CAMERAS, _after("iter/0/flow"))
    assert seen["iter/0/flow"] and not seen["iter/0/labels"], seen
    _run(cli_env, out, "full", FEW_CAMERAS)
    assert _png(out) == _png(ref)


# --- what a rerun redoes ----------------------------------------------------------------------

def _stamps(store: Path) -> dict:
    """Per stage group: (mtime_ns, bytes) of its zarr.json (rewritten only when the stage reruns)."""
    out = {}
    for g in AVERAGE_STAGES:
        p = store / g / "zarr.json"
        out[g] = (p.stat().st_mtime_ns, p.read_bytes())
    return out


def _rerun_stages(before: dict, after: dict) -> set:
    return {g for g in AVERAGE_STAGES if before[g] != after[g]}


def _texture_in_process(out: Path, overrides: list[str]) -> None:
    from consistentex.config import load_config
    from consistentex.flows.texture import texture_mesh

    spot = mesh_path("spot")
    sets = ["method=average", "rig.width=64", "rig.height=64", "bake.size=256", "eval.held_out_views=2", *overrides]
    cfg = load_config(None, sets)
    texture_mesh(str(spot / "spot_triangulated.obj"), str(out), texture=str(spot / "spot_texture.png"),
                 config=cfg.model_dump(mode="json"))


@pytest.fixture(scope="module")
def average_store(tmp_path_factory):
    out = tmp_path_factory.mktemp("rerun-average")
    _texture_in_process(out, [])
    return out


@pytest.mark.parametrize("override, expected", [
    ([], set()),                                                   # nothing changed: nothing reruns
    (["eval.held_out_views=3"], {"metrics"}),
    (["bake.gutter=2"], {"bake", "metrics"}),
    (["perturb.drift_px=1.0"], {"views", "select", "labels", "bake", "metrics"}),
    (["rig.fov_deg=45"], set(AVERAGE_STAGES)),
])
def test_changing_one_field_reruns_exactly_its_stages(average_store, override, expected):
    store = average_store / "run.zarr"
    _texture_in_process(average_store, [])  # back to the reference config (a no-op after the first)
    before = _stamps(store)
    time.sleep(0.01)  # distinct mtimes even on coarse clocks
    _texture_in_process(average_store, override)
    assert _rerun_stages(before, _stamps(store)) == expected


def test_a_new_package_version_reruns_every_stage(average_store, monkeypatch):
    import consistentex

    store = average_store / "run.zarr"
    _texture_in_process(average_store, [])
    before = _stamps(store)
    monkeypatch.setattr(consistentex, "__version__", consistentex.__version__ + ".post1")
    time.sleep(0.01)
    _texture_in_process(average_store, [])
    assert _rerun_stages(before, _stamps(store)) == set(AVERAGE_STAGES)
