"""The dataset sweep: summary, resume, bad cases, a killed worker, a SIGKILLed sweep, files written,
the deployment through a process worker, and the evaluation manifest.

Tiny cases (procedural blobs of 320 faces, 6 views of 48x48, method ``average``) so that a sweep
is dominated by process and cluster start-up; the reference for every row is the case's own
``metrics.json`` (what ``texture_mesh`` measured) and, for interrupted sweeps, the summary of an
uninterrupted one (same inputs: bit for bit the same metrics on the CPU).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from consistentex.sweep_summary import DETERMINISTIC_FIELDS, read_summary_csv

from ..conftest import REPO

pytestmark = [pytest.mark.slow, pytest.mark.gl]

TINY = ["rig.width=48", "rig.height=48", "rig.n_azimuth=4", "rig.elevations_deg=[0]", "bake.size=64",
        "eval.held_out_views=1"]


def _blob(path: Path, seed: int) -> None:
    import trimesh

    from consistentex.procedural import procedural_mesh

    V, F = procedural_mesh("blob", subdivisions=2, seed=seed)
    trimesh.Trimesh(V, F, process=False).export(path)


def _manifest(folder: Path, n: int = 3, extra: str = "") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        _blob(folder / f"blob{k}.obj", k)
    p = folder / "cases.csv"
    p.write_text("id,mesh,synthetic,seed\n" + "".join(f"c{k},blob{k}.obj,true,{k}\n" for k in range(n)) + extra)
    return p


def _det(rows):
    return [{k: r[k] for k in DETERMINISTIC_FIELDS} for r in rows]


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    return _manifest(tmp_path_factory.mktemp("cases"))


@pytest.fixture(scope="module")
def swept(cases, tmp_path_factory):
    """An uninterrupted sweep of the 3 tiny cases on 2 local workers."""
    from consistentex.flows.sweep import run_sweep

    out = tmp_path_factory.mktemp("sweep") / "out"
    res = run_sweep(str(cases), str(out), ["average"], TINY, workers=2)
    return out, res


def test_sweep_summary_matches_every_case(swept):
    out, res = swept
    assert res["counts"] == {"done": 3, "failed": 0} and res["ran"] == 3
    rows = read_summary_csv(out / "summary.csv")
    assert [(r["case"], r["method"], r["status"]) for r in rows] == [(f"c{k}", "average", "done") for k in range(3)]
    for r in rows:
        m = json.loads((out / r["case"] / "average" / "metrics.json").read_text())
        assert r["psnr"] == m["psnr"] and r["ssim"] == m["ssim"] and r["coverage"] == m["coverage"]
        assert r["seam_error"] == m["seam_error"]["seam"]
        assert r["consensus_psnr"] == m.get("consensus_psnr")
        assert r["consensus_psnr"] is not None  # synthetic cases at the default perturbations: recorded
        assert (out / r["report"]).is_file() and r["seconds"] > 0 and r["peak_rss_mb"] > 50 and r["attempts"] == 1
    assert all((r["kind"], r["severity"]) == ("all", "0.9/0.25/3") for r in rows)  # the default perturbation
    with open(out / "paired.csv", newline="") as f:
        paired = list(csv.DictReader(f))
    assert {(r["kind"], r["method"]) for r in paired} == {("*", "average"), ("all", "average")}
    html = (out / "summary.html").read_text()
    assert "Average (baseline)" in html and "<svg" in html and 'href="c1/average/report.html"' in html
    assert "no full runs in this sweep" in html
    (entry,) = res["table"]
    psnr = [r["psnr"] for r in rows]
    assert entry["done"] == 3 and abs(entry["psnr"]["mean"] - sum(psnr) / 3) < 1e-12
    assert entry["psnr"]["min"] == min(psnr) and entry["psnr"]["max"] == max(psnr)


def test_summary_rows_name_each_cases_kind(tmp_path):
    """kind and severity from each unit's resolved config (the row's flags over the sweep's --set),
    filled in at summary time; imported views and a config that does not validate say so."""
    from consistentex.flows.sweep_plan import label_rows, plan
    from consistentex.manifest import load_manifest
    from consistentex.sweep_summary import case_row

    p = tmp_path / "m.csv"
    p.write_text("id,mesh,views,synthetic,flags\n"
                 "a,x.obj,,true,perturb.content_severity=0.6 perturb.illumination_severity=0 perturb.drift_px=0\n"
                 "b,x.obj,,true,\n"
                 "c,x.obj,t/transforms.json,,\n"
                 "d,x.obj,,true,perturb.drift_px=-1\n")
    units = plan(load_manifest(p), tmp_path / "out", ["full", "average"], ["perturb.drift_px=5"])
    rows = label_rows(units, [case_row(u.case.id, u.method, "failed") for u in units])
    assert [(r["case"], r["method"], r["kind"], r["severity"]) for r in rows] == [
        ("a", "full", "content", "0.6"), ("a", "average", "content", "0.6"),
        ("b", "full", "all", "0.9/0.25/5"), ("b", "average", "all", "0.9/0.25/5"),
        ("c", "full", "imported", ""), ("c", "average", "imported", ""),
        ("d", "full", "", ""), ("d", "average", "", "")]


def test_rerun_skips_finished_cases(swept, cases):
    from consistentex.flows.sweep import run_sweep

    out, first = swept
    markers = {p: p.stat().st_mtime_ns for p in out.glob("*/average/case.json")}
    stores = {p: p.stat().st_mtime_ns for p in out.glob("*/average/metrics.json")}
    res = run_sweep(str(cases), str(out), ["average"], TINY, workers=2)
    assert res["ran"] == 0 and res["counts"]["done"] == 3
    assert {p: p.stat().st_mtime_ns for p in markers} == markers
    assert {p: p.stat().st_mtime_ns for p in stores} == stores
    assert _det(res["rows"]) == _det(first["rows"])
    # a changed override is another case: it runs again
    res2 = run_sweep(str(cases), str(out), ["average"], TINY + ["eval.held_out_views=2"], workers=1)
    assert res2["ran"] == 3


def test_summary_only_summarizes_what_finished_and_runs_nothing(swept, cases, tmp_path):
    """``sweep --summary-only`` on a sweep with one case unfinished (its marker gone) and one
    method never run: the summaries hold the two finished rows, the terminal the paired table and
    the counts; nothing runs, the sweep's record stays, and it works while the sweep's lock is held
    (a sweep running in another terminal)."""
    import shutil

    from consistentex.tasks.store import run_lock

    out = tmp_path / "out"
    shutil.copytree(swept[0], out)
    (out / "c2" / "average" / "case.json").unlink()
    record = (out / "sweep.json").read_bytes()
    stores = {p: p.stat().st_mtime_ns for p in out.glob("*/average/metrics.json")}
    sets = json.loads(record)["sets"]  # TINY, or more after test_rerun_skips_finished_cases reran the sweep
    args = [sys.executable, "-m", "consistentex.flows.cli", "sweep", str(cases), "--out", str(out), "--method",
            "average", "--method", "mvs", "--summary-only"] + [a for s in sets for a in ("--set", s)]
    with run_lock(out):
        r = subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert "2 done, 0 failed, 4 not finished" in r.stdout and "| average |" in r.stdout, r.stdout
    rows = read_summary_csv(out / "summary.csv")
    assert [(x["case"], x["method"]) for x in rows] == [("c0", "average"), ("c1", "average")]
    assert "A partial summary: 2 runs finished, 4 not (yet)." in (out / "summary.html").read_text()
    assert (out / "sweep.json").read_bytes() == record
    assert {p: p.stat().st_mtime_ns for p in stores} == stores and not (out / "c0" / "mvs").exists()


def test_summary_only_takes_the_sweeps_methods_and_counts_failed_runs(swept, cases, tmp_path):
    """Without ``--method`` and ``--set``, ``--summary-only`` summarizes the sweep's own (from
    ``sweep.json``; with the defaults instead every run would look unfinished), and a run whose
    last attempt failed is a failed row, not an unfinished one."""
    import shutil

    out = tmp_path / "out"
    shutil.copytree(swept[0], out)
    marker = out / "c1" / "average" / "case.json"
    m = json.loads(marker.read_text())
    marker.write_text(json.dumps({"status": "failed", "key": m["key"],
                                  "row": {**m["row"], "status": "failed", "error": "boom"}}))
    (out / "c2" / "average" / "case.json").unlink()
    record = (out / "sweep.json").read_bytes()
    r = subprocess.run([sys.executable, "-m", "consistentex.flows.cli", "sweep", str(cases), "--out", str(out),
                        "--summary-only"], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert "1 done, 1 failed, 1 not finished" in r.stdout, r.stdout
    rows = read_summary_csv(out / "summary.csv")
    assert [(x["case"], x["status"]) for x in rows] == [("c0", "done"), ("c1", "failed")]
    assert rows[1]["error"] == "boom" and (out / "sweep.json").read_bytes() == record


def test_summary_only_of_runs_never_made_writes_nothing(swept, cases, tmp_path):
    """``--summary-only --method best-view`` (the sweep's ``--set`` values from its record) on a
    sweep that never ran it: one line on stderr, exit 2, and the sweep's summaries as they were."""
    import shutil

    out = tmp_path / "out"
    shutil.copytree(swept[0], out)
    before = {n: (out / n).read_bytes() for n in ("summary.csv", "paired.csv", "summary.html", "sweep.json")}
    r = subprocess.run([sys.executable, "-m", "consistentex.flows.cli", "sweep", str(cases), "--out", str(out),
                        "--method", "best-view", "--summary-only"], capture_output=True, text=True, timeout=300,
                       cwd=REPO)
    assert r.returncode == 2 and "no run of" in r.stderr and "nothing written" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert {n: (out / n).read_bytes() for n in before} == before


def test_bad_cases_fail_alone(tmp_path):
    from consistentex.flows.sweep import run_sweep

    folder = tmp_path / "m"
    extra = ("missing,nope.obj,true,0\ncorrupt,corrupt.obj,true,0\nbadviews,blob0.obj,,,\n"
             "badcfg,blob1.obj,true,0\n")
    p = _manifest(folder, 2, "")
    (folder / "corrupt.obj").write_text("v 0 0 0\nv 1 oops\nf 1 2 9\n")
    (folder / "views").mkdir()
    (folder / "views" / "transforms.json").write_text("{not json")
    _blob(tmp_path / "elsewhere.obj", 5)  # outside the manifest's folder, named by its absolute path
    rows = p.read_text().splitlines()
    rows[0] = "id,mesh,synthetic,seed,views,flags"
    rows = [rows[0]] + [r + ",," for r in rows[1:]]
    rows += ["missing,nope.obj,true,0,,", "corrupt,corrupt.obj,true,0,,", "badviews,blob0.obj,,,views/transforms.json,",
             "badcfg,blob1.obj,true,0,,rig.width=3", f"absolute,{tmp_path / 'elsewhere.obj'},true,5,,"]
    p.write_text("\n".join(rows) + "\n")
    t0 = time.perf_counter()
    res = run_sweep(str(p), str(tmp_path / "out"), ["average"], TINY, workers=2)
    by = {r["case"]: r for r in res["rows"]}
    assert [by[c]["status"] for c in ("c0", "c1", "absolute")] == ["done", "done", "done"]
    for c, words in (("missing", "nope.obj"), ("corrupt", "corrupt.obj"), ("badviews", "transforms.json"),
                     ("badcfg", "rig.width")):
        r = by[c]
        assert r["status"] == "failed" and words in r["error"] and "\n" not in r["error"], r
        assert "Error" in r["error"].split(":")[0]  # the exception class leads the line
    assert res["counts"] == {"done": 3, "failed": 4}
    # written to the summary and the case markers too
    summary = {r["case"]: r for r in read_summary_csv(tmp_path / "out" / "summary.csv")}
    assert summary["missing"]["error"] == by["missing"]["error"]
    assert json.loads((tmp_path / "out" / "corrupt" / "average" / "case.json").read_text())["status"] == "failed"
    assert time.perf_counter() - t0 < 600


def test_retry_condition_never_retries_bad_input():
    from prefect.states import Failed

    from consistentex.errors import InputError, MeshError, StoreError
    from consistentex.flows.sweep import transient

    def state(exc):
        from prefect.states import exception_to_failed_state  # noqa: F401

        s = Failed(data=exc)
        return s

    assert not transient(None, None, state(MeshError("mesh x.obj: bad")))
    assert not transient(None, None, state(InputError("bad")))
    assert not transient(None, None, state(StoreError("another mesh")))
    assert transient(None, None, state(OSError("connection reset")))
    assert transient(None, None, state(RuntimeError("worker lost")))


def test_killed_worker_loses_no_case(cases, swept, tmp_path):
    """SIGKILL one of two workers while the first case runs: the sweep finishes every case (the
    lost task runs again elsewhere), with the same metrics as the uninterrupted sweep."""
    from distributed import Client, LocalCluster

    from consistentex.flows.runtime import THREAD_ENV, current_api_url
    from consistentex.flows.sweep import run_sweep

    out = tmp_path / "out"
    env = dict(THREAD_ENV, PREFECT_API_URL=current_api_url())
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, env=env) as cluster, \
            Client(cluster) as client:
        killed = {}

        def killer():
            deadline = time.time() + 300
            while not list(out.glob("*/average/run.zarr")) and time.time() < deadline:
                time.sleep(0.2)
            pids = client.run(os.getpid)
            victim = sorted(pids.items())[0][1]
            os.kill(victim, signal.SIGKILL)
            killed["pid"] = victim

        th = threading.Thread(target=killer, daemon=True)
        th.start()
        res = run_sweep(str(cases), str(out), ["average"], TINY, dask_address=cluster.scheduler_address)
        th.join(10)
    assert killed, "no worker was killed"
    assert res["counts"] == {"done": 3, "failed": 0}, res["rows"]
    assert _det(res["rows"]) == _det(swept[1]["rows"])


