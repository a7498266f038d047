"""The ``consistentex`` command line: ``texture``, ``flows``, ``demo``, ``config`` and ``server``.

Composition only (the ``flows/`` layer). Bad input is reported as one line on stderr with exit
code 2, never a traceback, and is found before Prefect starts: the mesh, the views, the texture
image, the config and the output folder are checked first (under 3 s), then the run folder is
locked (one run per folder: :func:`consistentex.tasks.store.run_lock`), then the flow runs.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
from contextlib import ExitStack, contextmanager, nullcontext
from pathlib import Path
from typing import List, Optional

import typer

from consistentex.errors import ConsistentexError
from consistentex.presets import DEMO_SETTINGS as DEMO_PRESET
from consistentex.presets import SWITCHES, iterations_override

CONTEXT = {"help_option_names": ["-h", "--help"]}
app = typer.Typer(add_completion=False, no_args_is_help=True, context_settings=CONTEXT, rich_markup_mode=None,
                  help="Consistent textures for 3D meshes from inconsistent views.")

#: Faces textured below this fraction: a warning in the terminal (the report says the same).
LOW_COVERAGE = 0.9
#: Prefect's sqlite history in the default PREFECT_HOME is pruned above this size (MB).
PREFECT_DB_LIMIT_MB = 64

TEXTURE_EXAMPLES = """\b
Examples:
  consistentex texture spot.obj --synthetic --texture spot_texture.png --out runs/spot
  consistentex texture spot.obj --synthetic --texture spot_texture.png --out runs/spot --method mvs
  consistentex texture fuze.obj --synthetic --up z --out runs/fuze
  consistentex texture mesh.glb --views views/transforms.json --out runs/mine
  consistentex texture mesh.obj --synthetic --out runs/x --set rig.width=256 --set bake.size=2048
Rerunning into the same --out reuses every stage the change does not affect.
`consistentex config` lists every --set key with its type, default and meaning."""


def _fail(msg: str) -> None:
    typer.echo(f"consistentex: error: {msg}", err=True)
    raise typer.Exit(code=2)


def _say(msg: str) -> None:
    typer.echo(f"consistentex: {msg}", err=True)


def _version(value: bool) -> None:
    if value:
        from consistentex import __version__

        typer.echo(f"consistentex {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit.")) -> None:
    """Consistent textures for 3D meshes from inconsistent views."""
    if os.environ.get("PREFECT_HOME"):  # Prefect makes only its last folder (and warns) on import
        try:
            Path(os.environ["PREFECT_HOME"]).expanduser().mkdir(parents=True, exist_ok=True)
        except OSError:
            pass  # Prefect says what is wrong with it


# --- Prefect's own files and environment ----------------------------------------------------

def prefect_home() -> Path:
    """Where Prefect keeps its files for consistentex runs: ``$PREFECT_HOME`` when set, else
    ``$XDG_CACHE_HOME/consistentex/prefect`` (``~/.cache/consistentex/prefect``)."""
    if os.environ.get("PREFECT_HOME"):
        return Path(os.environ["PREFECT_HOME"]).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "consistentex" / "prefect"


def _prune_prefect_home(home: Path, limit_mb: float = PREFECT_DB_LIMIT_MB) -> None:
    """Keep consistentex's own PREFECT_HOME bounded: no persisted results are ever read (tasks
    return store fingerprints), so ``storage/`` is emptied; the run history (``prefect.db``) is
    dropped when over ``limit_mb`` (the next run recreates it)."""
    storage = home / "storage"
    if storage.is_dir():
        shutil.rmtree(storage, ignore_errors=True)
    db = home / "prefect.db"
    size = sum((home / f"prefect.db{s}").stat().st_size for s in ("", "-wal", "-shm") if (home / f"prefect.db{s}").exists())
    if db.exists() and size > limit_mb * 2**20:
        for s in ("", "-wal", "-shm"):
            (home / f"prefect.db{s}").unlink(missing_ok=True)
        _say(f"Prefect's run history in {home} was {size / 2**20:.0f} MB (limit {limit_mb} MB): cleared")


_HOME_LOCK: dict = {}


def _hold_prefect_home(home: Path, prune) -> None:
    """Hold a shared flock on ``home/.in-use`` for the life of this process (every CLI run with
    that home does), and call ``prune(home)`` first when no other process holds it, under the
    exclusive lock (no other run's server is using the database then). Once per process."""
    import fcntl

    if str(home) in _HOME_LOCK:
        return
    try:
        fd = os.open(home / ".in-use", os.O_RDWR | os.O_CREAT, 0o666)
    except OSError:
        return
    _HOME_LOCK[str(home)] = fd
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        pass  # another run is using this home: no pruning now
    else:
        prune(home)
    fcntl.flock(fd, fcntl.LOCK_SH)  # downgrade (or wait out another process's prune)


def _prefect_env(use_kept: bool = True) -> None:
    """Environment for an in-process Prefect run: files under :func:`prefect_home`, no result
    persistence, analytics off, errors left to the CLI's one line, one BLAS thread; the kept
    server of ``consistentex server start`` when it answers and no PREFECT_API_URL is set."""
    from consistentex.flows.server import use_kept_server

    if use_kept:
        use_kept_server()
    own = not os.environ.get("PREFECT_HOME")
    home = prefect_home()
    if own:  # a PREFECT_HOME given is made by the CLI's callback (_root)
        home.mkdir(parents=True, exist_ok=True)
        os.environ["PREFECT_HOME"] = str(home)
        if not os.environ.get("PREFECT_API_URL"):
            _hold_prefect_home(home, _prune_prefect_home)
    os.environ.setdefault("PREFECT_RESULTS_PERSIST_BY_DEFAULT", "false")
    # Prefect's 20 s default is too short for a first start (database migrations) on a busy laptop
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    # Errors reach the user as one line from the CLI; Prefect would also log their tracebacks.
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "CRITICAL")
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(v, "1")
    import logging

    # distributed's INFO lines (cluster start-up) and its CancelledError warnings at shutdown
    logging.getLogger("distributed").setLevel(logging.ERROR)


