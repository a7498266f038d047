"""Each inconsistency on its own, at several severities: `full` against the baselines.

The defaults of ``perturb.*`` are one point each; a user's views may be milder or much worse.
This runs every case through the CLI (as ``bench_ablation.py`` does, with its ``run_case``) with
one inconsistency kept and its severity set, the other two off, and writes
``benchmarks/results/severity.json`` and a table.

    python benchmarks/bench_severity.py                          # spot, seed 0, 192 px
    python benchmarks/bench_severity.py --meshes spot pepper --methods full average mvs

Set ``PREFECT_API_URL`` to a kept server (``consistentex server start``) to skip Prefect's start-up
per case.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402
from bench_ablation import MESH_ARGS, METHODS, run_case  # noqa: E402

#: (kind, --set override of its severity): milder than, at and beyond the default.
LEVELS = {
    "drift": ["perturb.drift_px=1.5", "perturb.drift_px=3.0", "perturb.drift_px=6.0"],
    "illum": ["perturb.illumination_severity=0.12", "perturb.illumination_severity=0.25",
              "perturb.illumination_severity=0.5"],
    "content": ["perturb.content_fraction=0.12", "perturb.content_fraction=0.25", "perturb.content_fraction=0.5"],
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=["spot"], choices=sorted(MESH_ARGS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--kinds", nargs="+", default=list(LEVELS), choices=list(LEVELS))
    ap.add_argument("--levels", nargs="+", type=int, default=[0, 1, 2], choices=[0, 1, 2],
                    help="which severities of each kind: 0 milder, 1 the default, 2 harsher")
    ap.add_argument("--methods", nargs="+", default=["full", "average", "mvs"], choices=list(METHODS))
    ap.add_argument("--work", default=None, help="folder for the run folders (default: a temporary one)")
    ap.add_argument("--name", default="severity")
    a = ap.parse_args()
    work = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="cx-severity-"))
    rows = []
    for mesh in a.meshes:
        for seed in a.seeds:
            for kind in a.kinds:
                for level in [LEVELS[kind][k] for k in a.levels]:
                    sub = work / "".join(c if c.isalnum() else "_" for c in level)
                    sub.mkdir(parents=True, exist_ok=True)
                    for method in a.methods:
                        row = run_case(sub, mesh, method, seed, a.size, kind, [level])
                        row["level"] = level
                        rows.append(row)
                        print(f"  {mesh:6s} seed {seed} {level:38s} {method:12s} "
                              + (f"PSNR {row['psnr']:6.2f}  SSIM {row['ssim']:.3f}  wall {row['wall_s']:6.1f} s"
                                 if "psnr" in row else f"error: {row['error']}"), flush=True)
                        write_results(a.name, {"size": a.size, "rows": rows, "complete": False})
    wins = {}
    for level in {r["level"] for r in rows}:
        for mesh in a.meshes:
            for seed in a.seeds:
                got = {r["method"]: r["psnr"] for r in rows
                       if r["level"] == level and r["mesh"] == mesh and r["seed"] == seed and "psnr" in r}
                if "full" in got and len(got) > 1:
                    best_other = max(v for k, v in got.items() if k != "full")
                    wins[f"{mesh}/{seed}/{level}"] = round(got["full"] - best_other, 2)
    print("full minus the best other method, dB:", json.dumps(wins, sort_keys=True))
    write_results(a.name, {"size": a.size, "rows": rows, "full_margin_db": wins, "complete": True})


if __name__ == "__main__":
    main()
