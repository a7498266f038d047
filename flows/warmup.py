"""What a first run would otherwise compile, done once at set-up: ``python -m consistentex.flows.warmup``.

- The numba kernels are ``@njit(cache=True)``: compiled on their first call (about a minute for
  all of them on two cores; a fresh clone's first demo paid it in its stages and pair flows) and
  kept in numba's cache (``__pycache__`` next to the sources), which later processes load in
  milliseconds. Tiny cases run through the same stage runner and stage functions as a real run,
  in this process (no Prefect flow, no Dask cluster): method 'full' with two alternations on a
  small procedural mesh at 48 x 48 px, then the baselines' labels and bakes on the same views,
  so whatever kernels those stages call (today's and ones added later) are compiled with the
  argument types a run gives them.
- Prefect's empty database, migrated once (12-14 s) and kept as the template every temporary
  server starts from (:func:`consistentex.flows.runtime._template_db`): a temporary server
  starts meanwhile, in its own process, when there is none yet.

``scripts/setup.sh`` runs it.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

#: The warm-up cases' settings (over consistentex.presets.DEMO_SETTINGS, the demo's): small and
#: fast, every stage of 'full' (focus and warm start need a second alternation) on one core.
SETTINGS = ("rig.width=48", "rig.height=48", "rig.n_azimuth=6", "bake.size=128", "eval.held_out_views=1",
            "alternation.iterations=2", "alternation.tol=0", "runtime.workers=1")
#: The baselines whose labels and bakes run after 'full' (their own kernels: MRF, seam leveling).
BASELINES = ("mvs", "best-view")


def _stages(method: str):
    """``(spec, t)`` of a run of ``method`` with :data:`SETTINGS`, in the order the flow runs them."""
    from consistentex.tasks.runner import registry

    sp = registry()
    first = [(sp.CAMERAS, 0), (sp.RENDER, 0), (sp.VIEWS, 0), (sp.SELECT, 0)]
    last = [(sp.BAKE, 0), (sp.METRICS, 0)]
    if method != "full":
        return first + [(sp.BASELINE_LABELS, 0)] + last
    loop = [(sp.COLOR, 0), (sp.FLOWS, 0), (sp.WARP, 0), (sp.LABELS, 0), (sp.FOCUS, 0), (sp.WARP, 1), (sp.LABELS, 1),
            (sp.FINAL_LABELS, 1)]
    return first + loop + last


def warm_up(work: str | Path | None = None) -> dict:
    """Run the warm-up cases in ``work`` (a temporary folder by default, removed after) and
    make Prefect's template database when there is none. Returns ``{"seconds", "stages",
    "prefect_template"}``: the time it took, the stages it ran, the template's path."""
    from consistentex.tasks.context import thread_limits

    from .runtime import TemporaryServer, _default_database, _template_db

    t0 = time.perf_counter()
    # (a first start migrates the database and keeps it as the template; its own core meanwhile)
    server = TemporaryServer.start() if _default_database() and not _template_db().is_file() else None
    thread_limits()
    ran = []
    try:
        ran = _run_cases(work)
        if server is not None:
            server.wait()
    finally:
        if server is not None:
            server.stop()
    return {"seconds": round(time.perf_counter() - t0, 1), "stages": ran,
            "prefect_template": str(_template_db()) if _template_db().is_file() else None}


def _run_cases(work: str | Path | None) -> list[str]:
    from consistentex.config import load_config
    from consistentex.mesh import load_mesh
    from consistentex.presets import DEMO_SETTINGS
    from consistentex.procedural import procedural_mesh
    from consistentex.tasks.context import RunContext
    from consistentex.tasks.runner import run_stage

    ran = []
    with tempfile.TemporaryDirectory(prefix="consistentex-warmup-") as tmp:
        out = Path(work) if work else Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        import trimesh

        mesh_path = out / "warmup_mesh.obj"
        V, F = procedural_mesh("blob", subdivisions=2, seed=0)
        trimesh.Trimesh(V, F, process=False).export(mesh_path)
        mesh = load_mesh(mesh_path)
        for method in ("full", *BASELINES):
            cfg = load_config(None, [*DEMO_SETTINGS, *SETTINGS], method=method)
            ctx = RunContext.create(out / "run.zarr", mesh, str(mesh_path), cfg, out)
            for spec, t in _stages(method):
                run_stage(str(ctx.store.path), spec, t)
                ran.append(f"{method}:{spec.group(t)}")
    return ran


def main() -> int:
    """One line: what was compiled and cached, or why not (exit code 1)."""
    try:
        done = warm_up()
    except Exception as exc:  # noqa: BLE001 (one line; a later run compiles what it needs)
        print(f"consistentex: numba warm-up failed ({type(exc).__name__}: {exc}); the first run compiles its "
              "kernels instead (about a minute)", file=sys.stderr)
        return 1
    print(f"consistentex: warmed up in {done['seconds']:.0f} s: numba kernels cached ({len(done['stages'])} stages of "
          f"{1 + len(BASELINES)} tiny runs), Prefect's database template {done['prefect_template'] or 'not kept'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
