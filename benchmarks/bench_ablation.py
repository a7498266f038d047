"""The paper's ablation table on synthetic cases with ground truth: 'full' against its ablations
(no selection, no alignment, no alternation), the baselines, and 'full' on clean views.

Every case runs through the CLI (``consistentex texture ... --synthetic``), exactly as a user
runs it, into ``--work`` (default a temporary folder); held-out PSNR/SSIM, seam error, stage
seconds and peak RSS come from each run's ``metrics.json``. Writes
``benchmarks/results/ablation.json`` and prints the table.

    python benchmarks/bench_ablation.py                       # spot and duck, seed 0, 128 px
    python benchmarks/bench_ablation.py --meshes spot --seeds 0 1 --size 192
    python benchmarks/bench_ablation.py --perturb drift       # one inconsistency type only

Set ``PREFECT_API_URL`` to a kept server (``consistentex server start``) to skip Prefect's start-up
per case.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MESHES = REPO.parent / "shared" / "data" / "meshes"
MESH_ARGS = {
    "spot": ["spot/spot_triangulated.obj", "--texture", "spot/spot_texture.png"],
    "duck": ["duck/Duck.glb"],
    "mug": ["mug/mug.obj"],
    "pepper": ["bell_pepper/yellow_bell_pepper_no_stem_low.gltf"],
    "fuze": ["fuze/fuze.obj", "--up", "z"],
}
OFF = {"content": "perturb.content_severity=0", "illum": "perturb.illumination_severity=0", "drift": "perturb.drift_px=0"}
METHODS = {
    "full": ["--method", "full"],
    "full --no-select": ["--method", "full", "--no-select"],
    "full --no-align": ["--method", "full", "--no-align"],
    "full --iterations 1": ["--method", "full", "--iterations", "1"],
    "average": ["--method", "average"],
    "mvs": ["--method", "mvs"],
    "full (clean views)": ["--method", "full", "CLEAN"],
    # not ablations: choices the pipeline made against the paper's literal loop, bake, single
    # cover, and all-pairs alignment
    "full --set alternation.reflow=true": ["--method", "full", "--set", "alternation.reflow=true"],
    "full --set bake.seam_leveling=true": ["--method", "full", "--set", "bake.seam_leveling=true"],
    "full --set selection.redundancy=1": ["--method", "full", "--set", "selection.redundancy=1"],
    "full --set align.max_neighbours=null": ["--method", "full", "--set", "align.max_neighbours=null"],
}
DEFAULT_METHODS = [m for m in METHODS if "--set" not in m]


def perturb_sets(kind: str) -> list[str]:
    """--set overrides that keep only ``kind`` of the three inconsistencies ('all': keep all)."""
    if kind == "all":
        return []
    return [v for k, v in OFF.items() if k != kind]


def case_command(work: Path, mesh: str, method: str, seed: int, size: int, perturb: str,
                 extra: list[str]) -> tuple[list[str], Path]:
    """The CLI command of one case (``python -m consistentex.flows.cli texture ...``, absolute
    paths) and its run folder under ``work``."""
    args = list(METHODS[method])
    sets = [f"rig.width={size}", f"rig.height={size}", "bake.size=1024", "eval.held_out_views=6"] + extra
    if "CLEAN" in args:
        args.remove("CLEAN")
        sets += list(OFF.values())
    else:
        sets += perturb_sets(perturb)
    mesh_args = [str(MESHES / MESH_ARGS[mesh][0])] + [str(MESHES / a) if a.endswith((".png", ".jpg")) else a
                                                      for a in MESH_ARGS[mesh][1:]]
    tag = "".join(c if c.isalnum() or c in "-_." else "_" for c in method)
    out = work / f"{mesh}-{seed}-{perturb}-{tag}"
    cmd = [sys.executable, "-m", "consistentex.flows.cli", "texture", *mesh_args, "--synthetic", "--out", str(out),
           "--seed", str(seed), "--quiet", *args] + [x for s in sets for x in ("--set", s)]
    return cmd, out


def run_case(work: Path, mesh: str, method: str, seed: int, size: int, perturb: str, extra: list[str]) -> dict:
    cmd, out = case_command(work, mesh, method, seed, size, perturb, extra)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    row = {"mesh": mesh, "seed": seed, "perturb": perturb, "method": method, "size": size,
           "wall_s": round(time.perf_counter() - t0, 1)}
    if r.returncode != 0:
        row["error"] = (r.stderr.strip().splitlines() or ["?"])[-1]
        return row
    m = json.loads((out / "metrics.json").read_text())
    t = m.get("timings_s", {})
    stages_ii_iv = sum(v for k, v in t.items() if k == "select" or k.startswith("iter/") or k == "labels")
    row.update(psnr=round(m["psnr"], 2), ssim=round(m["ssim"], 4), seam=round(m["seam_error"]["seam"], 2),
               coverage=round(m["coverage"], 4), selected=len(m["selected_views"]),
               iterations_run=m.get("iterations_run"), stages_ii_iv_s=round(stages_ii_iv, 1),
               peak_rss_mb=max(m.get("peak_rss_mb", {}).values() or [0]))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=["spot", "duck"], choices=sorted(MESH_ARGS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--perturb", default="all", choices=["all", *OFF])
    ap.add_argument("--methods", nargs="+", default=DEFAULT_METHODS, choices=list(METHODS))
    ap.add_argument("--set", action="append", default=[], help="extra config override for every case")
    ap.add_argument("--work", default=None, help="folder for the run folders (default: a temporary one)")
    ap.add_argument("--name", default="ablation")
    a = ap.parse_args()
    work = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="cx-ablation-"))
    rows = []
    for mesh in a.meshes:
        for seed in a.seeds:
            for method in a.methods:
                row = run_case(work, mesh, method, seed, a.size, a.perturb, a.set)
                rows.append(row)
                print(f"  {mesh:6s} seed {seed} {method:22s} " + (f"PSNR {row['psnr']:6.2f}  SSIM {row['ssim']:.3f}  "
                      f"seam {row['seam']:5.1f}  II-IV {row['stages_ii_iv_s']:6.1f} s  wall {row['wall_s']:6.1f} s"
                      if "psnr" in row else f"error: {row['error']}"), flush=True)
                write_results(a.name, {"size": a.size, "perturb": a.perturb, "rows": rows, "complete": False})
    means = {}
    for method in a.methods:
        vals = [r["psnr"] for r in rows if r["method"] == method and "psnr" in r]
        if vals:
            means[method] = round(sum(vals) / len(vals), 2)
    print("mean held-out PSNR:", json.dumps(means))
    write_results(a.name, {"size": a.size, "perturb": a.perturb, "rows": rows, "mean_psnr": means, "complete": True})


if __name__ == "__main__":
    main()
