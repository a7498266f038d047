"""`mvs` against MVS-Texturing's own `texrecon` on the same views (issue: the baselines must be as
strong as their originals).

Runs on the cases that ``bench_foreign.py --work DIR`` leaves (each ``DIR/<case>/views/
transforms.json`` holds views that our synthetic generator did not make): the views go to
``texrecon -d area -o gauss_damping`` (the setting the issue quotes) as a folder of images with
MVE ``.cam`` files beside them and the mesh as PLY, both in the mesh's unit frame; its OBJ is scored
on the same held-out cameras as our runs (``bench_foreign.score``). Our own figures come from the
same ``DIR`` (``mvs``, ``average``, ``full`` runs that ``bench_foreign.py`` made there).

texrecon is not packaged for Debian or PyPI and is not part of this repository: build upstream
MVS-Texturing yourself and pass ``--texrecon PATH`` (default ``/opt/texrecon/bin/texrecon``).

    python benchmarks/bench_foreign.py --clean --levels 0 2 --work /tmp/fg
    python benchmarks/bench_texrecon.py /tmp/fg

Writes ``benchmarks/results/texrecon.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402
from bench_foreign import _setup, score  # noqa: E402

TEXRECON = "/opt/texrecon/bin/texrecon"
PRINCIPAL_SHIFT = 1.0  # pixels added to our cx, cy (see write_mve_folder)


def write_mve_folder(folder: Path, cameras, images: np.ndarray) -> None:
    """Images and MVE ``.cam`` files side by side (texrecon's "directory" scene).

    ``.cam`` line 1: ``tx ty tz r00 r01 r02 r10 r11 r12 r20 r21 r22``, world-to-camera (x_cam = R x
    + t), the camera looking down +z with image y down (OpenCV's convention, which ours is);
    line 2: ``f d0 d1 paspect ppx ppy`` with f the focal length over the larger image side and the
    principal point in units of the image's width and height (MVE's ``CameraInfo``).

    The principal point: MVE projects to ``K x / z - 0.5`` (``TextureView::get_pixel_coords``), so
    ``(cx + 0.5) / w`` would be our pixel grid, but texrecon's atlas then lands half a texel off:
    on clean views (spot, 192 px, held-out PSNR) ``(cx + 0.5) / w`` gave 25.17 dB, ``(cx + 0.75) / w`` 28.93,
    ``(cx + 1) / w`` 30.94 (33.44 without its seam leveling), ``(cx + 1.25) / w`` 28.33. We give it the one
    where it does best, ``(cx + 1) / w`` (``PRINCIPAL_SHIFT``).
    """
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    for k, cam in enumerate(cameras):
        name = f"view_{k:03d}"
        Image.fromarray(images[k]).save(folder / f"{name}.png")
        w, h = cam.width, cam.height
        f = cam.K[0, 0] / max(w, h)
        aspect = cam.K[1, 1] / cam.K[0, 0]
        ppx, ppy = (cam.K[0, 2] + PRINCIPAL_SHIFT) / w, (cam.K[1, 2] + PRINCIPAL_SHIFT) / h
        line1 = " ".join(f"{v:.12g}" for v in [*cam.t, *cam.R.reshape(-1)])
        line2 = " ".join(f"{v:.12g}" for v in (f, 0.0, 0.0, aspect, ppx, ppy))
        (folder / f"{name}.cam").write_text(line1 + "\n" + line2 + "\n")


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    with open(path, "w") as fh:
        fh.write(f"ply\nformat ascii 1.0\nelement vertex {len(vertices)}\nproperty float x\nproperty float y\n"
                 f"property float z\nelement face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
        np.savetxt(fh, vertices, fmt="%.9g")
        np.savetxt(fh, np.hstack([np.full((len(faces), 1), 3), faces]), fmt="%d")


def main() -> None:
    from consistentex.views_io import load_transforms

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", type=Path, help="a bench_foreign.py --work folder")
    ap.add_argument("--mesh", default="spot", help="the mesh bench_foreign.py ran on")
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--held-out", type=int, default=6)
    ap.add_argument("--texrecon", default=TEXRECON)
    ap.add_argument("--args", default="-d area -o gauss_damping --num_threads=1",
                    help="texrecon's options (one thread: its multi-threaded runs differ run to run)")
    ap.add_argument("--name", default="texrecon")
    a = ap.parse_args()
    if not Path(a.texrecon).is_file():
        raise SystemExit(f"texrecon not found at {a.texrecon}: pass --texrecon PATH to a build of MVS-Texturing")
    cfg, mesh, _, cams, gt, _, _, _ = _setup(a.mesh, a.size, a.seed)
    rows = []
    for case in sorted(p for p in a.work.iterdir() if (p / "views" / "transforms.json").is_file()):
        views = load_transforms(case / "views" / "transforms.json", mesh)
        tex = case / "texrecon"
        shutil.rmtree(tex, ignore_errors=True)
        write_mve_folder(tex / "scene", views.cameras, views.images)
        write_ply(tex / "mesh.ply", mesh.unit_vertices, mesh.faces)
        cmd = [a.texrecon, *a.args.split(), str(tex / "scene"), str(tex / "mesh.ply"), str(tex / "out" / "textured")]
        # should texrecon die (a build of it once did, at random), up to three tries, the count recorded
        for attempt in range(1, 4):
            shutil.rmtree(tex / "out", ignore_errors=True)  # a crash leaves its tmp/ there, which texrecon refuses
            (tex / "out").mkdir()
            t0 = time.perf_counter()
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode == 0:
                break
        row = {"case": case.name, "method": f"texrecon {a.args}", "wall_s": round(time.perf_counter() - t0, 1),
               "tries": attempt}
        if r.returncode != 0:
            row["error"] = (r.stderr.strip().splitlines() or r.stdout.strip().splitlines() or ["?"])[-1]
        else:
            # texrecon's OBJ is in the unit frame we gave it: identity, not load_mesh's normalization
            row.update(score(tex / "out" / "textured.obj", np.eye(4), gt, cfg, a.held_out, cams))
        rows.append(row)
        print(f"  {case.name:20s} texrecon " + (f"PSNR {row['psnr']:6.2f}  SSIM {row['ssim']:.3f}  wall {row['wall_s']:5.1f} s"
                                               if "psnr" in row else f"error: {row['error']}"), flush=True)
        write_results(a.name, {"size": a.size, "rows": rows, "complete": False})
    write_results(a.name, {"size": a.size, "rows": rows, "complete": True})


if __name__ == "__main__":
    main()
