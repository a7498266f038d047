"""Foundation benchmark: load, rig, render and correspondences of the mug at 24 views 512x512.

    python benchmarks/bench_foundation.py [--mesh PATH] [--size 512]

Writes benchmarks/results/foundation.json.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import timed, write_results  # noqa: E402

from consistentex.correspond import correspondence, face_visibility, overlap_fractions, vertex_observations  # noqa: E402
from consistentex.mesh import load_mesh  # noqa: E402
from consistentex.render import render_gbuffers  # noqa: E402
from consistentex.rig import RigConfig, default_rig  # noqa: E402

DEFAULT_MESH = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes" / "mug" / "mug.obj"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default=str(DEFAULT_MESH))
    ap.add_argument("--size", type=int, default=512)
    args = ap.parse_args()
    r: dict = {}
    print(f"foundation benchmark on {args.mesh}, 24 views {args.size}x{args.size}")
    with timed(r, "load"):
        mesh = load_mesh(args.mesh)
    with timed(r, "rig"):
        cams = default_rig(RigConfig(width=args.size, height=args.size, top=False, bottom=False))
    render_gbuffers(mesh, cams[:1])  # GL context creation, measured apart
    with timed(r, "render_gbuffers"):
        gb = render_gbuffers(mesh, cams)
    with timed(r, "overlap_fractions"):
        frac = overlap_fractions(mesh, gb, cams)
    pairs = [(i, j) for i in range(len(cams)) for j in range(len(cams)) if i != j and frac[i, j] > 0.05]
    with timed(r, f"correspondences_{len(pairs)}_pairs"):
        for i, j in pairs:
            correspondence(mesh, gb, cams, i, j)
    with timed(r, "face_visibility"):
        face_visibility(mesh, gb, cams)
    with timed(r, "vertex_observations"):
        vertex_observations(mesh, gb, cams, gb.albedo)
    total = sum(v["seconds"] for v in r.values())
    print(f"  total {total:.2f} s")
    write_results("foundation", {"mesh": args.mesh, "faces": mesh.n_faces, "views": len(cams), "size": args.size,
                                 "pairs": len(pairs), "stages": r, "total_seconds": round(total, 3)})


if __name__ == "__main__":
    main()
