"""The ``consistentex`` command line: ``texture``, ``flows`` and ``demo``.

Bad input is reported as one line on stderr with exit code 2, never a traceback.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import List, Optional

import typer

from consistentex.errors import ConsistentexError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Consistent textures for 3D meshes from inconsistent views.")


def _fail(msg: str) -> None:
    typer.echo(f"consistentex: error: {msg}", err=True)
    raise typer.Exit(code=2)


def _quiet_prefect() -> None:
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    # Errors reach the user as one line from the CLI; Prefect would also log their tracebacks.
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "CRITICAL")
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(v, "1")


def run_texture(mesh: str, out: str, views: str | None, texture: str | None, config, progress: bool = True) -> dict:
    _quiet_prefect()
    from consistentex.flows.texture import texture_mesh

    return texture_mesh(mesh, out, views=views, texture=texture, config=config.model_dump(mode="json"), progress=progress)


def _summary(metrics: dict, out: str) -> None:
    parts = [f"method={metrics.get('method')}"]
    if "psnr" in metrics:
        parts.append(f"PSNR={metrics['psnr']:.2f} dB SSIM={metrics['ssim']:.3f}")
    if "seam_error" in metrics:
        parts.append(f"seam={metrics['seam_error']['seam']:.1f}")
    parts.append(f"coverage={metrics.get('coverage', 0):.3f}")
    typer.echo("  ".join(parts))
    typer.echo(f"wrote {Path(out) / 'textured.glb'}, {Path(out) / 'report.html'}")


def _check_mesh_path(mesh: str) -> None:
    """Cheap checks before the flow (and Prefect's start-up) begins; the loader checks the rest."""
    from consistentex.mesh import SUPPORTED_FORMATS

    p = Path(mesh)
    if not p.is_file():
        _fail(f"mesh file not found: {mesh}")
    if p.suffix.lower() not in SUPPORTED_FORMATS:
        _fail(f"unsupported mesh format {p.suffix or '(none)'!r} for {mesh}; expected one of {', '.join(SUPPORTED_FORMATS)}")


@app.command()
def texture(
    mesh: str = typer.Argument(..., help="Mesh file: OBJ, PLY, STL, OFF, GLB or glTF."),
    out: str = typer.Option(..., "--out", help="Output folder."),
    views: Optional[str] = typer.Option(None, "--views", help="nerfstudio transforms.json of views made elsewhere."),
    synthetic: bool = typer.Option(False, "--synthetic", help="Use the embedded synthetic generator (views with ground truth)."),
    texture_image: Optional[str] = typer.Option(None, "--texture", help="With --synthetic: ground-truth image applied through the mesh's UVs."),
    prompt: Optional[str] = typer.Option(None, "--prompt", help="Text prompt for a diffusion generator (not available yet)."),
    method: Optional[str] = typer.Option(None, "--method", help="average | best-view | mvs (default mvs)."),
    select: Optional[bool] = typer.Option(None, "--select/--no-select", help="Run Stage II view selection first."),
    config: Optional[str] = typer.Option(None, "--config", help="YAML file of RunConfig fields."),
    overrides: List[str] = typer.Option([], "--set", help="Override a config field, e.g. --set rig.width=256 (repeatable)."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of everything random."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Texture MESH from views (imported or synthetic) into --out."""
    from consistentex.config import load_config

    try:
        if prompt is not None:
            _fail("--prompt needs a diffusion generator, which is not part of this build yet; use --views or --synthetic")
        if views is None and not synthetic:
            _fail("give --views transforms.json (views made elsewhere) or --synthetic (embedded generator)")
        if views is not None and synthetic:
            _fail("--views and --synthetic exclude each other")
        if texture_image is not None and not synthetic:
            _fail("--texture goes with --synthetic")
        if views is not None and not Path(views).is_file():
            _fail(f"views file not found: {views}")
        _check_mesh_path(mesh)
        cfg = load_config(config, overrides, method=method, select=select, seed=seed)
        metrics = run_texture(mesh, out, views, texture_image, cfg, progress=not quiet)
    except ConsistentexError as exc:
        _fail(str(exc))
    _summary(metrics, out)


def _check_scheduler(address: str, timeout: float = 5.0) -> None:
    """Fail in one line, within ``timeout`` s, when a tcp:// scheduler does not accept connections
    (distributed itself would wait 30 s and end in a traceback)."""
    import socket
    from urllib.parse import urlsplit

    u = urlsplit(address)
    if u.scheme not in ("tcp", "tls") or not u.hostname or not u.port:
        return  # other comms (ucx, inproc): left to distributed
    try:
        socket.create_connection((u.hostname, u.port), timeout=timeout).close()
    except OSError as exc:
        _fail(f"cannot reach the Dask scheduler at {address}: {exc.strerror or exc}")


@app.command()
def flows(
    run_dir: str = typer.Argument(..., help="Output folder of a `consistentex texture` run (holds run.zarr)."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, help="Worker processes of the local Dask cluster (default: the run's align.workers, 2)."),
    dask_address: Optional[str] = typer.Option(None, "--dask-address", help="Scheduler of an existing Dask cluster, e.g. tcp://host:8786 (default: a local cluster)."),
    iteration: int = typer.Option(0, "--iteration", min=0, help="Alternation whose flows to compute (iter/<t>/flow in the run store)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Stage III b: SIFT Flow f_ij / f_ji of every overlapping pair of the run's selected views,
    one Prefect task per pair on Dask, into RUN_DIR/run.zarr; a picture in RUN_DIR/flows_iter<t>.png."""
    try:
        store = Path(run_dir) / "run.zarr"
        if not store.is_dir():
            _fail(f"no run store at {store}: give the --out folder of a `consistentex texture` run")
        if dask_address is not None and "://" not in dask_address:
            _fail(f"--dask-address {dask_address!r} is not a scheduler address; expected e.g. tcp://host:8786")
        _quiet_prefect()
        import logging

        from consistentex.flows.align import run_pairwise_flows
        from consistentex.tasks.context import RunContext
        from consistentex.tasks.flows_pairs import flow_stage

        # Prefect's log handler would print distributed's INFO lines (cluster start-up, workers)
        logging.getLogger("distributed").setLevel(logging.WARNING)

        ctx = RunContext.load(store)
        for stage in ("render", "views", "select"):
            if not ctx.store.has(stage) or not ctx.store.attrs(stage).get("marker", {}).get("complete"):
                _fail(f"run store {store} has no complete {stage!r} stage: run `consistentex texture` to the end first")
        address = dask_address or ctx.config.align.dask_address
        if address:
            _check_scheduler(address)
        try:
            run_pairwise_flows(str(store), iteration, address, workers, progress=not quiet, picture=True)
        except OSError as exc:  # the cluster went away, or a store / output write failed
            _fail(f"flows of {store} failed: {exc}")
        s = ctx.store
        st = flow_stage(iteration)
        secs = s.read(st, "seconds")
    except ConsistentexError as exc:
        _fail(str(exc))
    typer.echo(f"{len(secs)} pairs, {float(secs.sum()):.1f} s of SIFT Flow in {store}/{st}")
    typer.echo(f"wrote {Path(run_dir) / f'flows_iter{iteration}.png'}")


@app.command()
def demo(
    out: str = typer.Option("consistentex-demo", "--out", help="Output folder."),
    method: str = typer.Option("mvs", "--method", help="average | best-view | mvs."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """The main job on the embedded default: a procedural mesh with a procedural texture,
    synthetic inconsistent views, texturing, metrics and report; no data or weights needed."""
    import trimesh

    from consistentex.config import load_config
    from consistentex.procedural import procedural_mesh

    try:
        out_dir = Path(out)
        out_dir.mkdir(parents=True, exist_ok=True)
        V, F = procedural_mesh("blob", subdivisions=4, seed=0)
        mesh_path = out_dir / "demo_mesh.obj"
        tmp = out_dir / "demo_mesh.tmp.obj"
        trimesh.Trimesh(V, F, process=False).export(tmp)
        os.replace(tmp, mesh_path)
        cfg = load_config(None, [], method=method)
        metrics = run_texture(str(mesh_path), out, None, None, cfg, progress=not quiet)
    except ConsistentexError as exc:
        _fail(str(exc))
    _summary(metrics, out)


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("consistentex: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
