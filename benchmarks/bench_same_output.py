"""Same output as another revision: ``textured.png`` bit for bit, and wall seconds on both sides.

A refactoring must not change what the pipeline makes (issue #26); a speed-up must not either,
and wants old and new timed in one session on one machine. This benchmark checks out ``--ref``
into a temporary ``git worktree``, then runs each case in the ref tree and in this tree, one
process after the other (never in parallel: the machine has two cores), each through the CLI
with ``PYTHONPATH`` pointing at its own tree (the package is pip-installed editable from another
checkout, so the path decides which code runs; each side's import is checked). Per case it
compares the sha256 of the two ``textured.png`` files.

Cases:

- ``demo``: ``consistentex demo`` (the embedded procedural mesh and texture).
- ``spot192``: ``consistentex texture spot --synthetic``, method ``full``, seed 0, 192 x 192, all
  perturbations, with the settings of ``bench_ablation.py``'s runs (``bake.size=1024``,
  ``eval.held_out_views=6``): the case the README's 192-px figures come from.

    python benchmarks/bench_same_output.py --ref aaf8a48
    python benchmarks/bench_same_output.py --ref main --cases spot192 --name same_output_spot

Writes ``benchmarks/results/same_output.json`` (``--name``): ref and head revisions, per case the
sha256 on both sides, whether they are equal, wall seconds of every run on both sides (and
held-out PSNR). The first run in the fresh ref tree also compiles its numba kernels (``cache=True``
writes them into the tree), which this tree has cached: for timings use ``--repeat 2`` or more
and compare ``seconds_min``.
Exits 1 when a case differs or fails. Set ``PREFECT_API_URL`` to a kept server (``consistentex
server start``) to leave Prefect's start-up (6-12 s per process) out of the seconds.
"""

from __future__ import annotations

import argparse
import hashlib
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
from bench_ablation import case_command  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CASES = ("demo", "spot192")
#: flows/ and tasks/ sit at the top of the repository and are packaged as consistentex.flows and
#: consistentex.tasks (package-dir); a source tree on PYTHONPATH needs these links to import them
LINKS = {"consistentex/flows": "../flows", "consistentex/tasks": "../tasks"}


def git(*args: str, cwd: Path = REPO) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def add_worktree(rev: str, parent: Path) -> tuple[Path, str]:
    """``rev`` checked out (detached) under ``parent``, with the package links; its commit."""
    sha = git("rev-parse", "--verify", f"{rev}^{{commit}}")
    tree = parent / f"ref-{sha[:10]}"
    git("worktree", "add", "--detach", str(tree), sha)
    for link, target in LINKS.items():
        if not (tree / link).exists():
            (tree / link).symlink_to(target)
    return tree, sha


def side_env(tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        env.setdefault(v, "1")
    env.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    return env


def check_import(tree: Path) -> None:
    """Fail unless ``consistentex`` (and its flows) import from ``tree`` under :func:`side_env`."""
    code = "import consistentex, consistentex.flows.cli as c; print(consistentex.__file__); print(c.__file__)"
    out = subprocess.run([sys.executable, "-c", code], cwd=tree, env=side_env(tree), check=True,
                         capture_output=True, text=True).stdout.split()
    for f in out:
        if not Path(f).resolve().is_relative_to(tree.resolve()):
            raise SystemExit(f"{tree}: consistentex imports from {f}, not from the tree (PYTHONPATH not honoured)")


def command(case: str, work: Path) -> tuple[list[str], Path]:
    if case == "demo":
        out = work / "demo"
        return [sys.executable, "-m", "consistentex.flows.cli", "demo", "--out", str(out), "--quiet"], out
    if case == "spot192":
        return case_command(work, "spot", "full", 0, 192, "all", [])
    raise ValueError(case)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run_side(tree: Path, case: str, work: Path) -> dict:
    """One case in one tree, in a fresh run folder under ``work`` (a rerun in the same folder
    would skip the finished stages): wall seconds, the sha256 of its textured.png, its PSNR."""
    cmd, out = command(case, work)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=tree, env=side_env(tree), capture_output=True, text=True)
    res = {"seconds": round(time.perf_counter() - t0, 1)}
    png = out / "textured.png"
    if r.returncode != 0 or not png.is_file():
        res["error"] = (r.stderr.strip().splitlines() or [f"exit {r.returncode}, no {png.name}"])[-1]
        return res
    res["sha256"] = sha256(png)
    metrics = out / "metrics.json"
    if metrics.is_file():
        psnr = json.loads(metrics.read_text()).get("psnr")
        res["psnr"] = None if psnr is None else round(psnr, 4)
    return res


def summarize(runs: list[dict]) -> dict:
    """A side's runs of one case: its sha256 (None unless every run made the same file), the
    seconds of each run and their minimum, the PSNR, the first error."""
    shas = {r.get("sha256") for r in runs}
    out = {"sha256": shas.pop() if len(shas) == 1 else None, "seconds": [r["seconds"] for r in runs],
           "seconds_min": min(r["seconds"] for r in runs), "psnr": runs[0].get("psnr")}
    if len(runs) > 1:
        out["same_in_every_run"] = out["sha256"] is not None
    errors = [r["error"] for r in runs if "error" in r]
    if errors:
        out["error"] = errors[0]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", required=True, help="revision to compare with (commit, branch, tag)")
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--work", default=None, help="folder for the ref tree and the run folders (default: temporary)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs per case and side, alternating sides (for timings: the first run in a fresh ref "
                         "tree also compiles its numba kernels into that tree's cache)")
    ap.add_argument("--keep", action="store_true", help="keep the ref worktree and the run folders")
    ap.add_argument("--name", default="same_output")
    a = ap.parse_args()
    work = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="cx-same-"))
    work.mkdir(parents=True, exist_ok=True)
    head_sha = git("rev-parse", "HEAD")
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    ref_tree, ref_sha = add_worktree(a.ref, work)
    try:
        sides = {"ref": ref_tree, "head": REPO}
        for tree in sides.values():
            check_import(tree)
        cases = {}
        for case in a.cases:
            runs = {side: [] for side in sides}
            for k in range(a.repeat):
                for side, tree in sides.items():  # one after the other, ref first
                    runs[side].append(run_side(tree, case, work / f"{side}-{k}"))
                    r = runs[side][-1]
                    print(f"  {case:8s} {side:4s} run {k}  {r.get('sha256', r.get('error'))}  {r['seconds']:7.1f} s",
                          flush=True)
            row = {side: summarize(rs) for side, rs in runs.items()}
            row["equal"] = row["ref"]["sha256"] is not None and row["ref"]["sha256"] == row["head"]["sha256"]
            cases[case] = row
        payload = {"ref": {"rev": a.ref, "commit": ref_sha}, "head": {"commit": head_sha, "uncommitted_changes": dirty},
                   "what": "sha256 of textured.png, ref tree and this tree, each case run one after the other",
                   "repeat": a.repeat, "prefect_api_url": bool(os.environ.get("PREFECT_API_URL")),
                   "cases": cases, "all_equal": all(r["equal"] for r in cases.values())}
        write_results(a.name, payload)
        print("all equal" if payload["all_equal"] else "DIFFERENT: " + ", ".join(c for c, r in cases.items() if not r["equal"]))
    finally:
        if not a.keep:
            git("worktree", "remove", "--force", str(ref_tree))
            if not a.work:
                shutil.rmtree(work, ignore_errors=True)
    if not payload["all_equal"]:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
