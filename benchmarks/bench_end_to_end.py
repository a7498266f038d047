"""End-to-end benchmark: the demo, `texture --method mvs` on the mug and spot, and the paper's
method (`full`) on spot, at 24 views 512x512, through the texture_mesh flow (what the CLI runs).
Stage times (Stages II-IV summed as `stages_ii_iv_seconds`) and peak memory. `spot_full_single`
is `full` with the paper's single cover (`selection.redundancy=1`: about 9 of the 24 views
selected, the setting of issue 12's 40 s target); `spot_full` uses the default triple cover;
`spot_full_neighbours4` aligns each view with its 4 largest overlaps instead of 8
(`align.max_neighbours`, a speed knob).

    python benchmarks/bench_end_to_end.py [--quick] [--only CASE ...]

Per case also the stages' CPU seconds (metrics.json `cpu_s`, as `stage_cpu_seconds`; Stages
II-IV summed as `stages_ii_iv_cpu_seconds`): a loaded machine inflates the wall seconds, not these.

Each case runs in its own process (`python -m consistentex.flows.cli texture ...`: this
checkout's code, as the `consistentex` command runs it), so peak RSS is per run; the
spot case is the setting of MVS-Texturing's `texrecon` figures (24 perturbed 512x512 views:
a quarter with changed content, smooth gain fields, drift of a few pixels; texrecon reached
19.5 dB / 0.85 SSIM on held-out views there, and 30.7 dB from clean views).
Writes benchmarks/results/end_to_end.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, write_results  # noqa: E402

MESHES = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes"
RIG24 = ["--set", "rig.top=false", "--set", "rig.bottom=false"]
CLEAN = ["--set", "perturb.content_severity=0", "--set", "perturb.illumination_severity=0", "--set", "perturb.drift_px=0"]


def in_stages_ii_iv(stage: str) -> bool:
    """Selection, the alternation's groups (colour, flows, warps, labels, focus) and the labels."""
    return stage in ("select", "labels") or stage.startswith("iter/")


def run(args: list[str], out: Path) -> dict:
    env = dict(os.environ, PREFECT_SERVER_ANALYTICS_ENABLED="false", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    cmd = ["/usr/bin/time", "-f", "%M", sys.executable, "-m", "consistentex.flows.cli", *args, "--out", str(out),
           "--quiet"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{r.stderr[-2000:]}")
    peak_kb = int(r.stderr.strip().splitlines()[-1])
    m = json.loads((out / "metrics.json").read_text())
    row = {"wall_seconds": round(wall, 2), "peak_rss_mb": round(peak_kb / 1024, 1), "stage_seconds": m["timings_s"],
           "outside_stages_seconds": round(wall - sum(m["timings_s"].values()), 2),  # imports, Prefect server, mesh load, report
           "psnr": m.get("psnr"), "ssim": m.get("ssim"), "seam_error": m.get("seam_error", {}).get("seam"),
           "coverage": m["coverage"],
           "stages_ii_iv_seconds": round(sum(v for k, v in m["timings_s"].items() if in_stages_ii_iv(k)), 2)}
    if isinstance(m.get("cpu_s"), dict):
        row["stage_cpu_seconds"] = m["cpu_s"]
        row["stages_ii_iv_cpu_seconds"] = round(sum(v for k, v in m["cpu_s"].items() if in_stages_ii_iv(k)), 2)
    print(f"  {out.name:<14s} wall {wall:6.1f} s  peak {row['peak_rss_mb']:7.0f} MB  "
          f"PSNR {row['psnr'] or float('nan'):6.2f}  SSIM {row['ssim'] or float('nan'):.3f}")
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="256 px views instead of 512")
    ap.add_argument("--only", nargs="+", default=None, help="run these cases only (the others keep their figures)")
    args = ap.parse_args()
    size = ["--set", "rig.width=256", "--set", "rig.height=256"] if args.quick else []
    spot = [str(MESHES / "spot" / "spot_triangulated.obj"), "--synthetic", "--texture", str(MESHES / "spot" / "spot_texture.png")]
    cases = {
        "demo": ["demo"],
        "mug_mvs": ["texture", str(MESHES / "mug" / "mug.obj"), "--synthetic", "--method", "mvs", *RIG24, *size],
        "spot_mvs": ["texture", *spot, "--method", "mvs", *RIG24, *size],
        "spot_mvs_clean": ["texture", *spot, "--method", "mvs", *RIG24, *CLEAN, *size],
        "spot_full": ["texture", *spot, "--method", "full", *RIG24, *size],
        "spot_full_single": ["texture", *spot, "--method", "full", *RIG24, "--set", "selection.redundancy=1", *size],
        "spot_full_neighbours4": ["texture", *spot, "--method", "full", *RIG24, "--set", "align.max_neighbours=4", *size],
        "spot_full_clean": ["texture", *spot, "--method", "full", *RIG24, *CLEAN, *size],
    }
    unknown = sorted(set(args.only or ()) - set(cases))
    if unknown:
        ap.error(f"unknown case(s) {unknown}; the cases are {sorted(cases)}")
    results = {}
    if args.only:
        old = RESULTS / "end_to_end.json"
        results = dict(json.loads(old.read_text()).get("cases", {})) if old.exists() else {}
        cases = {k: v for k, v in cases.items() if k in args.only}
    with tempfile.TemporaryDirectory() as tmp:
        for name, a in cases.items():
            a = a if name != "demo" else ["demo"]
            results[name] = run(a, Path(tmp) / name)
    write_results("end_to_end", {"quick": args.quick, "cases": results,
                                 "reference_texrecon_spot": {"perturbed_psnr": 19.5, "perturbed_ssim": 0.85, "clean_psnr": 30.7}})


if __name__ == "__main__":
    main()