_quiet_prefect = _prefect_env  # the name benchmarks and older scripts use

#: The engines' (Prefect's, Dask's) log lines of a command, in its run or sweep folder.
ENGINE_LOG = "engine.log"
#: Set in a command that went on after losing the kept server (its first lines are not repeated).
RESUMED_ENV = "CONSISTENTEX_RESUMED"


class Terminated(KeyboardInterrupt):
    """SIGTERM (``timeout``, ``docker stop``, a CI cancel) outside a run: unwound like a Ctrl-C."""


def _on_sigterm(signum, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends the process at once
    raise Terminated()


@contextmanager
def _stoppable(folder: str):
    """While a command runs flows, a Ctrl-C (SIGINT) or SIGTERM ends it at once with one line
    saying so and how to go on (exit code 130, or 143 for SIGTERM), no traceback.

    Ending at once is safe and is the only way that is: the run store is written so that a
    process killed anywhere loses only its unfinished stage (markers last), the temporary
    Prefect server's watchdog stops it when this process is gone, and Dask's worker processes
    end with their parent. Unwinding instead would pass the interrupt through Prefect's and
    Dask's waits, which may catch it (a Ctrl-C during the pair fan-out was swallowed and the run
    went on) or log a crash report for every flow and task on the way."""

    def stop(signum, frame):
        how = "stopped (SIGTERM)" if signum == signal.SIGTERM else "interrupted"
        msg = f"\nconsistentex: {how}; what finished is kept in {folder}: run the same command again to go on\n"
        try:
            os.write(2, msg.encode())
        finally:
            os._exit(143 if signum == signal.SIGTERM else 130)

    import threading

    main = threading.current_thread() is threading.main_thread()  # signals are the main thread's
    old = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _lost_kept_server(url: str) -> None:
    """The kept server stopped answering mid-run (stopped with --force, or crashed): say so in one
    line and start this command again without it (a temporary server of its own); the run store
    keeps every finished stage, so it goes on where it was."""
    from consistentex.flows.server import NO_KEPT_SERVER_ENV

    _say(f"the kept Prefect server at {url} stopped answering; going on with a temporary server "
         "(finished stages are kept; the kept server's record of this run ends here)")
    sys.stdout.flush()
    sys.stderr.flush()
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL",)}
    env.update({NO_KEPT_SERVER_ENV: "1", RESUMED_ENV: "1"})
    os.execve(sys.executable, [sys.executable, "-m", "consistentex.flows.cli", *sys.argv[1:]], env)


@contextmanager
def engine_session(folder: str | Path, early=None):
    """What every command that runs flows does around them, in this order: Prefect's environment
    (:func:`_prefect_env`; the kept server when it answers, this process then counted as its
    user and the server watched); without a kept server or ``PREFECT_API_URL``, a temporary
    server of this command's own started at once (stopped with it, also when the command is
    killed: its watchdog); Prefect imported meanwhile, the engines' log lines sent to
    ``folder/engine.log`` instead of the terminal; ``early(server)``, when given and a
    temporary server is starting, is called while it starts (``server.answers()``: whether it
    answers yet; :class:`~consistentex.flows.runtime.TemporaryServer`); then the block, once
    the server answers."""
    from consistentex.flows import server as kept

    # Prefect reads its settings when imported: nothing of it may be imported before this point
    # (the flows below are imported inside the session), or the kept server's URL comes too late;
    # should that ever happen, a temporary server of this command's own is the safe choice.
    _prefect_env(use_kept="prefect" not in sys.modules)
    kept_url = os.environ.get("PREFECT_API_URL") if kept._USER_FD else None
    from consistentex.flows.runtime import TemporaryServer, ensure_prefect_server, route_engine_logs

    # started before Prefect is imported here (1.5-2.5 s), which it overlaps: it takes 5-9 s
    temporary = None if os.environ.get("PREFECT_API_URL") else TemporaryServer.start()
    watch = None
    try:
        import prefect.flow_engine

        route_engine_logs(Path(folder) / ENGINE_LOG)
        # The command owns SIGTERM (_stoppable ends it at once, in one line). Prefect's flow engine
        # would swap in its own handler, whose exception can surface wrapped in another one (a
        # traceback instead of the line); a deployment's runs, which Prefect cancels by SIGTERM,
        # never come through here.
        if hasattr(prefect.flow_engine, "capture_sigterm"):
            prefect.flow_engine.capture_sigterm = nullcontext
        # multiprocessing's resource tracker (a process of its own) would warn about the cluster's
        # semaphores when a run is ended at once
        quiet = "ignore:resource_tracker:UserWarning"
        if quiet not in os.environ.get("PYTHONWARNINGS", ""):
            os.environ["PYTHONWARNINGS"] = ",".join(filter(None, (os.environ.get("PYTHONWARNINGS"), quiet)))
        watch = kept.ServerWatch(kept_url, _lost_kept_server).start() if kept_url else None
        if temporary is not None and early is not None:
            early(temporary)
        with ExitStack() as stack:
            try:
                stack.enter_context(ensure_prefect_server(server=temporary))
            except RuntimeError as exc:  # the temporary server did not start: one line, its log named
                raise ConsistentexError(f"{str(exc).splitlines()[0]} (PREFECT_HOME={os.environ.get('PREFECT_HOME')}; "
                                        "try again, or point PREFECT_API_URL at a running server)") from None
            yield
    finally:
        if temporary is not None:
            temporary.stop()  # (ensure_prefect_server has, unless something failed before it)
        if watch is not None:
            watch.stop()
        kept.release_user()


def run_texture(mesh: str, out: str, views: str | None, texture: str | None, config, progress: bool = True) -> dict:
    """The texture flow in this process (after the checks; inside the run folder's lock). While
    a temporary Prefect server starts, the run's first stages are computed already
    (:func:`consistentex.flows.texture.stages_before_the_flow`); the flow finds them done."""
    cfg = config.model_dump(mode="json")

    def early(server):
        from consistentex.flows.texture import stages_before_the_flow

        stages_before_the_flow(mesh, out, views=views, texture=texture, config=cfg, until=server.answers,
                               api_env=server.client_env())

    try:
        with engine_session(out, early=early):
            from consistentex.flows.texture import run_texture_mesh  # Prefect: after its environment is set

            return run_texture_mesh(mesh, out, views=views, texture=texture, config=cfg, progress=progress)
    except RuntimeError as exc:
        if "Prefect" not in str(exc):
            raise
        typer.echo(f"consistentex: error: {str(exc).splitlines()[0]} (PREFECT_HOME={os.environ.get('PREFECT_HOME')}; "
                   "try again, or point PREFECT_API_URL at a running server)", err=True)
        raise typer.Exit(code=1) from None
    finally:
        if "consistentex.flows.texture" in sys.modules:  # a cluster started ahead for a flow that did not run
            sys.modules["consistentex.flows.texture"].close_clusters_ahead()


# --- checks before Prefect starts -----------------------------------------------------------

def _fmt(v, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _summary(metrics: dict, out: str) -> None:
    parts = [f"method={metrics.get('method')}"]
    if "psnr" in metrics:
        parts.append(f"PSNR={_fmt(metrics['psnr'], '.2f')} dB SSIM={_fmt(metrics.get('ssim'), '.3f')}")
    if isinstance(metrics.get("seam_error"), dict):
        parts.append(f"seam={_fmt(metrics['seam_error'].get('seam'), '.1f')}")
    cov = metrics.get("coverage")
    parts.append(f"coverage={_fmt(cov, '.3f')}")
    typer.echo("  ".join(parts))
    warned = False
    for w in metrics.get("warnings") or []:
        _say(f"warning: {w}")
        warned = True
    if not warned and cov is not None and cov < LOW_COVERAGE:
        _say(f"warning: low coverage: only {cov:.1%} of the faces are textured (seen by a view); "
             "add views of the missing sides")
    typer.echo(f"wrote {Path(out) / 'textured.glb'}, {Path(out) / 'report.html'}")


def _check_out(out: str) -> None:
    p = Path(out)
    if p.exists() and not p.is_dir():
        _fail(f"--out {out} exists and is not a folder; give a folder (new or from an earlier run)")
    q = p
    while not q.exists():
        q = q.parent
    if not q.is_dir():
        _fail(f"--out {out}: {q} is not a folder")
    if not os.access(q, os.W_OK | os.X_OK):
        _fail(f"--out {out}: cannot write in {q} (permission denied)")


def _normalize_up(up: str | None) -> str | None:
    if up is None:
        return None
    u = up.strip().lower()
    u = u if u[:1] in "+-" else f"+{u}"
    if u not in ("+x", "-x", "+y", "-y", "+z", "-z"):
        _fail(f"--up {up!r} is not an axis; expected x, y, z, -x, -y or -z")
    return u


def _preflight_files(mesh_file: str, texture_image: str | None):
    """The checks that need no config (fast: no config models imported): the mesh file, loaded
    and validated, and the texture image. Returns the mesh. Raises ConsistentexError."""
    from consistentex.mesh import check_mesh_file, load_image_rgb, load_mesh

    check_mesh_file(mesh_file)
    if texture_image is not None:
        if not Path(texture_image).is_file():
            _fail(f"--texture image not found: {texture_image}")
        load_image_rgb(texture_image)
    import logging

    mlog = logging.getLogger("consistentex.mesh")
    level = mlog.level
    mlog.setLevel(logging.ERROR)  # missing textures: said below, once, in the CLI's words
    try:
        # "warn" whatever the flag: a --config file may allow it too (checked in _preflight)
        return load_mesh(mesh_file, missing_texture="warn")
    finally:
        mlog.setLevel(level)


def _preflight(m, mesh_file: str, views: str | None, cfg):
    """The checks that need the config: face limit, the views (imported: every file and pose;
    synthetic: the rig) see the mesh. Raises ConsistentexError (one line)."""
    if m.n_faces > cfg.max_faces:
        _fail(f"{mesh_file}: {m.n_faces} faces exceeds the limit of {cfg.max_faces} (raise it with --set max_faces=N)")
    if m.missing_textures:
        more = f" (and {len(m.missing_textures) - 1} more)" if len(m.missing_textures) > 1 else ""
        if not getattr(cfg, "allow_missing_texture", False):
            _fail(f"mesh {mesh_file}: {m.missing_textures[0]}{more}; put the file there, give --texture IMAGE, "
                  "or pass --allow-missing-texture to use the material's base colour")
        _say(f"warning: mesh {mesh_file}: {m.missing_textures[0]}{more}; those faces get the material's base colour")
    if views is not None:
        from consistentex.views_io import check_views_see_mesh, load_transforms

        imported = load_transforms(views, m)
        check_views_see_mesh(m, imported.cameras, where=views)
    else:
        from consistentex.rig import default_rig
        from consistentex.views_io import check_views_see_mesh

        check_views_see_mesh(m, default_rig(cfg.rig), where="the rig (config rig.*)")
    return m


@app.command(epilog=TEXTURE_EXAMPLES)
def texture(
    mesh: str = typer.Argument(..., metavar="MESH", help="Mesh file: OBJ, PLY, STL, OFF, GLB or glTF."),
    out: str = typer.Option(..., "--out", metavar="DIR", help="Output folder (created; an earlier run's folder is reused)."),
    views: Optional[str] = typer.Option(None, "--views", metavar="TRANSFORMS_JSON", help="nerfstudio transforms.json of views made elsewhere (poses in the mesh's own coordinates)."),
    synthetic: bool = typer.Option(False, "--synthetic", help="Use the embedded synthetic generator (views with ground truth)."),
    texture_image: Optional[str] = typer.Option(None, "--texture", metavar="IMAGE", help="With --synthetic: ground-truth image, applied through the mesh's UVs (through new xatlas UVs when it has none)."),
    prompt: Optional[str] = typer.Option(None, "--prompt", metavar="TEXT", help="Generate the candidate views from this text by depth-ControlNet diffusion (Stage I, generate.*); needs --model-dir."),
    negative_prompt: Optional[str] = typer.Option(None, "--negative-prompt", metavar="TEXT", help="With --prompt: negative prompt of classifier-free guidance."),
    model_dir: Optional[str] = typer.Option(None, "--model-dir", metavar="DIR", help="With --prompt: local diffusers folder of StableDiffusionControlNetPipeline.save_pretrained (unet/, controlnet/, vae/, text_encoder/, tokenizer/, scheduler/); never downloaded."),
    method: Optional[str] = typer.Option(None, "--method", metavar="full|average|best-view|mvs", show_default="full", help="full (the paper: selection, alignment, TRW-S stitching) | average | best-view | mvs."),
    select: Optional[bool] = typer.Option(None, "--select/--no-select", show_default="on for full, off for the baselines", help="Stage II view selection first; --no-select is the 'no selection' ablation."),
    no_align: bool = typer.Option(False, "--no-align", help="Method full: no Stage III alignment (alternation.align=false)."),
    iterations: Optional[int] = typer.Option(None, "--iterations", metavar="N", min=1, show_default="1", help="Method full: at most N alternations of alignment and stitching (alternation.iterations)."),
    up: Optional[str] = typer.Option(None, "--up", metavar="AXIS", show_default="y; glTF is always y", help="The mesh file's up axis (x, y, z, -x, -y, -z), e.g. z for Z-up OBJ/PLY/STL files (rig.up)."),
    allow_missing_texture: bool = typer.Option(False, "--allow-missing-texture", help="A texture named in the OBJ's MTL but missing: use the material's base colour instead of refusing."),
    config: Optional[str] = typer.Option(None, "--config", metavar="YAML", help="YAML file of RunConfig fields (`consistentex config --yaml` prints one)."),
    overrides: List[str] = typer.Option([], "--set", metavar="KEY=VALUE", help="Override a config field, e.g. --set rig.width=256 (repeatable; `consistentex config` lists them)."),
    seed: Optional[int] = typer.Option(None, "--seed", metavar="N", show_default="0", help="Seed of everything random (config seed)."),
    wait: bool = typer.Option(False, "--wait", help="When another run holds --out, wait for it instead of exiting."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Texture MESH from views (imported or synthetic) into --out."""
    try:
        if prompt is not None and (views is not None or synthetic):
            _fail("--prompt excludes --views and --synthetic (one source of candidate views)")
        if prompt is not None and not prompt.strip():
            _fail("--prompt is empty; give the text to generate the views from")
        if prompt is None and (negative_prompt is not None or model_dir is not None):
            _fail("--negative-prompt and --model-dir go with --prompt")
        if views is None and not synthetic and prompt is None:
            _fail("give --views transforms.json (views made elsewhere), --prompt TEXT --model-dir DIR (diffusion) "
                  "or --synthetic (embedded generator)")
        if views is not None and synthetic:
            _fail("--views and --synthetic exclude each other")
        if texture_image is not None and not synthetic:
            _fail("--texture goes with --synthetic")
        if views is not None and not Path(views).is_file():
            _fail(f"views file not found: {views}")
        _check_out(out)
        from consistentex.mesh import check_mesh_file, check_obj_vertices

        check_obj_vertices(check_mesh_file(mesh))  # a broken file answers before anything heavy loads
        sets = list(overrides)
        u = _normalize_up(up)
        if u is not None:
            if Path(mesh).suffix.lower() in (".glb", ".gltf") and u != "+y":
                _fail(f"--up {up}: glTF is Y-up by its specification (the file's axes are converted on load); --up is for other formats")
            sets.append(f"rig.up={u}")
        if no_align:
            sets.append(SWITCHES["--no-align"])
        if iterations is not None:
            sets.append(iterations_override(iterations))
        if allow_missing_texture:
            sets.append(SWITCHES["--allow-missing-texture"])
        for ov in sets:
            if "=" not in ov:
                _fail(f"override {ov!r} must look like key.sub=value")
        # The config first: it is light (pydantic only, no numba/scipy); the mesh needs trimesh
        # and scipy. A bad --set or --config answers before any of them loads.
        from consistentex.config import load_config
        from consistentex.mesh import describe_up_axis

        gen_fields = {} if prompt is None else {
            "generate.prompt": prompt, "generate.negative_prompt": negative_prompt,
            "generate.model_dir": str(Path(model_dir).expanduser().resolve()) if model_dir else None}
        cfg = load_config(config, sets, method=method, select=select, seed=seed, **gen_fields)
        if cfg.generate.prompt and (views is not None or synthetic):
            _fail("generate.prompt is set in the config; it excludes --views and --synthetic (clear it or drop the flag)")
        if cfg.generate.prompt:
            from consistentex.generate import check_model_dir

            if not cfg.generate.model_dir:
                _fail("--prompt needs a diffusion generator: give --model-dir DIR, a local diffusers folder written by "
                      "StableDiffusionControlNetPipeline.save_pretrained (nothing is downloaded)")
            check_model_dir(cfg.generate.model_dir)
            if cfg.rig.width % 8 or cfg.rig.height % 8:
                _fail(f"--prompt: view size rig.width x rig.height = {cfg.rig.width}x{cfg.rig.height} must be "
                      "multiples of 8 (the VAE's latent grid)")
        m = _preflight(_preflight_files(mesh, texture_image), mesh, views, cfg)
        from consistentex.tasks.store import run_lock

        if not os.environ.get(RESUMED_ENV):
            _say(describe_up_axis(mesh, cfg.rig.up))
            if synthetic:
                from consistentex.synthetic import describe_ground_truth

                _say(describe_ground_truth(m, texture_image)[1])
        with run_lock(out, wait=wait, on_wait=_say), _stoppable(out):
            metrics = _finished(out, m, mesh, views, texture_image, cfg)
            if metrics is None:
                metrics = run_texture(mesh, out, views, texture_image, cfg, progress=not quiet)
    except ConsistentexError as exc:
        _fail(str(exc))
    _summary(metrics, out)


def _finished(out: str, m, mesh: str, views: str | None, texture: str | None, cfg) -> dict | None:
    """The metrics of the run in ``out`` when it already finished with these inputs and this
    config (said in one line), found without starting Prefect, a server or a cluster; else None."""
    from consistentex.tasks.context import finished_run, run_paths

    metrics = finished_run(out, m.fingerprint(), cfg, run_paths(mesh, out, views, texture))
    if metrics is not None:
        _say(f"{out} is up to date (every stage finished with this config and these inputs): nothing to do")
    return metrics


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


def _runtime(cfg):
    return getattr(cfg, "runtime", None) or cfg.align


@app.command()
def flows(
    run_dir: str = typer.Argument(..., metavar="RUN_DIR", help="Output folder of a `consistentex texture` run (holds run.zarr)."),
    workers: Optional[int] = typer.Option(None, "--workers", metavar="N", min=1, show_default="the run's runtime.workers, 2", help="Worker processes of the local Dask cluster."),
    dask_address: Optional[str] = typer.Option(None, "--dask-address", metavar="ADDRESS", show_default="a local cluster", help="Scheduler of an existing Dask cluster, e.g. tcp://host:8786."),
    iteration: int = typer.Option(0, "--iteration", metavar="T", min=0, show_default=True, help="Alternation whose flows to compute (iter/<t>/flow in the run store)."),
    wait: bool = typer.Option(False, "--wait", help="When another run holds RUN_DIR, wait for it instead of exiting."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Stage III b: SIFT Flow f_ij / f_ji of the overlapping pairs of the run's selected views (align.max_neighbours),
    one Prefect task per pair on Dask, into RUN_DIR/run.zarr; a picture in RUN_DIR/flows_iter<t>.png."""
    from consistentex.tasks.store import run_lock

    try:
        store = Path(run_dir) / "run.zarr"
        if not store.is_dir():
            _fail(f"no run store at {store}: give the --out folder of a `consistentex texture` run")
        if dask_address is not None and "://" not in dask_address:
            _fail(f"--dask-address {dask_address!r} is not a scheduler address; expected e.g. tcp://host:8786")
        with run_lock(run_dir, wait=wait, on_wait=_say):
            from consistentex.tasks.context import RunContext

            ctx = RunContext.load(store)
            for stage in ("render", "views", "select"):
                state = ctx.store.stage_state(stage)
                if state in ("absent", "unfinished"):
                    _fail(f"run store {store} has no complete {stage!r} stage: run `consistentex texture` to the end first")
                if state == "damaged":
                    _fail(f"run store {store}: the data of stage {stage!r} is missing or incomplete; "
                          f"rerun `consistentex texture` into {run_dir} to repair it")
            address = dask_address or _runtime(ctx.config).dask_address
            if address:
                _check_scheduler(address)
            try:
                with _stoppable(run_dir), engine_session(run_dir):
                    from consistentex.flows.sift_pairs import run_pairwise_flows  # Prefect: after its environment

                    run_pairwise_flows(str(store), iteration, address, workers, progress=not quiet, picture=True)
            except OSError as exc:  # the cluster went away, or a store / output write failed
                _fail(f"flows of {store} failed: {exc}")
            from consistentex.tasks.sift_pairs import flow_stage

            st = flow_stage(iteration)
            secs = ctx.store.read(st, "seconds")
    except ConsistentexError as exc:
        _fail(str(exc))
    typer.echo(f"{len(secs)} pairs, {float(secs.sum()):.1f} s of SIFT Flow in {store}/{st}")
    typer.echo(f"wrote {Path(run_dir) / f'flows_iter{iteration}.png'}")


SWEEP_EXAMPLES = """\b
Examples:
  consistentex sweep cases.csv --out sweeps/a --method average --method mvs
  consistentex sweep cases.csv --out sweeps/a --method all --workers 2 --set rig.width=128 --set rig.height=128
  consistentex sweep cases.yaml --out sweeps/a --dask-address tcp://scheduler:8786
Rerunning the same command skips finished cases and finishes the rest."""


@app.command(epilog=SWEEP_EXAMPLES)
def sweep(
    manifest: str = typer.Argument(..., metavar="MANIFEST", help="CSV or YAML list of cases: id, mesh, views | synthetic, and optional texture, seed, method, flags (paths absolute or relative to the manifest's folder)."),
    out: str = typer.Option(..., "--out", metavar="DIR", help="Sweep folder: DIR/<id>/<method>/ per case, DIR/summary.csv, DIR/paired.csv, DIR/summary.html."),
    workers: int = typer.Option(2, "--workers", metavar="N", min=1, show_default=True, help="Cases in parallel on a local Dask cluster of N one-thread workers (1: in this process)."),
    dask_address: Optional[str] = typer.Option(None, "--dask-address", metavar="ADDRESS", show_default="a local cluster", help="Scheduler of an existing Dask cluster, e.g. tcp://host:8786."),
    method: List[str] = typer.Option([], "--method", metavar="M", show_default="full", help="Method for rows without a method cell, repeatable: average, best-view, mvs, full, full-no-select, full-no-align, full-1-iter, full-3-iter, full-residual, or all (the first eight)."),
    overrides: List[str] = typer.Option([], "--set", metavar="KEY=VALUE", help="Config override for every case (repeatable; `consistentex config` lists them)."),
    fanout: str = typer.Option("cases", "--fanout", metavar="cases|pairs", show_default=True, help="cases: cases side by side, each case's pair flows serially in its worker (measured faster on 2 cores); pairs: the full-method cases one at a time, their pair flows on the cluster (the baselines still side by side)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    summary_only: bool = typer.Option(False, "--summary-only", help="Run nothing: summarize the runs finished so far (also while the sweep runs in another terminal) and print the paired table; without --method and --set, those of DIR/sweep.json."),
) -> None:
    """Texture every case of MANIFEST with every method into DIR (resumable), then summarize."""
    from consistentex.tasks.store import run_lock

    try:
        from consistentex.manifest import load_manifest, parse_methods

        _check_out(out)
        from consistentex.flows.sweep_plan import FANOUTS  # (not flows.sweep: Prefect waits for engine_session)

        if fanout not in FANOUTS:
            _fail(f"--fanout {fanout!r} is not one of {', '.join(FANOUTS)}")
        if dask_address is not None and "://" not in dask_address:
            _fail(f"--dask-address {dask_address!r} is not a scheduler address; expected e.g. tcp://host:8786")
        for ov in overrides:
            if "=" not in ov:
                _fail(f"override {ov!r} must look like key.sub=value")
        from consistentex.config import load_config

        load_config(None, list(overrides))
        cases = load_manifest(manifest)
        methods = list(parse_methods(method))
        if summary_only:
            _summary_only(manifest, out, methods, list(overrides), cases)
            return
        if dask_address:
            _check_scheduler(dask_address)
        from consistentex.flows.sweep_plan import summarize_if_finished

        with run_lock(out):
            # busy now: said before Prefect starts (texture_sweep holds the lock for the run)
            result = summarize_if_finished(manifest, out, methods or None, list(overrides), cases=cases)
        if result is not None:
            _say(f"{out} is up to date (every case of {manifest} finished with this config): nothing to do")
        else:
            if not os.environ.get(RESUMED_ENV):
                _say(f"{len(cases)} cases from {manifest} into {out}")
            with _stoppable(out), engine_session(out):
                from consistentex.flows.sweep import run_sweep  # Prefect: after its environment is set

                result = run_sweep(manifest, out, methods or None, list(overrides), workers, dask_address,
                                   progress=not quiet, fanout=fanout)
    except ConsistentexError as exc:
        _fail(str(exc))
    c = result["counts"]
    typer.echo(f"{c['done']} done, {c['failed']} failed ({result['ran']} run now); "
               f"wrote {Path(out) / 'summary.csv'}, {Path(out) / 'paired.csv'}, {Path(out) / 'summary.html'}")
    for r in result["rows"]:
        if r["status"] == "failed":
            _say(f"failed: {r['case']}/{r['method']}: {r['error']}")
    if c["failed"]:
        raise typer.Exit(code=1)


def _summary_only(manifest: str, out: str, methods: list[str], overrides: list[str], cases) -> None:
    """``sweep --summary-only``: the summaries of the finished runs, and their paired table printed."""
    from consistentex.flows.sweep_plan import summarize_if_finished
    from consistentex.sweep_summary import paired_markdown

    if not Path(out).is_dir():
        _fail(f"--out {out}: no such sweep folder")
    record = Path(out) / "sweep.json"
    if (not methods or not overrides) and record.is_file():
        # the sweep's own methods and overrides where not given: a summary of other ones would drop its runs
        try:
            asked = json.loads(record.read_text())
            methods = methods or list(asked["methods"])
            overrides = overrides or list(asked["sets"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            _fail(f"{record}: not a sweep record ({exc}); give --method and --set as the sweep had them")
    result = summarize_if_finished(manifest, out, methods or None, overrides, cases=cases, partial=True)
    c, left = result["counts"], result["unfinished"]
    if not result["rows"]:
        _fail(f"--out {out}: no run of {manifest} with these methods and --set values has finished "
              f"({left} not finished); nothing written")
    typer.echo(paired_markdown(result["rows"], "kind"))
    typer.echo(f"{c['done']} done, {c['failed']} failed, {left} not finished; wrote {Path(out) / 'summary.csv'}, "
               f"{Path(out) / 'paired.csv'}, {Path(out) / 'summary.html'}")


#: What the demo changes from the defaults (consistentex.presets.DEMO_SETTINGS).
DEMO_SETTINGS = list(DEMO_PRESET)


@app.command()
def demo(
    out: str = typer.Option("consistentex-demo", "--out", metavar="DIR", show_default=True, help="Output folder."),
    method: Optional[str] = typer.Option(None, "--method", metavar="full|average|best-view|mvs", show_default="full", help="full | average | best-view | mvs."),
    wait: bool = typer.Option(False, "--wait", help="When another run holds --out, wait for it instead of exiting."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """The main job on the embedded default: a procedural mesh with a procedural texture,
    synthetic inconsistent views, texturing, metrics and report; no data or weights needed."""
    import trimesh

    from consistentex.config import load_config
    from consistentex.procedural import procedural_mesh
    from consistentex.tasks.store import run_lock

    try:
        _check_out(out)
        cfg = load_config(None, DEMO_SETTINGS, method=method)  # bad input before anything is written
        with run_lock(out, wait=wait, on_wait=_say):
            out_dir = Path(out)
            V, F = procedural_mesh("blob", subdivisions=4, seed=0)
            mesh_path = out_dir / "demo_mesh.obj"
            tmp = out_dir / "demo_mesh.tmp.obj"
            trimesh.Trimesh(V, F, process=False).export(tmp)
            os.replace(tmp, mesh_path)
            with _stoppable(out):
                metrics = _finished(out, _demo_mesh(mesh_path), str(mesh_path), None, None, cfg)
                if metrics is None:
                    metrics = run_texture(str(mesh_path), out, None, None, cfg, progress=not quiet)
    except ConsistentexError as exc:
        _fail(str(exc))
    _summary(metrics, out)


# --- a kept Prefect server ----------------------------------------------------------------

server_app = typer.Typer(no_args_is_help=True, context_settings=CONTEXT, rich_markup_mode=None,
                         help="A kept Prefect API server on 127.0.0.1 that later runs use (saves 6-12 s per run).")
app.add_typer(server_app, name="server")


@server_app.command("start")
def server_start(
    port: Optional[int] = typer.Option(None, "--port", metavar="PORT", min=1, max=65535, show_default="a free port", help="TCP port on 127.0.0.1."),
    timeout: float = typer.Option(300.0, "--timeout", metavar="S", min=1.0, show_default=True, help="Seconds to wait for the server to answer (a first start migrates its database)."),
) -> None:
    """Start a Prefect server on 127.0.0.1 that outlives this command; `consistentex texture` and
    `flows` in a shell without PREFECT_API_URL use it while it answers."""
    from consistentex.flows.server import start_server, state_path

    try:
        st, started = start_server(port, timeout)
    except ConsistentexError as exc:
        _fail(str(exc))
    verb = "started" if started else "already running"
    typer.echo(f"Prefect server {verb} at {st.url} (pid {st.pid}; state {state_path()}; log {st.log})")


@server_app.command("stop")
def server_stop(
    wait: bool = typer.Option(False, "--wait", help="While runs use the server, wait for them to end, then stop it."),
    force: bool = typer.Option(False, "--force", help="Stop it even while runs use it (they go on with a temporary server of their own)."),
) -> None:
    """Stop the kept server (later runs start a temporary one again). Refused while runs use it,
    unless --wait or --force."""
    from consistentex.flows.server import stop_server

    if wait and force:
        _fail("--wait and --force exclude each other")
    try:
        st = stop_server(force=force, wait=wait, on_wait=_say)
    except ConsistentexError as exc:
        _fail(str(exc))
    typer.echo(f"stopped the Prefect server at {st.url} (pid {st.pid})" if st else "no kept server was running")


@server_app.command("status")
def server_status_cmd() -> None:
    """Say whether the kept server runs and answers; exit code 0 when it does, 1 otherwise."""
    from consistentex.flows.server import describe, server_status

    status = server_status()
    typer.echo(describe(status))
    if not status.healthy:
        raise typer.Exit(code=1)


# --- the config, discoverable ---------------------------------------------------------------

def _type_name(ann) -> str:
    import typing

    origin = typing.get_origin(ann)
    args = typing.get_args(ann)
    if origin is typing.Literal:
        return " | ".join(str(a) for a in args)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        parts = [_type_name(a) for a in args if a is not type(None)]
        return " | ".join(parts) + (" | null" if type(None) in args else "")
    if origin in (tuple, list):
        inner = [a for a in args if a is not Ellipsis]
        return f"list of {_type_name(inner[0])}" if inner else "list"
    if origin is dict:
        return "mapping"
    return getattr(ann, "__name__", str(ann)).replace("NoneType", "null")


def _method_dependent(name: str) -> bool:
    """Whether a top-level field's default follows ``method`` (``select``: on for full)."""
    from consistentex.config import RunConfig

    if name == "method":
        return False
    try:
        return (getattr(RunConfig.model_validate({"method": "mvs"}), name)
                != getattr(RunConfig.model_validate({"method": "full"}), name))
    except Exception:
        return False


def config_fields(model=None, prefix: str = "", values: dict | None = None) -> list[dict]:
    """Every leaf field of :class:`RunConfig`: ``{"key", "type", "default", "description"}``
    (``key`` dotted as ``--set`` takes it; ``default`` JSON-able)."""
    from pydantic import BaseModel

    from consistentex.config import RunConfig

    model = model or RunConfig
    values = values if values is not None else RunConfig().model_dump(mode="json")
    rows = []
    for name, f in model.model_fields.items():
        key = prefix + name
        sub = f.annotation if isinstance(f.annotation, type) and issubclass(f.annotation, BaseModel) else None
        if sub is not None:
            rows += config_fields(sub, key + ".", values[name])
            continue
        default = values[name]
        if not prefix and _method_dependent(name):
            default = None
        rows.append({"key": key, "type": _type_name(f.annotation), "default": default, "description": f.description or ""})
    return rows


def config_yaml() -> str:
    """A full default config file, every field with its description as a comment."""
    import yaml
    from pydantic import BaseModel

    from consistentex.config import RunConfig

    lines = ["# consistentex run config: every field with its default (the paper's values).",
             "# Use with `consistentex texture ... --config FILE`; delete what you do not change."]

    def emit(model, values, indent):
        for name, f in model.model_fields.items():
            pad = "  " * indent
            if f.description:
                lines.append(f"{pad}# {f.description}")
            sub = f.annotation if isinstance(f.annotation, type) and issubclass(f.annotation, BaseModel) else None
            if sub is not None:
                lines.append(f"{pad}{name}:")
                emit(sub, values[name], indent + 1)
                continue
            v = None if (indent == 0 and _method_dependent(name)) else values[name]
            dumped = yaml.safe_dump(v, default_flow_style=True, width=10**6).strip()
            if dumped.endswith("\n..."):
                dumped = dumped[: -len("\n...")]
            dumped = dumped.removesuffix("...").strip()
            lines.append(f"{pad}{name}: {dumped}")

    emit(RunConfig, RunConfig().model_dump(mode="json"), 0)
    return "\n".join(lines) + "\n"


@app.command("config")
def config_cmd(
    as_yaml: bool = typer.Option(False, "--yaml", help="Print a full default config file (YAML, commented) instead."),
) -> None:
    """Every config key with its type, default and description (for --set KEY=VALUE and --config)."""
    if as_yaml:
        typer.echo(config_yaml(), nl=False)
        return
    import json

    for r in config_fields():
        d = json.dumps(r["default"])
        if r["default"] is None and _method_dependent(r["key"]):
            d = "null: follows method (on for full, off for the baselines)"
        typer.echo(f"{r['key']}  ({r['type']}, default {d})")
        typer.echo(f"    {r['description']}")


def _demo_mesh(path: Path):
    from consistentex.mesh import load_mesh

    return load_mesh(path)


def main() -> None:
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        app()
    except KeyboardInterrupt:  # before or after a run (during one, _stoppable answers)
        typer.echo("consistentex: interrupted", err=True)
        sys.exit(130)
    finally:
        # The interpreter's last garbage collections walk every object a run made (Prefect's,
        # pydantic's, the arrays' owners): 1-2 s after the command's work is done. Nothing is
        # left to collect that matters then (files are written and closed, atexit handlers
        # still run), so they are skipped.
        import gc

        gc.disable()
        gc.freeze()


if __name__ == "__main__":
    main()
