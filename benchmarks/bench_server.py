"""The kept Prefect server (`consistentex server start`): time outside the stages of a small
`consistentex texture ... --method average` run, with a temporary server per run (today's
default) and with a kept loopback server.

    python benchmarks/bench_server.py [--reps N] [--size PX]

Every run is its own `consistentex texture` process into a fresh --out (spot, synthetic views,
`--method average`, rig PX x PX, 2 held-out views, 256^2 atlas). "stages" is the sum of the
run's recorded stage times (metrics.json `timings_s`); "outside" = process wall - stages: Python
and library imports, the checks before Prefect, Prefect's start-up (the temporary server, or a
client of the kept one), task bookkeeping and the report. The modes alternate (temporary, kept,
temporary, ...) after one warm-up run of each, so that both see the same machine load; the
import floor (`python -c "import consistentex.flows.texture"`) is measured between them too.
Everything Prefect writes lives under a temporary XDG_CACHE_HOME (another user's kept server is
never touched). Writes benchmarks/results/server.json.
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

MESHES = Path(os.environ.get("CONSISTENTEX_MESHES", Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes"))


def _env(cache: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_") and k != "CONSISTENTEX_SERVER_STATE"}
    env.update(XDG_CACHE_HOME=str(cache), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    return env


def texture_run(env: dict, out: Path, size: int) -> dict:
    spot = MESHES / "spot"
    cmd = ["consistentex", "texture", str(spot / "spot_triangulated.obj"), "--synthetic", "--texture",
           str(spot / "spot_texture.png"), "--method", "average", "--out", str(out), "--quiet",
           "--set", f"rig.width={size}", "--set", f"rig.height={size}", "--set", "eval.held_out_views=2",
           "--set", "bake.size=256"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if r.returncode != 0:  # e.g. the temporary server did not start in its 120 s on a loaded machine
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        return {"wall_s": round(wall, 3), "failed": True, "error": lines[-1] if lines else f"exit {r.returncode}"}
    timings = json.loads((out / "metrics.json").read_text())["timings_s"]
    stages = float(sum(timings.values()))
    return {"wall_s": round(wall, 3), "stages_s": round(stages, 3), "outside_s": round(wall - stages, 3),
            "timings_s": timings}


def import_floor(env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import consistentex.flows.texture"], check=True, env=env)
    return round(time.perf_counter() - t0, 3)


def summary(rows: list[dict]) -> dict:
    out = {"failed_runs": sum(1 for r in rows if r.get("failed"))}
    rows = [r for r in rows if not r.get("failed")]
    if not rows:
        return out
    for key in ("wall_s", "stages_s", "outside_s"):
        vals = [r[key] for r in rows]
        out[key] = {"median": round(statistics.median(vals), 3), "min": round(min(vals), 3), "max": round(max(vals), 3)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3, help="measured runs per mode (after one warm-up each)")
    ap.add_argument("--size", type=int, default=64, help="rig width and height, pixels")
    args = ap.parse_args()
    if not (MESHES / "spot" / "spot_triangulated.obj").is_file():
        raise SystemExit(f"spot not found under {MESHES} (set CONSISTENTEX_MESHES)")
    tmp = Path(tempfile.mkdtemp(prefix="bench-server-"))
    cache = tmp / "cache"
    (cache / "consistentex").mkdir(parents=True)
    # start from the migrated template database when this machine has one (both modes use it)
    real = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "consistentex"
    for t in real.glob("prefect-*-empty.db"):
        shutil.copy(t, cache / "consistentex" / t.name)
    env = _env(cache)
    runs: dict[str, list] = {"temporary": [], "kept": []}
    floors = []
    server = {}
    warm = {}
    try:
        print("warm-up (temporary server) ...", flush=True)
        warm = {"temporary": texture_run(env, tmp / "warm-temporary", args.size)}
        t0 = time.perf_counter()
        subprocess.run(["consistentex", "server", "start"], check=True, env=env, capture_output=True, text=True)
        server["start_s"] = round(time.perf_counter() - t0, 3)
        print(f"kept server up in {server['start_s']:.1f} s; warm-up (kept) ...", flush=True)
        warm["kept"] = texture_run(env, tmp / "warm-kept", args.size)
        subprocess.run(["consistentex", "server", "stop"], check=True, env=env, capture_output=True)
        for rep in range(args.reps):
            for mode in ("temporary", "kept"):
                if mode == "kept":
                    subprocess.run(["consistentex", "server", "start"], check=True, env=env, capture_output=True)
                row = texture_run(env, tmp / f"{mode}-{rep}", args.size)
                if mode == "kept":
                    st = subprocess.run(["consistentex", "server", "status"], env=env, capture_output=True, text=True)
                    row["server_used"] = st.returncode == 0
                    subprocess.run(["consistentex", "server", "stop"], check=True, env=env, capture_output=True)
                runs[mode].append(row)
                if row.get("failed"):
                    print(f"  {mode:<9s} rep {rep}: FAILED after {row['wall_s']:6.1f} s: {row['error']}", flush=True)
                else:
                    print(f"  {mode:<9s} rep {rep}: wall {row['wall_s']:6.1f} s  stages {row['stages_s']:6.1f} s  "
                          f"outside {row['outside_s']:6.1f} s", flush=True)
            floors.append(import_floor(env))
    finally:
        subprocess.run(["consistentex", "server", "stop"], env=env, capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    load = os.getloadavg()
    res = {
        "case": f"spot, synthetic, --method average, rig {args.size}x{args.size}, 2 held-out views, 256^2 atlas",
        "reps": args.reps,
        "load_average_at_end": [round(x, 2) for x in load],
        "kept_server": server,
        "warm_up": warm,
        "import_floor_s": {"median": round(statistics.median(floors), 3), "all": floors,
                           "what": "python -c 'import consistentex.flows.texture' (imports only)"},
        "temporary": {"summary": summary(runs["temporary"]), "runs": runs["temporary"]},
        "kept": {"summary": summary(runs["kept"]), "runs": runs["kept"]},
    }
    res["target"] = "kept: at most 3 s outside the stages (issue 9)"
    t = res["temporary"]["summary"].get("outside_s", {}).get("median")
    k = res["kept"]["summary"].get("outside_s", {}).get("median")
    if t is not None and k is not None:
        res["outside_saved_s"] = round(t - k, 3)
    if k is not None:
        res["kept_outside_minus_import_floor_s"] = round(k - res["import_floor_s"]["median"], 3)
    write_results("server", res)
    print(f"outside the stages, median: temporary {t} s, kept {k} s (imports alone {res['import_floor_s']['median']:.1f} s)")


if __name__ == "__main__":
    main()
