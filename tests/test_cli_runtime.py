"""The CLI around its engines, as a user meets it (issue 29): a quiet terminal with the engine
lines in the run's log, nothing left running after SIGTERM or SIGKILL, a kept server stopped
under a run, and a rerun with nothing to do that starts nothing.

Each run is a real ``consistentex texture`` process with no Prefect API configured (it starts a
temporary server of its own, as on a user's machine), so these are slow.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from .conftest import mesh_path

pytestmark = pytest.mark.slow

#: A small ``full`` run whose pair flows go to a local Dask cluster of 2 workers.
TINY_FULL = ["--set", "rig.width=48", "--set", "rig.height=48", "--set", "rig.n_azimuth=6", "--set",
             "rig.elevations_deg=[0, 30]", "--set", "rig.top=false", "--set", "rig.bottom=false", "--set",
             "bake.size=128", "--set", "eval.held_out_views=1", "--set", "alternation.iterations=1"]
#: What a line of an engine's log looks like in Prefect's console format, or a run link.
ENGINE_LINE = re.compile(r"\| (DEBUG|INFO) +\||\bdistributed\.|\bprefect\.|View at http|Traceback")


def _env(tmp_path: Path, **extra) -> dict:
    """No Prefect API, a private cache (no kept server of the user's), one thread per library."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_") and k != "CONSISTENTEX_NO_KEPT_SERVER"}
    env.update(XDG_CACHE_HOME=str(tmp_path / "cache"), PREFECT_HOME=str(tmp_path / "cache" / "prefect"),
               PREFECT_SERVER_ANALYTICS_ENABLED="false", OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1", **extra)
    return env


def _texture(out: Path, *extra: str) -> list[str]:
    spot = mesh_path("spot")
    return [sys.executable, "-m", "consistentex.flows.cli", "texture", str(spot / "spot_triangulated.obj"),
            "--synthetic", "--texture", str(spot / "spot_texture.png"), "--out", str(out), *TINY_FULL, *extra]


def _complete(out: Path, group: str) -> bool:
    try:
        m = json.loads((out / "run.zarr" / group / "zarr.json").read_text())["attributes"].get("marker") or {}
    except (OSError, ValueError, KeyError):
        return False
    return m.get("complete") is True


def _wait_for(pred, timeout: float, what: str) -> None:
    t0 = time.perf_counter()
    while not pred():
        assert time.perf_counter() - t0 < timeout, f"timed out waiting for {what}"
        time.sleep(0.2)


def _children(pid: int) -> list[int]:
    try:
        kids = [int(k) for k in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []
    return kids + [d for k in kids for d in _children(k)]


def _alive(pids) -> list[int]:
    out = []
    for p in pids:
        try:
            if Path(f"/proc/{p}/stat").read_text().split(")")[-1].split()[0] != "Z":
                out.append(p)
        except OSError:
            pass
    return out


def _servers_of(pids) -> list[int]:
    """Those of ``pids`` (and their descendants) that are a Prefect server or its watchdog."""
    hits = []
    for p in set(pids) | {d for p in pids for d in _children(p)}:
        try:
            cmd = Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if b"watchdog.py" in cmd or b"prefect server start" in cmd:
            hits.append(p)
    return hits


def test_terminal_shows_no_engine_line_and_a_rerun_with_nothing_to_do_starts_nothing(tmp_path):
    out = tmp_path / "run"
    env = _env(tmp_path)
    r = subprocess.run(_texture(out), env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    terminal = (r.stdout + r.stderr).replace("\r", "\n").splitlines()
    assert not [ln for ln in terminal if ENGINE_LINE.search(ln)], [ln for ln in terminal if ENGINE_LINE.search(ln)]
    log = (out / "engine.log").read_text()
    assert "Creating a new Dask cluster" in log and "prefect.flow_runs" in log  # kept, in the run's folder
    # --quiet, a stage that fans out again (other pair neighbours): the same quiet terminal
    r = subprocess.run(_texture(out, "--quiet", "--set", "align.max_neighbours=3"), env=env, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert not [ln for ln in (r.stdout + r.stderr).splitlines() if ENGINE_LINE.search(ln)], r.stderr
    summary = r.stdout.splitlines()[0]
    # a change after the pair flows (the evaluation): no Dask cluster is started for it
    clusters = (out / "engine.log").read_text().count("Creating a new Dask cluster")
    r = subprocess.run(_texture(out, "--quiet", "--set", "align.max_neighbours=3", "--set", "eval.held_out_views=2"),
                       env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (out / "engine.log").read_text().count("Creating a new Dask cluster") == clusters
    r = subprocess.run(_texture(out, "--quiet", "--set", "align.max_neighbours=3"), env=env, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = r.stdout.splitlines()[0]
    # Nothing to do: answered from the store alone. The API it is given is dead, so a run that
    # started Prefect, a server or a cluster would fail (or hang past the timeout).
    size = (out / "engine.log").stat().st_size
    dead = _env(tmp_path, PREFECT_API_URL="http://127.0.0.1:9/api")
    r = subprocess.run(_texture(out, "--quiet", "--set", "align.max_neighbours=3"), env=dead, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "is up to date" in r.stderr and r.stdout.splitlines()[0] == summary
    assert (out / "engine.log").stat().st_size == size
    # a change of where work runs (runtime.*) is no change of the result: still nothing to do
    r = subprocess.run(_texture(out, "--quiet", "--set", "align.max_neighbours=3", "--set", "runtime.workers=1"),
                       env=dead, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "is up to date" in r.stderr, r.stderr
    # a missing output is something to do
    from consistentex.config import load_config
    from consistentex.mesh import load_mesh
    from consistentex.tasks.context import finished_run, run_paths

    spot = mesh_path("spot")
    sets = [a for a in TINY_FULL if a != "--set"] + ["align.max_neighbours=3"]
    cfg = load_config(None, sets)
    paths = run_paths(str(spot / "spot_triangulated.obj"), str(out), None, str(spot / "spot_texture.png"))
    fp = load_mesh(spot / "spot_triangulated.obj").fingerprint()
    assert finished_run(out, fp, cfg, paths) is not None
    assert finished_run(out, fp, load_config(None, sets + ["seed=1"]), paths) is None
    (out / "report.html").unlink()
    assert finished_run(out, fp, cfg, paths) is None


@pytest.mark.parametrize("sig, group", [(signal.SIGTERM, False), (signal.SIGKILL, True), (signal.SIGINT, True)],
                         ids=["sigterm", "sigkill-group", "ctrl-c"])
def test_a_stopped_run_leaves_no_process_behind(tmp_path, sig, group):
    out = tmp_path / "run"
    tmp = tmp_path / "tmp"  # where the temporary server's home goes
    tmp.mkdir()
    p = subprocess.Popen(_texture(out, "--quiet"), env=_env(tmp_path, TMPDIR=str(tmp)), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        # mid-run: the views are selected, the alternation (and its Dask cluster) starts
        _wait_for(lambda: _complete(out, "select") or p.poll() is not None, 600, "the selection stage")
        assert p.poll() is None, p.stderr.read()
        time.sleep(3)
        tree = [p.pid] + _children(p.pid)
        servers = _servers_of([p.pid])
        assert len(servers) == 2, f"expected a watchdog and its server, found {servers}"
        (os.killpg if group else os.kill)(p.pid, sig)
        _, err = p.communicate(timeout=60)
        _wait_for(lambda: not _alive(tree + servers), 30, f"processes to end: {_alive(tree + servers)}")
        _wait_for(lambda: not list(tmp.glob("consistentex-prefect-*")), 10, "the server's temporary home to go")
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    if sig != signal.SIGKILL:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert "Traceback" not in err and len(lines) <= 3, err  # the two input lines, then one
        word = "stopped (SIGTERM)" if sig == signal.SIGTERM else "interrupted"
        assert word in lines[-1] and str(out) in lines[-1] and "run the same command again" in lines[-1]
        assert p.returncode == (143 if sig == signal.SIGTERM else 130)


def test_a_kept_server_stopped_under_a_run(tmp_path):
    env = _env(tmp_path)
    cli = [sys.executable, "-m", "consistentex.flows.cli"]
    r = subprocess.run([*cli, "server", "start"], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "run"
    # larger views and two alternations: the server is stopped well before the run's end
    longer = ["--set", "rig.width=96", "--set", "rig.height=96", "--set", "alternation.iterations=2"]
    p = subprocess.Popen(_texture(out, "--quiet", *longer), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    lines: list[tuple[float, str]] = []
    reader = threading.Thread(target=lambda: [lines.append((time.perf_counter(), ln)) for ln in p.stderr], daemon=True)
    reader.start()
    try:
        _wait_for(lambda: _complete(out, "select") or p.poll() is not None, 600, "the selection stage")
        assert p.poll() is None
        assert not _servers_of([p.pid])  # it uses the kept server, none of its own
        # refused while the run uses it, in one line that names the run
        r = subprocess.run([*cli, "server", "stop"], env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "in use by 1 run" in r.stderr and f"pid {p.pid} " in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
        # forced: the run says so in one line within 30 s, then goes on with a server of its own
        r = subprocess.run([*cli, "server", "stop", "--force"], env=env, capture_output=True, text=True, timeout=60)
        stopped = time.perf_counter()
        assert r.returncode == 0 and "stopped the Prefect server" in r.stdout, r.stderr
        p.wait(timeout=900)  # (not communicate(): it would read stderr too, racing the reader for its lines)
        out_text = p.stdout.read()
        reader.join(5)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        # a failure above must not leave the kept server running (it outlives its command by design)
        subprocess.run([*cli, "server", "stop", "--force"], env=env, capture_output=True, timeout=60)
    said = [(t, ln) for t, ln in lines if "stopped answering" in ln]
    assert len(said) == 1 and said[0][0] - stopped < 30, lines
    assert "going on with a temporary server" in said[0][1]
    assert p.returncode == 0 and "wrote" in out_text, [ln for _, ln in lines]
    assert not [ln for _, ln in lines if "Traceback" in ln or "ConnectError" in ln]
    assert not _servers_of([p.pid])
    r = subprocess.run([*cli, "server", "status"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no kept server" in r.stdout
