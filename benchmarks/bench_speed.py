"""Speed and memory of `full`, old code against new in one session (issue #27).

This machine's speed drifts by a third within an hour, so a speed-up is measured against the
code it replaces in the same session: ``--ref`` is checked out into a temporary ``git worktree``
(as in ``bench_same_output.py``) and each case runs alternately in the ref tree and in this
tree, ``--repeat`` times, each run in its own process through the CLI (``/usr/bin/time`` for the
largest process's peak RSS, the pair tasks' Dask workers included, and for the CPU seconds of
the run with every process it waited for: the cost a busy machine's wall time hides). Per run: wall seconds,
the stages' seconds from ``metrics.json`` (Stages II-IV summed as ``stages_ii_iv_seconds``:
selection, colour, flows, warps, labels, focus), the stages' CPU seconds where the side writes
them (``cpu_s``), peak RSS, held-out PSNR. A 64-px run on each side first fills its numba cache
(a fresh worktree would otherwise compile every kernel in its first timed run).

Cases (24 views, no top or bottom camera, all perturbations, seed 0; ``--cases``):

- ``spot512``: spot at 512 x 512, `full` at the defaults (the target: Stages II-IV at most 45 s,
  at most 2 GB, PSNR within 0.1 dB of the old code's);
- ``spot1024``: the same at 1024 x 1024 (the target: peak RSS at most 8 GB), new code only
  unless ``--ref-1024``.

    python benchmarks/bench_speed.py --ref a534d3d [--cases spot512 spot1024] [--repeat 1]

Writes ``benchmarks/results/speed.json`` (``--name``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402
from bench_same_output import REPO, add_worktree, check_import, git, side_env  # noqa: E402

MESHES = REPO.parent / "shared" / "data" / "meshes"
SIZES = {"spot512": 512, "spot1024": 1024, "warm": 64}


def command(case: str, out: Path) -> list[str]:
    size = SIZES[case]
    spot = MESHES / "spot"
    return ["/usr/bin/time", "-f", "%M %U %S", sys.executable, "-m", "consistentex.flows.cli", "texture",
            str(spot / "spot_triangulated.obj"), "--synthetic", "--texture", str(spot / "spot_texture.png"),
            "--method", "full", "--set", "rig.top=false", "--set", "rig.bottom=false",
            "--set", f"rig.width={size}", "--set", f"rig.height={size}", "--out", str(out), "--quiet"]


def in_stages_ii_iv(stage: str) -> bool:
    return stage == "select" or stage.startswith("iter/")


def run_side(tree: Path, case: str, out: Path) -> dict:
    env = side_env(tree)
    env["NUMBA_NUM_THREADS"] = os.environ.get("NUMBA_NUM_THREADS", "2")  # what a user's run has
    t0 = time.perf_counter()
    r = subprocess.run(command(case, out), cwd=tree, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        return {"error": (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-2:], "wall_seconds": round(wall, 1)}
    peak_kb, user, system = r.stderr.strip().splitlines()[-1].split()
    peak_kb = int(peak_kb)
    m = json.loads((out / "metrics.json").read_text())
    st = m["timings_s"]
    row = {"wall_seconds": round(wall, 1), "cpu_seconds": round(float(user) + float(system), 1),
           "peak_rss_mb": round(peak_kb / 1024), "stage_seconds": st,
           "stages_ii_iv_seconds": round(sum(v for k, v in st.items() if in_stages_ii_iv(k)), 1),
           "outside_stages_seconds": round(wall - sum(st.values()), 1),
           "psnr": round(m["psnr"], 3), "ssim": round(m["ssim"], 4), "selected": len(m.get("selected_views", [])),
           "stage_peak_rss_mb": m.get("peak_rss_mb")}
    cpu = m.get("cpu_s")
    if isinstance(cpu, dict):
        row["cpu_s"] = cpu
        row["stages_ii_iv_cpu_seconds"] = round(sum(v for k, v in cpu.items() if in_stages_ii_iv(k)), 1)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", required=True, help="the revision to compare with (e.g. the commit before the change)")
    ap.add_argument("--cases", nargs="+", default=["spot512"], choices=["spot512", "spot1024"])
    ap.add_argument("--repeat", type=int, default=1, help="runs per side and case, alternating (default 1)")
    ap.add_argument("--ref-1024", action="store_true", help="also run spot1024 with the ref code")
    ap.add_argument("--name", default="speed", help="results file name (benchmarks/results/NAME.json)")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_speed_"))
    ref_tree, ref_sha = add_worktree(a.ref, work)
    try:
        check_import(ref_tree)
        check_import(REPO)
        for tree in (ref_tree, REPO):  # compile and cache each side's numba kernels (not timed)
            run_side(tree, "warm", work / "warm")
            shutil.rmtree(work / "warm", ignore_errors=True)
        cases: dict = {}
        for case in a.cases:
            sides = [("new", REPO)] + ([("ref", ref_tree)] if case != "spot1024" or a.ref_1024 else [])
            runs: dict = {k: [] for k, _ in sides}
            for rep in range(a.repeat):
                for name, tree in (sides if rep % 2 == 0 else sides[::-1]):
                    out = work / f"{case}-{name}-{rep}"
                    row = run_side(tree, case, out)
                    shutil.rmtree(out, ignore_errors=True)
                    runs[name].append(row)
                    print(f"  {case:<9s} {name:<4s} wall {row.get('wall_seconds')} s  CPU {row.get('cpu_seconds')} s  II-IV {row.get('stages_ii_iv_seconds')} s"
                          f"  peak {row.get('peak_rss_mb')} MB  PSNR {row.get('psnr')}  {row.get('error', '')}", flush=True)
            cases[case] = runs
        write_results(a.name, {"ref": ref_sha, "head": git("rev-parse", "HEAD"),
                               "dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
                               "repeat": a.repeat, "cases": cases,
                               "load_average_end": list(os.getloadavg())})
    finally:
        git("worktree", "remove", "--force", str(ref_tree))
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
