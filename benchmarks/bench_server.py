"""Time outside the stages of a `consistentex texture` run (issue #27: at most 5 s with a kept
server, `consistentex server start`, at most 10 s without), with a temporary server per run and
with a kept loopback server; optionally against an older revision in the same session.

    python benchmarks/bench_server.py [--cases average64 mvs256 full128] [--reps N] [--ref REV | --ref-tree DIR]

Cases (spot, synthetic views, seed 0): ``average64`` (the first figures of this benchmark:
`--method average` at 64 x 64, 2 held-out views, 256^2 atlas), ``mvs256`` (`--method mvs` at
256 x 256), ``full128`` (`--method full` at 128 x 128, its pair flows on the local Dask cluster
of 2 workers). Every run is its own `python -m consistentex.flows.cli texture` process into a
fresh --out. "stages" is the sum of the run's stage seconds (metrics.json `timings_s`);
``outside_stages_seconds`` = process wall - stages: Python and library imports, the checks
before Prefect, Prefect's start-up (the temporary server, or a client of the kept one), the
Dask cluster's start and end, task bookkeeping and store writes, the report, the exit. The
stages' CPU seconds (`cpu_s`, where the code writes them) are kept per run.

The modes alternate (temporary, kept, ...) after one warm-up run of each (which also fills the
numba cache), so that both see the same machine load; with ``--ref`` the revision is checked out
into a temporary git worktree and each run alternates between it and this tree (``ref``,
``new``). Each run's ``process_tree_cpu_s`` (the CPU seconds of the run and its children) tells
a busy machine's wall time from the code's cost. The import floor (`python -c "import consistentex.flows.texture"`) is measured too.
Everything Prefect writes lives under a temporary XDG_CACHE_HOME (another user's kept server is
never touched). Writes benchmarks/results/server.json (``--name``): per case and side, every
run, medians, and ``outside_stages_seconds`` {temporary, kept}; the top-level ``temporary``,
``kept`` and ``outside_saved_s`` are the first case's (this tree), as before.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MESHES = Path(os.environ.get("CONSISTENTEX_MESHES", REPO.parent / "shared" / "data" / "meshes"))
#: case -> (method, rig size, extra --set overrides)
CASES = {
    "average64": ("average", 64, ["eval.held_out_views=2", "bake.size=256"]),
    "mvs256": ("mvs", 256, []),
    "full128": ("full", 128, []),
}


def _env(cache: Path, tree: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_") and k != "CONSISTENTEX_SERVER_STATE"}
    env.update(XDG_CACHE_HOME=str(cache), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(tree))
    return env


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "consistentex.flows.cli", *args]


def texture_run(env: dict, out: Path, case: str) -> dict:
    method, size, sets = CASES[case]
    spot = MESHES / "spot"
    cmd = _cli("texture", str(spot / "spot_triangulated.obj"), "--synthetic", "--texture", str(spot / "spot_texture.png"),
               "--method", method, "--out", str(out), "--quiet", "--set", f"rig.width={size}",
               "--set", f"rig.height={size}", *[a for s in sets for a in ("--set", s)])
    t0, c0 = time.perf_counter(), _children_cpu()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tempfile.gettempdir())
    wall, cpu_all = time.perf_counter() - t0, _children_cpu() - c0
    if r.returncode != 0:  # e.g. the temporary server did not start in its 120 s on a loaded machine
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        return {"wall_s": round(wall, 3), "failed": True, "error": lines[-1] if lines else f"exit {r.returncode}"}
    m = json.loads((out / "metrics.json").read_text())
    stages = float(sum(m["timings_s"].values()))
    row = {"wall_s": round(wall, 3), "stages_s": round(stages, 3), "outside_s": round(wall - stages, 3),
           "outside_stages_seconds": round(wall - stages, 3), "process_tree_cpu_s": round(cpu_all, 3),
           "timings_s": m["timings_s"]}
    if isinstance(m.get("cpu_s"), dict):
        row["cpu_s"] = m["cpu_s"]
        row["stages_cpu_s"] = round(sum(m["cpu_s"].values()), 3)
    shutil.rmtree(out, ignore_errors=True)
    return row


def _children_cpu() -> float:
    """User + system CPU seconds of this process's ended children and theirs (a run's temporary
    server, its watchdog and its Dask workers count; a kept server does not): what a loaded
    machine does not inflate as it does wall time."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def import_floor(env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import consistentex.flows.texture"], check=True, env=env)
    return round(time.perf_counter() - t0, 3)


def summary(rows: list[dict]) -> dict:
    out = {"failed_runs": sum(1 for r in rows if r.get("failed"))}
    rows = [r for r in rows if not r.get("failed")]
    if not rows:
        return out
    for key in ("wall_s", "stages_s", "outside_s", "stages_cpu_s", "process_tree_cpu_s"):
        vals = [r[key] for r in rows if key in r]
        if vals:
            out[key] = {"median": round(statistics.median(vals), 3), "min": round(min(vals), 3),
                        "max": round(max(vals), 3)}
    return out


def server(env: dict, what: str) -> float:
    t0 = time.perf_counter()
    subprocess.run(_cli("server", what), check=what == "start", env=env, capture_output=True, text=True,
                   cwd=tempfile.gettempdir())
    return round(time.perf_counter() - t0, 3)