def _cli(args, env, **kw):
    return subprocess.Popen([sys.executable, "-m", "consistentex.flows.cli", *args], env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def _sandbox_env(root: Path) -> dict:
    from consistentex.flows.runtime import current_api_url

    env = dict(os.environ)
    for d in ("home", "cache", "tmp", "cwd"):
        (root / d).mkdir(parents=True, exist_ok=True)
    env.update(HOME=str(root / "home"), XDG_CACHE_HOME=str(root / "cache"), TMPDIR=str(root / "tmp"),
               PREFECT_API_URL=current_api_url() or "")
    env.pop("PREFECT_HOME", None)
    return env


def _tree(root: Path) -> set:
    return {p for p in root.rglob("*") if p.is_file()}


def test_sigkill_rerun_gives_the_same_summary_and_writes_nothing_outside(cases, swept, tmp_path):
    """SIGKILL the whole sweep (its process group) after the first case finished, rerun the same
    command: the summary equals the uninterrupted sweep's, finished cases are not redone, and
    nothing is written outside DIR but Prefect's and Dask's folders."""
    sandbox = tmp_path / "box"
    env = _sandbox_env(sandbox)
    out = sandbox / "out"
    before = _tree(cases.parent)
    args = ["sweep", str(cases), "--out", str(out), "--method", "average", "--workers", "2", "--quiet",
            *[a for s in TINY for a in ("--set", s)]]
    proc = _cli(args, env, cwd=sandbox / "cwd")
    deadline = time.time() + 400
    while time.time() < deadline and proc.poll() is None:
        done = [p for p in out.glob("*/average/case.json") if json.loads(p.read_text())["status"] == "done"]
        if done:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[0][-3000:]
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = {p: p.stat().st_mtime_ns for p in out.glob("*/average/case.json")
                if json.loads(p.read_text())["status"] == "done"}
    assert finished and not (out / "summary.csv").exists()
    rerun = _cli(args, env, cwd=sandbox / "cwd")
    log = rerun.communicate(timeout=500)[0]
    assert rerun.returncode == 0, log[-3000:]
    assert "3 done, 0 failed" in log
    assert {p: p.stat().st_mtime_ns for p in finished} == finished  # not redone
    # (the first sweep's rows as returned: a later test reruns its folder with another config)
    assert _det(read_summary_csv(out / "summary.csv")) == _det(swept[1]["rows"])
    # once more, nothing to do: answered from the case markers before Prefect or a cluster starts
    # (the API it is given is dead: anything that used it would fail)
    again = _cli(args, {**env, "PREFECT_API_URL": "http://127.0.0.1:9/api"}, cwd=sandbox / "cwd")
    log = again.communicate(timeout=120)[0]
    assert again.returncode == 0 and "is up to date" in log and "3 done, 0 failed (0 run now)" in log, log[-3000:]
    assert _det(read_summary_csv(out / "summary.csv")) == _det(swept[1]["rows"])
    # nothing outside DIR, Prefect's home and the temporary folder (Dask scratch, server home)
    assert _tree(cases.parent) == before
    assert not _tree(sandbox / "cwd") and not _tree(sandbox / "home")
    # Mesa's EGL driver keeps compiled shaders in $XDG_CACHE_HOME/mesa_shader_cache (named in deployments/README.md)
    allowed = (out, sandbox / "cache" / "consistentex", sandbox / "cache" / "mesa_shader_cache", sandbox / "tmp")
    stray = [p for p in _tree(sandbox) if not any(a in p.parents for a in allowed)]
    assert not stray, stray


def test_cli_refuses_a_bad_manifest_in_one_line(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("id,mesh,synthetic\na b,/data/outside.obj,true\n")
    r = subprocess.run([sys.executable, "-m", "consistentex.flows.cli", "sweep", str(p), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "id 'a b'" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([sys.executable, "-m", "consistentex.flows.cli", "sweep", str(p), "--out", str(tmp_path / "o"),
                        "--method", "fancy"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2


def test_deployment_runs_through_a_process_worker(tmp_path):
    """deployments/prefect.yaml deployed to a loopback server, one run through a process worker
    (--run-once) on a 2-case manifest: both cases done, summary written."""
    from consistentex.flows.runtime import ensure_prefect_server

    cases_p = _manifest(tmp_path / "m", 2)
    out = tmp_path / "out"
    home = tmp_path / "prefect-home"
    with ensure_prefect_server(home=home) as url:  # the harness's server (loopback) when it is set
        env = dict(os.environ, PREFECT_API_URL=url, PREFECT_HOME=str(home), PREFECT_LOGGING_LEVEL="WARNING")

        def prefect(*a, timeout=300):
            r = subprocess.run([sys.executable, "-m", "prefect", *a], env=env, cwd=REPO, capture_output=True,
                               text=True, timeout=timeout)
            assert r.returncode == 0, (a, r.stdout[-2000:], r.stderr[-2000:])
            return r.stdout

        prefect("work-pool", "create", "consistentex-process", "--type", "process", "--overwrite")
        prefect("--no-prompt", "deploy", "--prefect-file", "deployments/prefect.yaml", "--all")
        listed = prefect("deployment", "ls")
        assert "texture-sweep" in listed
        params = json.dumps({"manifest": str(cases_p), "out": str(out), "methods": ["average"], "sets": TINY,
                             "workers": 1})
        prefect("deployment", "run", "texture-sweep/texture-sweep", "--params", params)
        prefect("worker", "start", "--pool", "consistentex-process", "--run-once", timeout=600)
    rows = read_summary_csv(out / "summary.csv")
    assert [(r["case"], r["status"]) for r in rows] == [("c0", "done"), ("c1", "done")]
    assert (out / "summary.html").is_file()


def test_evalset_manifest(tmp_path):
    """The 300-case manifest: parses, every path inside its folder and present, the three kinds at
    three severities, unique (shape, inconsistency) pairs, the 6-case version its prefix."""
    from consistentex.evalset import write_evalset
    from consistentex.manifest import load_manifest

    from ..conftest import MESHES

    p = write_evalset(tmp_path / "ev", 300, MESHES if MESHES.is_dir() else None, texture_size=64)
    cases = load_manifest(p)
    assert len(cases) == 300 and len({c.id for c in cases}) == 300
    for c in cases:
        assert c.mesh.exists() and (c.texture is None or c.texture.exists()) and c.synthetic
    kinds = {}
    pairs = set()
    for c in cases:
        on = [o for o in c.overrides if o.startswith("perturb.") and not o.endswith("=0")]
        assert len(on) == 1, c.overrides
        kinds.setdefault(on[0].split("=")[0], set()).add(on[0].split("=")[1])
        pairs.add((str(c.mesh), str(c.texture), on[0]))
    assert {k: len(v) for k, v in kinds.items()} == {"perturb.content_severity": 3,
                                                      "perturb.illumination_severity": 3, "perturb.drift_px": 3}
    assert len(pairs) == 300
    assert len({(str(c.mesh), str(c.texture)) for c in cases}) >= 24
    six = load_manifest(write_evalset(tmp_path / "ci", 6, MESHES if MESHES.is_dir() else None, texture_size=64))
    assert [(c.id, c.overrides) for c in six] == [(c.id, c.overrides) for c in cases[:6]]
    with open(p) as f:
        assert next(csv.reader(f))[:3] == ["id", "mesh", "views"]


def test_ci_evaluation_set_through_the_sweep(tmp_path):
    """CI's 6-case version of the 300-case evaluation manifest, through ``texture_sweep`` as a
    user runs it: the default method and the strongest baseline on every case, every row done,
    the summary's table and its per-case links. (The table with every method of the paper is
    ``benchmarks/bench_sweep.py --table``: about 3 minutes, too long for CI.)"""
    from consistentex.evalset import write_evalset
    from consistentex.flows.sweep import run_sweep

    from ..conftest import MESHES

    six = write_evalset(tmp_path / "ci", 6, MESHES if MESHES.is_dir() else None, texture_size=64)
    out = tmp_path / "out"
    small = ["rig.width=48", "rig.height=48", "rig.n_azimuth=4", "rig.elevations_deg=[-20,30]", "bake.size=64",
             "eval.held_out_views=1"]
    res = run_sweep(str(six), str(out), ["full", "average"], small, workers=2)
    rows = read_summary_csv(out / "summary.csv")
    assert len(rows) == 12 and len({r["case"] for r in rows}) == 6
    bad = [f"{r['case']}/{r['method']}: {r['error']}" for r in rows if r["status"] != "done"]
    assert not bad, bad
    for r in rows:
        assert 10.0 < float(r["psnr"]) < 80.0 and 0.0 < float(r["ssim"]) <= 1.0, r
        assert (out / r["report"]).is_file()
        m = json.loads((out / r["case"] / r["method"] / "metrics.json").read_text())
        assert m["method"] == r["method"] and abs(m["psnr"] - float(r["psnr"])) < 1e-6
    table = {e["method"]: e for e in res["table"]}
    assert list(table) == ["average", "full"]  # the paper's table order, not the command's
    assert all(e["done"] == 6 and e["failed"] == 0 for e in table.values())
    html = (out / "summary.html").read_text()
    assert all(f">{m}<" in html for m in table)


def test_fanout_choice(tmp_path):
    """"pairs": the full cases in turn whenever there is a cluster; baselines and full
    --no-align (no pair flows) always side by side; "cases" (the default): all side by side; one
    worker: nothing to spread. A bad choice is refused in one line."""
    from consistentex.errors import InputError
    from consistentex.flows.sweep import in_turn, plan
    from consistentex.manifest import load_manifest

    p = _manifest(tmp_path / "m", n=1)
    full, avg, noalign = plan(load_manifest(p), tmp_path / "out", ["full", "average", "full-no-align"], TINY)
    assert [in_turn(full, "pairs", w, None) for w in (1, 2, 4)] == [False, True, True]
    assert in_turn(full, "pairs", 1, "tcp://127.0.0.1:8786")
    assert not any(in_turn(u, f, 2, None) for u in (avg, noalign) for f in ("pairs", "cases"))
    assert not in_turn(full, "cases", 2, None)
    with pytest.raises(InputError, match="fanout must be one of cases, pairs"):
        in_turn(full, "auto", 2, None)


def test_pairs_fanout_runs_the_full_cases_in_turn_on_the_cluster(tmp_path):
    """fanout "pairs" on 2 local workers: every row done, the full cases ran in this process with
    their pair tasks on the sweep's cluster (the config each ran with names its scheduler; the
    plan's key does not, so a rerun with the default fanout skips them), the baseline in a worker."""
    from consistentex.flows.sweep import run_sweep

    p = _manifest(tmp_path / "m", n=1)
    out = tmp_path / "out"
    res = run_sweep(str(p), str(out), ["full", "average"], TINY, workers=2, fanout="pairs")
    assert res["counts"] == {"done": 2, "failed": 0}
    for r in res["rows"]:
        ran = yaml.safe_load((out / r["case"] / r["method"] / "config.yaml").read_text())["runtime"]
        if r["method"] == "full":
            assert str(ran["dask_address"]).startswith("tcp://127.0.0.1:"), ran
            assert (out / r["case"] / "full" / "run.zarr" / "iter" / "0" / "flow").is_dir()
        else:
            assert ran["dask_address"] is None and ran["workers"] == 1, ran
    again = run_sweep(str(p), str(out), ["full", "average"], TINY, workers=1)
    assert again["ran"] == 0 and again["counts"] == res["counts"]


def test_a_cases_methods_start_from_its_full_run_and_give_the_same_result(tmp_path):
    """The other methods of a case start from the store of its ``full`` run (donor): they reuse
    what their config shares with it (the views always; ``full-1-iter`` the whole first
    iteration) and give bit for bit the rows of the same methods run from an empty store; their
    metrics time only the stages of their own result."""
    from consistentex.flows.sweep import run_sweep
    from consistentex.tasks.store import RunStore

    p = _manifest(tmp_path / "m", n=1)
    methods = ["full-1-iter", "full", "average"]   # the donor need not come first
    seeded = run_sweep(str(p), str(tmp_path / "seeded"), methods, TINY, workers=1)
    alone = run_sweep(str(p), str(tmp_path / "alone"), ["full-1-iter"], TINY, workers=1)
    alone_avg = run_sweep(str(p), str(tmp_path / "alone_avg"), ["average"], TINY, workers=1)
    assert seeded["counts"] == {"done": 3, "failed": 0}
    rows = {r["method"]: r for r in seeded["rows"]}
    assert _det([rows["full-1-iter"]]) == _det(alone["rows"]) and _det([rows["average"]]) == _det(alone_avg["rows"])

    case = tmp_path / "seeded" / "c0"
    donor = RunStore.open_existing(case / "full" / "run.zarr", mode="r")
    one = RunStore.open_existing(case / "full-1-iter" / "run.zarr", mode="r")
    avg = RunStore.open_existing(case / "average" / "run.zarr", mode="r")
    for g in ("views", "select", "iter/0/color", "iter/0/flow", "iter/0/warp", "iter/0/labels"):
        assert one.attrs(g)["marker"] == donor.attrs(g)["marker"]
        assert one.attrs(g).get("seconds") == donor.attrs(g).get("seconds"), g   # copied, not computed again
    assert avg.attrs("views").get("seconds") == donor.attrs("views").get("seconds")
    timed = json.loads((case / "full-1-iter" / "metrics.json").read_text())["timings_s"]
    assert "iter/0/warp" in timed and not any(k.startswith(("iter/1/", "iter/2/")) for k in timed), timed
    assert "iter/0/flow" not in json.loads((case / "average" / "metrics.json").read_text())["timings_s"]
    assert not list(case.glob("*/.*.seeding"))
