"""The per-mesh flow ``texture_mesh``: composition of the stage tasks, no math."""

from __future__ import annotations

import time
from pathlib import Path

from prefect import flow

from consistentex.config import RunConfig
from consistentex.fileio import atomic_write
from consistentex.mesh import load_mesh
from consistentex.tasks.context import RunContext
from consistentex.tasks.finish import bake_task, evaluate_task, report_task
from consistentex.tasks.stages import cameras_task, label_task, render_task, select_task, views_task

STAGES = (cameras_task, render_task, views_task, select_task, label_task, bake_task, evaluate_task)


@flow(name="texture-mesh", validate_parameters=False)
def texture_mesh(mesh: str, out: str, views: str | None = None, texture: str | None = None,
                 config: dict | None = None, progress: bool = False) -> dict:
    """Texture one mesh: cameras -> render -> views (Stage I) -> selection (Stage II) ->
    labels -> bake/export -> metrics -> report. Returns the metrics dict.

    Parameters
    ----------
    mesh : path of the mesh file
    out : output folder (``textured.glb``, ``textured.obj``, ``config.yaml``, ``metrics.json``,
        ``report.html``, ``run.zarr``)
    views : nerfstudio ``transforms.json`` of imported views; None = synthetic views
    texture : image applied through the mesh's UVs as the synthetic ground truth
    config : RunConfig fields (nested dicts); defaults are the paper's values
    """
    import json

    from tqdm import tqdm

    t_start = time.perf_counter()
    cfg = RunConfig.model_validate(config or {})
    m = load_mesh(mesh, max_faces=cfg.max_faces)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    ctx = RunContext.create(out_dir / "run.zarr", m, str(Path(mesh).resolve()), cfg, out_dir.resolve(),
                            texture=str(Path(texture).resolve()) if texture else None,
                            views_path=str(Path(views).resolve()) if views else None)
    atomic_write(out_dir / "config.yaml", cfg.to_yaml())
    store = str(ctx.store.path)
    fp = ""
    bar = tqdm(STAGES, desc="texture", unit="stage", disable=not progress, leave=False)
    for stage in bar:
        bar.set_postfix_str(stage.name)
        fp = stage(store) if stage is cameras_task else stage(store, fp)
    report_task(store, fp, {"total (flow)": round(time.perf_counter() - t_start, 3)})
    return json.loads((out_dir / "metrics.json").read_text())
