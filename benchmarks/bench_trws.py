"""Stage IV solver benchmark: TRW-S on a 50k-face graph with 10 labels, one thread.

    NUMBA_NUM_THREADS=1 python benchmarks/bench_trws.py [--quick] [--repeats 3]

Instance (a Stage IV look-alike): a connected 50,000-face patch of the armadillo
(``../shared/data/meshes/armadillo/armadillo.obj``, breadth-first from face 0; its face adjacency
has ~75k pairs) and, as a second size, the whole armadillo (86k faces). Ten "views" are directions
on a Fibonacci sphere; a face sees view k when its normal makes a cosine > 0.1 with it (else the
label is infeasible, +inf; a face seeing none gets its best view feasible), data cost
``1 - cos`` plus a smooth random field (0.3 amplitude). Pairwise terms:

* Potts, ``0.5 * [z_f != z_g]`` (shared (K, K) matrix): TRW-S vs GCO alpha-expansion
  (``consistentex.stitch.mvs.alpha_expansion_potts``), energy and time.
* general per edge (E, K, K) float64: ``0.5 * (0.05 + |c_a(m) - c_b(m)|_1)`` for ``a != b``,
  0 on the diagonal, with ``c_k`` a smooth per-view colour field (a shared field plus a
  view-specific smooth perturbation) at the midpoint ``m`` of the two face centroids. No
  alpha-expansion (not a shared matrix); the certified gap to TRW-S's own bound instead. Also
  the same terms rounded to float32 (``per_edge_f32``: half the memory traffic; kept as float32
  inside, sums in float64).

The node order (TRW-S's chains) is the default reverse Cuthill-McKee; the file's face order
(``order="index"``) is run once on the 50k patch for comparison.

Timing: CPU seconds (``time.process_time``, robust to other processes on this shared 2-core
machine) and wall seconds of ``trws`` per call, best and median of ``--repeats`` (JIT excluded:
one warm-up call first). The JIT cost is measured in fresh subprocesses: compile with an empty
numba cache, and load from the cache. Writes benchmarks/results/trws.json.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

for _v in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import write_results  # noqa: E402

ARMADILLO = ROOT.parent / "shared" / "data" / "meshes" / "armadillo" / "armadillo.obj"
K = 10
WEIGHT = 0.5


def load_patch(n_faces: int | None):
    """(vertices, faces) of the armadillo, or of its first ``n_faces`` faces breadth-first."""
    import trimesh
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order

    from consistentex.stitch.graph import face_adjacency

    m = trimesh.load(ARMADILLO, process=False)
    V, F = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
    if n_faces is None or n_faces >= len(F):
        return V, F
    p = face_adjacency(F)
    g = coo_matrix((np.ones(len(p)), (p[:, 0], p[:, 1])), shape=(len(F), len(F))).tocsr()
    bfs = breadth_first_order(g, 0, directed=False, return_predecessors=False)
    return V, F[np.sort(bfs[:n_faces])]


def smooth_field(points, n_out, rng, n_terms=6, freq=3.0):
    """(P, n_out) smooth random functions of unit-scaled points, each in about [-1, 1]."""
    f = rng.normal(size=(n_out, n_terms, 3)) * freq
    ph = rng.uniform(0, 2 * np.pi, (n_out, n_terms))
    return np.stack([np.sin(points @ f[k].T + ph[k]).mean(1) * np.sqrt(2) for k in range(n_out)], axis=1)


def instance(V, F, seed=0):
    from consistentex.stitch.graph import face_adjacency

    rng = np.random.default_rng(seed)
    pairs = face_adjacency(F)
    tri = V[F]
    c = tri.mean(1)
    c = (c - c.mean(0)) / np.abs(c - c.mean(0)).max()
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    i = np.arange(K) + 0.5
    phi, z = np.pi * (1 + 5 ** 0.5) * i, 1 - 2 * i / K
    dirs = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)
    cos = n @ dirs.T
    D = 1.0 - cos + 0.3 * np.clip((smooth_field(c, K, rng) + 1) / 2, 0.0, 1.0)
    feas = cos > 0.1
    feas[np.arange(len(F)), np.argmax(cos, axis=1)] = True
    D[~feas] = np.inf
    # Per-view colours: shared smooth field + view-specific smooth perturbation, at edge midpoints.
    mid = (c[pairs[:, 0]] + c[pairs[:, 1]]) / 2
    base = smooth_field(mid, 3, rng)
    col = base[:, None, :] + 0.3 * np.stack([smooth_field(mid, 3, rng) for _ in range(K)], axis=1)  # (E, K, 3)
    Pe = WEIGHT * (0.05 + np.abs(col[:, :, None, :] - col[:, None, :, :]).sum(-1))
    Pe[:, np.arange(K), np.arange(K)] = 0.0
    return pairs, D, np.ascontiguousarray(Pe)


def timed_calls(fn, repeats):
    cpu, wall, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - t0)
    return out, {"cpu_s_best": round(min(cpu), 3), "cpu_s_median": round(float(np.median(cpu)), 3),
                 "wall_s_best": round(min(wall), 3), "wall_s_median": round(float(np.median(wall)), 3)}


def jit_cost() -> dict:
    """Seconds of the first call in a fresh process: empty numba cache (compile) and warm cache."""
    code = ("import time, numpy as np; import consistentex.stitch.trws as m; t=time.perf_counter(); "
            "from consistentex.stitch.trws import trws; r=np.random.default_rng(0); "
            "U=r.random((4,3)); e=np.array([[0,1],[1,2],[2,3]]); "
            "trws(U,e,1-np.eye(3)); trws(U,e,r.random((3,3))+np.eye(3)); trws(U,e,r.random((3,3,3))); "
            "print(time.perf_counter()-t)")
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, env in (("compile_s", {"NUMBA_CACHE_DIR": tmp}), ("cached_load_s", {"NUMBA_CACHE_DIR": tmp})):
            r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                               env={**os.environ, **env}, check=True)
            out[name] = round(float(r.stdout.strip().splitlines()[-1]), 2)
    out["note"] = ("first calls (Potts, shared, per-edge kernels) in a fresh process, imports excluded; "
                   "compile_s with an empty NUMBA_CACHE_DIR, cached_load_s with the cache it left")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the 50k patch only, one repeat")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    from consistentex.stitch.mvs import alpha_expansion_potts, potts_energy
    from consistentex.stitch.trws import mrf_energy, trws

    repeats = 1 if args.quick else args.repeats
    sizes = [50_000] if args.quick else [50_000, None]
    print("JIT ...")
    jit = jit_cost()
    print(f"  compile {jit['compile_s']} s, cached load {jit['cached_load_s']} s")
    rows, orders = [], []
    for size in sizes:
        V, F = load_patch(size)
        pairs, D, Pe = instance(V, F)
        E = len(pairs)
        name = f"armadillo-{len(F) // 1000}k"
        print(f"{name}: {len(F)} faces, {E} pairs, {K} labels, {np.isinf(D).mean():.0%} infeasible")
        potts = WEIGHT * (1.0 - np.eye(K))
        trws(D[:3], np.array([[0, 1]]), potts)  # JIT out of the timings
        trws(D[:3], np.array([[0, 1]]), Pe[:1])
        Pe32 = Pe.astype(np.float32)
        trws(D[:3], np.array([[0, 1]]), Pe32[:1])
        for term in ("potts", "per_edge", "per_edge_f32"):
            P = {"potts": potts, "per_edge": Pe, "per_edge_f32": Pe32}[term]
            r, t = timed_calls(lambda: trws(D, pairs, P), repeats)
            check = mrf_energy(D, pairs, P, r.labels)
            first_within = next(i + 1 for i, e in enumerate(np.minimum.accumulate(r.energies))
                                if e <= r.energy * (1 + 1e-3))
            row = {"graph": name, "faces": len(F), "pairs": E, "labels": K, "pairwise": term,
                   "trws": {**t, "iterations": r.iterations, "stop": r.stop_reason, "energy": r.energy,
                            "lower_bound": r.lower_bound,
                            "rel_gap": (r.energy - r.lower_bound) / abs(r.energy),
                            "ms_per_iteration_cpu": round(1e3 * t["cpu_s_best"] / r.iterations, 1),
                            "iterations_to_within_0.1pct": first_within,
                            "energy_check_mrf_energy": check,
                            "energies_first5": [round(e, 3) for e in r.energies[:5]],
                            "bounds_first5": [round(b, 3) for b in r.lower_bounds[:5]]}}
            rbv = np.where(np.isfinite(D).any(1), np.argmin(D, axis=1), -1)
            row["best_view_energy"] = mrf_energy(D, pairs, P, rbv)
            if term == "potts":
                alpha_expansion_potts(D[:3], np.array([[0, 1]]), WEIGHT)
                lab, ta = timed_calls(lambda: alpha_expansion_potts(D, pairs, WEIGHT), repeats)
                e_ae = potts_energy(D, pairs, lab, WEIGHT)
                row["alpha_expansion"] = {**ta, "energy": e_ae,
                                          "rel_gap_to_trws_bound": (e_ae - r.lower_bound) / abs(e_ae)}
                row["trws_energy_over_alpha_expansion"] = r.energy / e_ae
            rows.append(row)
        if size == sizes[0]:
            # The node order: the file's face order (BFS-sorted patch: face indices) vs the default RCM.
            for term in ("potts", "per_edge"):
                P = potts if term == "potts" else Pe
                r, t = timed_calls(lambda: trws(D, pairs, P, order="index"), 1)
                orders.append({"graph": name, "pairwise": term, "order": "index", **t, "iterations": r.iterations,
                               "stop": r.stop_reason, "energy": r.energy, "lower_bound": r.lower_bound})
                print(f"  order=index {term}: {r.iterations} it, {t['cpu_s_best']} s cpu, energy {r.energy:.2f}, "
                      f"bound {r.lower_bound:.2f}")
    import platform

    print()
    print(f"{'graph':<15s}{'term':<13s}{'iters':>6s}{'stop':>6s}{'cpu s':>8s}{'wall s':>8s}{'ms/it':>7s}"
          f"{'energy':>13s}{'bound':>13s}{'gap':>9s}{'AE energy':>13s}{'AE cpu s':>9s}")
    for row in rows:
        tr = row["trws"]
        ae = row.get("alpha_expansion", {})
        print(f"{row['graph']:<15s}{row['pairwise']:<13s}{tr['iterations']:>6d}{tr['stop']:>6s}"
              f"{tr['cpu_s_best']:>8.2f}{tr['wall_s_best']:>8.2f}{tr['ms_per_iteration_cpu']:>7.1f}"
              f"{tr['energy']:>13.2f}{tr['lower_bound']:>13.2f}{tr['rel_gap']:>9.1e}"
              f"{ae.get('energy', float('nan')):>13.2f}{ae.get('cpu_s_best', float('nan')):>9.2f}")
    load = os.getloadavg()
    write_results("trws", {
        "description": __doc__.split("\n\n")[1].strip(),
        "command": "NUMBA_NUM_THREADS=1 python benchmarks/bench_trws.py" + (" --quick" if args.quick else ""),
        "threads": os.environ.get("NUMBA_NUM_THREADS"),
        "load_average_at_end": [round(x, 2) for x in load],
        "note": ("shared 2-core machine with other jobs running: wall and CPU seconds are noisy (CPU "
                 "seconds less so); compare TRW-S with alpha-expansion within one run"),
        "platform": platform.processor() or platform.machine(),
        "jit": jit, "rows": rows, "node_order_index": orders})


if __name__ == "__main__":
    main()