def add_ref_tree(rev: str, parent: Path) -> tuple[Path, str]:
    from bench_same_output import add_worktree, check_import

    tree, sha = add_worktree(rev, parent)
    check_import(tree)
    return tree, sha


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["average64", "mvs256", "full128"], choices=list(CASES))
    ap.add_argument("--reps", type=int, default=2, help="measured runs per case, mode and side (after one warm-up each)")
    ap.add_argument("--ref", default=None, help="also run this revision (a git worktree), alternating with this tree")
    ap.add_argument("--ref-tree", default=None, help="instead of --ref: an existing checkout to run as the ref side")
    ap.add_argument("--name", default="server", help="results file name (benchmarks/results/NAME.json)")
    args = ap.parse_args()
    if not (MESHES / "spot" / "spot_triangulated.obj").is_file():
        raise SystemExit(f"spot not found under {MESHES} (set CONSISTENTEX_MESHES)")
    tmp = Path(tempfile.mkdtemp(prefix="bench-server-"))
    sides = {"new": REPO}
    ref_sha = None
    if args.ref:
        sides["ref"], ref_sha = add_ref_tree(args.ref, tmp)
    elif args.ref_tree:
        from bench_same_output import check_import, git

        sides["ref"] = Path(args.ref_tree).resolve()
        check_import(sides["ref"])
        ref_sha = git("rev-parse", "HEAD", cwd=sides["ref"])
    cache = tmp / "cache"
    (cache / "consistentex").mkdir(parents=True)
    # start from the migrated template database when this machine has one (every run uses it)
    real = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "consistentex"
    for t in real.glob("prefect-*-empty.db"):
        shutil.copy(t, cache / "consistentex" / t.name)
    envs = {side: _env(cache, tree) for side, tree in sides.items()}
    cases: dict = {c: {side: {"temporary": [], "kept": []} for side in sides} for c in args.cases}
    warm: dict = {}
    floors: dict = {side: [] for side in sides}
    kept_start = []
    k = 0
    try:
        for case in args.cases:
            for side, env in envs.items():
                print(f"{case} {side}: warm-up runs (temporary, kept) ...", flush=True)
                w = {"temporary": texture_run(env, tmp / f"w{k}", case)}
                kept_start.append(server(env, "start"))
                w["kept"] = texture_run(env, tmp / f"w{k + 1}", case)
                server(env, "stop")
                warm[f"{case}/{side}"] = w
                k += 2
            for rep in range(args.reps):
                order = list(envs.items()) if rep % 2 == 0 else list(envs.items())[::-1]
                for mode in ("temporary", "kept"):
                    for side, env in order:
                        if mode == "kept":
                            kept_start.append(server(env, "start"))
                        row = texture_run(env, tmp / f"r{k}", case)
                        k += 1
                        if mode == "kept":
                            st = subprocess.run(_cli("server", "status"), env=env, capture_output=True, text=True)
                            row["server_used"] = st.returncode == 0
                            server(env, "stop")
                        cases[case][side][mode].append(row)
                        if row.get("failed"):
                            print(f"  {case} {side:<3s} {mode:<9s} rep {rep}: FAILED after {row['wall_s']:6.1f} s: "
                                  f"{row['error']}", flush=True)
                        else:
                            print(f"  {case} {side:<3s} {mode:<9s} rep {rep}: wall {row['wall_s']:6.1f} s  stages "
                                  f"{row['stages_s']:6.1f} s  outside_stages_seconds {row['outside_s']:5.1f} s  "
                                  f"CPU {row['process_tree_cpu_s']:6.1f} s", flush=True)
                for side, env in envs.items():
                    floors[side].append(import_floor(env))
    finally:
        for env in envs.values():
            server(env, "stop")
        if args.ref:
            from bench_same_output import git

            git("worktree", "remove", "--force", str(sides["ref"]))
        shutil.rmtree(tmp, ignore_errors=True)
    out_cases: dict = {}
    for case, by_side in cases.items():
        out_cases[case] = {}
        for side, runs in by_side.items():
            s = {mode: summary(rows) for mode, rows in runs.items()}
            med = {mode: s[mode].get("outside_s", {}).get("median") for mode in runs}
            res = {"case": f"spot, synthetic, --method {CASES[case][0]}, rig {CASES[case][1]} px "
                           f"{' '.join(CASES[case][2])}".strip(),
                   "outside_stages_seconds": med,
                   "temporary": {"summary": s["temporary"], "runs": runs["temporary"]},
                   "kept": {"summary": s["kept"], "runs": runs["kept"]}}
            if med["temporary"] is not None and med["kept"] is not None:
                res["outside_saved_s"] = round(med["temporary"] - med["kept"], 3)
            out_cases[case][side] = res
    first = out_cases[args.cases[0]]["new"]
    res = {
        "reps": args.reps, "ref": ref_sha, "load_average_at_end": [round(x, 2) for x in os.getloadavg()],
        "target": "outside the stages: at most 5 s with a kept server, at most 10 s without (issue 27)",
        "outside_stages_seconds": {case: {side: v["outside_stages_seconds"] for side, v in by.items()}
                                   for case, by in out_cases.items()},
        "kept_server": {"start_s": statistics.median(kept_start) if kept_start else None},
        "import_floor_s": {side: {"median": round(statistics.median(v), 3), "all": v} for side, v in floors.items() if v},
        "warm_up": warm, "cases": out_cases,
        # the first case's figures under this benchmark's first keys
        "case": first["case"], "temporary": first["temporary"], "kept": first["kept"],
    }
    if "outside_saved_s" in first:
        res["outside_saved_s"] = first["outside_saved_s"]
    write_results(args.name, res)
    for case, by in res["outside_stages_seconds"].items():
        for side, v in by.items():
            print(f"outside_stages_seconds {case} {side}: temporary server {v['temporary']} s, kept server {v['kept']} s")


if __name__ == "__main__":
    main()
