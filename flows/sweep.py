"""The dataset sweep ``texture_sweep``: every case of a manifest, each method, one ``texture_mesh``
subflow per case and method, cases in parallel on Dask; resumable, retried, summarized.

Layout of a sweep folder ``DIR``::

    DIR/.consistentex.lock          one sweep per folder (run_lock)
    DIR/sweep.json                  what was asked: manifest, methods, overrides, the plan
    DIR/<id>/<method>/              the case's run folder (texture_mesh: textured.glb, report.html,
                                    metrics.json, config.yaml, run.zarr, ...) and
    DIR/<id>/<method>/case.json     its sweep marker: status done|failed, key, summary row
    DIR/summary.csv, summary.html   one row per case and method; the per-method table
    DIR/paired.csv                  the paper's table: 95 % intervals, paired differences to full,
                                    per kind and severity (consistentex.sweep_summary.paired_table)

Resume: a case whose ``case.json`` says done for the same key (resolved config, input files,
package version) and whose ``metrics.json`` and ``report.html`` are there is not run again; any
other case runs, and inside it the run store's markers skip every stage already complete, so a
case killed half-way resumes at its first unfinished stage. Failed cases are tried again on a
rerun (bad input fails again at once, before any stage).

Per-case fan-out (``fanout``): ``"cases"`` (the default) runs the cases side by side on the
cluster, each case's pair flows serially inside its worker (``runtime.workers=1``); ``"pairs"``
runs the cases of method ``full`` (the only ones with a fan-out) one at a time in the sweep's
process, each with its pair tasks on the sweep's cluster, while the baselines still run side by
side. Measured on 2 cores, 4 cases of ``full`` at 128 px on 2 workers, back to back in one
process: ``"cases"`` 50.5 s, ``"pairs"`` 65.7 and 62.3 s (``benchmarks/bench_sweep.py --fanout``
gives 68.5 against 80.1 s). Two cases side by side slow every stage of each (their stage times
add up to 69 s against 37-42 s in turn: the warp and TRW-S lose the second core and share the
memory bandwidth), but in turn each case's 5-6 s outside its stages (the case's flow and
subflows, its checks, connecting to the cluster and warming its workers) is paid serially, and
at this size that costs more. Cases whose stages dominate (larger views) may favour ``"pairs"``;
that is not measured.

Stages shared by a case's methods: the other methods of a case start from the finished run store
of its ``full`` run (:func:`~consistentex.flows.sweep_plan.donors`), so they compute only the
stages whose config or inputs differ (``full --iterations 1`` only its final labels, bake and
metrics; every method reuses the cameras, renders and views). The result is the same as from an
empty store (``tests/flows/test_sweep.py``); each row's ``seconds`` is what the method cost on top.

Composition only: the case logic is :func:`consistentex.flows.texture.texture_mesh`, the table
:mod:`consistentex.sweep_summary`, the manifest :mod:`consistentex.manifest`.
"""

from __future__ import annotations

import asyncio
import json
import time
from contextlib import contextmanager
from pathlib import Path

from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from prefect.tasks import exponential_backoff

from consistentex.errors import ConsistentexError, InputError
from consistentex.fileio import atomic_write
from consistentex.manifest import Case, load_manifest
from consistentex.sweep_summary import case_row, table_records

from .sweep_plan import (  # noqa: F401  (the plan's names, as this module has always offered them)
    CASE_FILE,
    DEFAULT_METHODS,
    FANOUTS,
    Unit,
    _one_line,
    _write_marker,
    donors,
    label_rows,
    plan,
    read_marker,
    seed_run,
    sort_units,
    sweep_record,
    unit_key,
    write_summaries,
)

#: Retries of a case after a transient failure (a lost worker, a killed process, an OS error);
#: the delays grow 2 s, 4 s, ... Bad input is never retried (:func:`transient`).
CASE_RETRIES = 2
RETRY_BACKOFF_S = 2.0


def _report_link(unit: Unit, sweep_dir: Path) -> str:
    return str(Path(unit.case.id) / unit.method / "report.html")


# --- one case ----------------------------------------------------------------------------------

def transient(task, task_run, state) -> bool:
    """``retry_condition_fn`` of the case task: retry anything but consistentex's own errors (bad
    input, a store made for another mesh, a failed solver: the same again on a retry)."""
    try:
        exc = state.result(raise_on_failure=False)
    except Exception as e:  # the result itself could not be read back: treat as transient
        exc = e
    return not isinstance(exc, ConsistentexError)


def _reset_peak_rss() -> bool:
    """Reset this process's peak RSS (Linux ``VmHWM``, via ``/proc/self/clear_refs``)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb() -> float:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def preflight(case: Case, config: dict) -> None:
    """What the CLI checks before a run, for one case (raises :class:`InputError`, one line): the
    mesh loads and validates, the texture image decodes, the views (imported or the rig) see it."""
    from consistentex.config import RunConfig
    from consistentex.mesh import check_mesh_file, load_image_rgb, load_mesh
    from consistentex.views_io import check_views_see_mesh

    cfg = RunConfig.model_validate(config)
    check_mesh_file(case.mesh)
    m = load_mesh(case.mesh, max_faces=cfg.max_faces, missing_texture="warn" if cfg.allow_missing_texture else "error")
    if case.texture is not None:
        if not case.texture.is_file():
            raise InputError(f"texture image not found: {case.texture}")
        load_image_rgb(case.texture)
    if case.views is not None:
        from consistentex.views_io import load_transforms

        if not case.views.is_file():
            raise InputError(f"views file not found: {case.views}")
        imported = load_transforms(case.views, m)
        check_views_see_mesh(m, imported.cameras, where=str(case.views))
    else:
        from consistentex.rig import default_rig

        check_views_see_mesh(m, default_rig(cfg.rig), where="the rig (config rig.*)")


@task(name="texture-case", cache_policy=NO_CACHE, retries=CASE_RETRIES,
      retry_delay_seconds=exponential_backoff(backoff_factor=RETRY_BACKOFF_S), retry_jitter_factor=0.2,
      retry_condition_fn=transient, task_run_name="{name}")
def case_task(name: str, case: Case, method: str, out: str, config: dict, key: str, seed: str | None = None) -> dict:
    """Run one case with one method: checks, then the ``texture_mesh`` subflow into ``out``
    (holding the folder's run lock; started from the run folder ``seed`` of the case's donor
    when given, :func:`~consistentex.flows.sweep_plan.seed_run`), then its ``case.json``.
    Returns the summary row. Raises what the run raised (the sweep records it)."""
    from prefect.runtime import task_run

    from consistentex.flows.texture import texture_mesh
    from consistentex.tasks.context import thread_limits
    from consistentex.tasks.store import run_lock

    thread_limits()
    _reset_peak_rss()
    t0 = time.perf_counter()
    unit = Unit(case, method, Path(out), config, key)
    preflight(case, config)
    with run_lock(out, wait=True):  # a copy of this case still running elsewhere (a lost worker's) ends first
        done = read_marker(unit)
        if done is not None:
            return done["row"]
        if seed is not None:
            seed_run(Path(seed), Path(out))
        metrics = texture_mesh(str(case.mesh), out, views=str(case.views) if case.views else None,
                               texture=str(case.texture) if case.texture else None, config=config, progress=False)
        row = case_row(case.id, method, "done", metrics=metrics, seconds=time.perf_counter() - t0,
                       peak_rss_mb=_peak_rss_mb(), attempts=int(task_run.run_count or 1),
                       report=_report_link(unit, Path(out).parent.parent))
        _write_marker(unit, row)
    return row


# --- the sweep ---------------------------------------------------------------------------------

def _runner(workers: int, dask_address: str | None):
    if dask_address is None and int(workers) <= 1:
        from prefect.task_runners import ThreadPoolTaskRunner

        return ThreadPoolTaskRunner(max_workers=1)
    from consistentex.flows.runtime import dask_task_runner

    return dask_task_runner(address=dask_address, n_workers=int(workers))


def _progress_artifact(done: int, total: int, artifact_id=None):
    from prefect.artifacts import create_progress_artifact, update_progress_artifact

    pct = 100.0 * done / max(1, total)
    try:
        if artifact_id is None:
            return create_progress_artifact(progress=pct, key="sweep-progress",
                                            description=f"texture_sweep: {done} of {total} runs finished")
        update_progress_artifact(artifact_id, progress=pct, description=f"texture_sweep: {done} of {total} runs finished")
    except Exception:  # an artifact is a view of the run, never a reason to fail it
        return artifact_id
    return artifact_id


def _slots(default: int) -> int:
    """How many cases this flow's task runner runs at once: its Dask cluster's threads (asked of
    the scheduler), else ``default``."""
    from prefect.context import FlowRunContext

    client = getattr(getattr(FlowRunContext.get(), "task_runner", None), "_client", None)
    try:
        return max(1, sum(client.nthreads().values())) if client is not None else max(1, int(default))
    except Exception:  # a scheduler that does not answer: the submissions wait in its queue anyway
        return max(1, int(default))


#: The units of a sweep's subflows, by batch name: they stay in this process, the subflows'
#: parameters name them (Prefect refuses flow parameters over 512 kB: a 60-case sweep of every
#: method has 420 resolved configs).
_BATCHES: dict[str, tuple[list[Unit], dict]] = {}


@contextmanager
def _batch(units: list[Unit], seeds: dict):
    """The name of a batch of ``units`` for :func:`_run_cases` and :func:`_run_cases_in_turn`."""
    import uuid

    name = f"{len(units)} runs {uuid.uuid4().hex[:8]}"
    _BATCHES[name] = (units, seeds)
    try:
        yield name
    finally:
        _BATCHES.pop(name, None)


@flow(name="sweep-cases", validate_parameters=False)
def _run_cases(batch: str, progress: bool, done_before: int, total: int, workers: int = 2) -> dict:
    """Run every unit of ``batch`` (:func:`_batch`) on this flow's task runner and collect the rows as they finish (failures
    included, one line each), in manifest order, case by case: a case's donor (``seeds``:
    ``{unit.name: donor unit}``, :func:`~consistentex.flows.sweep_plan.donors`) first, its
    other methods once it has ended, started from its store. At most twice as many units are
    submitted as the runner has slots, the ready methods of started cases before new cases, so a
    sweep stopped half-way has whole cases rather than every case's ``full`` alone."""
    from prefect.futures import as_completed
    from tqdm import tqdm

    units, seeds = _BATCHES[batch]
    names = {u.name for u in units}
    waiting: dict[str, list[Unit]] = {}     # donor name -> its dependents not yet submitted
    ready: list[tuple[Unit, str | None]] = []  # (unit, seed folder) in submission order
    for u in units:
        donor = seeds.get(u.name)
        if donor is not None and donor.name in names:
            waiting.setdefault(donor.name, []).append(u)
        else:
            ready.append((u, str(donor.out) if donor is not None else None))
    window = 2 * _slots(workers)
    rows: dict[str, dict] = {}
    futures: dict = {}

    def submit_some():
        ready.sort(key=lambda us: us[1] is None)  # stable: seeded units (started cases) first
        while ready and len(futures) < window:
            u, seed = ready.pop(0)
            futures[case_task.submit(u.name, u.case, u.method, str(u.out), u.config, u.key, seed)] = u

    submit_some()
    art = _progress_artifact(done_before, total)
    with tqdm(total=total, initial=done_before, desc="sweep", unit="run", disable=not progress) as bar:
        n = 0
        while futures:
            fut = next(as_completed(list(futures)))
            u = futures.pop(fut)
            try:  # the final state travels with the Dask future (the API's copy may lag behind)
                value = fut.result(raise_on_failure=False)
            except (Exception, asyncio.CancelledError) as exc:  # a lost future (KilledWorker, cancelled) raises here
                value = exc
            rows[u.name] = value if isinstance(value, dict) else _failed_row(u, value)
            ready.extend((d, str(u.out)) for d in waiting.pop(u.name, []))  # done or failed: its store seeds them
            submit_some()
            n += 1
            bar.update(1)
            bar.set_postfix_str(f"{u.name} {rows[u.name]['status']}")
            _progress_artifact(done_before + n, total, art)
    return rows


def _failed_row(u: Unit, value) -> dict:
    err = (f"{type(value).__name__}: {_one_line(value)}" if isinstance(value, BaseException)
           else f"no result ({type(value).__name__})")
    row = case_row(u.case.id, u.method, "failed", error=err)
    _write_marker(u, row)
    return row


@flow(name="sweep-cases-in-turn", validate_parameters=False)
def _run_cases_in_turn(batch: str, progress: bool, done_before: int, total: int) -> dict:
    """Run the units of ``batch`` (:func:`_batch`) one at a time in this process (``case_task`` called directly: its retries
    apply), each case's pair tasks on this flow's Dask cluster (``runtime.dask_address``); a
    unit with a donor in ``seeds`` (that has ended by then: plan order puts donors first)
    starts from its store."""
    from tqdm import tqdm

    from consistentex.tasks.blocks import flow_scheduler_address

    units, seeds = _BATCHES[batch]
    address = flow_scheduler_address()
    if address is None:
        raise RuntimeError("_run_cases_in_turn needs a Dask task runner (texture_sweep gives it one)")
    rows: dict[str, dict] = {}
    art = _progress_artifact(done_before, total)
    with tqdm(total=total, initial=done_before, desc="sweep (in turn)", unit="run", disable=not progress) as bar:
        for n, u in enumerate(units, 1):
            cfg = json.loads(json.dumps(u.config))
            cfg.setdefault("runtime", {}).update(dask_address=address)   # where, not what: the key stays
            try:
                donor = seeds.get(u.name)
                rows[u.name] = case_task(u.name, u.case, u.method, str(u.out), cfg, u.key,
                                         str(donor.out) if donor is not None else None)
            except Exception as exc:  # after its retries: recorded, the others go on
                rows[u.name] = _failed_row(u, exc)
            bar.update(1)
            bar.set_postfix_str(f"{u.name} {rows[u.name]['status']}")
            _progress_artifact(done_before + n, total, art)
    return rows


def check_fanout(fanout: str) -> None:
    """Raise :class:`InputError` (one line) unless ``fanout`` is one of :data:`FANOUTS`."""
    if fanout not in FANOUTS:
        raise InputError(f"fanout must be one of {', '.join(FANOUTS)}, got {fanout!r}")


def in_turn(unit: Unit, fanout: str, workers: int, dask_address: str | None) -> bool:
    """Whether ``unit`` runs in turn with its pair tasks on the sweep's cluster (``fanout``,
    module doc) rather than beside the other cases."""
    check_fanout(fanout)
    if fanout != "pairs" or unit.config is None or dask_address is None and int(workers) <= 1:
        return False   # bad input fails in the plan; one worker: everything runs in this process anyway
    cfg = unit.config
    return cfg.get("method") == "full" and bool(cfg.get("alternation", {}).get("align", True))


@flow(name="texture-sweep", validate_parameters=False)
def texture_sweep(manifest: str, out: str, methods: list[str] | None = None, sets: list[str] | None = None,
                  workers: int = 2, dask_address: str | None = None, progress: bool = False,
                  fanout: str = "cases") -> dict:
    """Texture every case of ``manifest`` with every method into ``out`` and summarize.

    Parameters
    ----------
    manifest : CSV or YAML manifest (:mod:`consistentex.manifest`)
    out : sweep folder (``<id>/<method>/`` per case and method, ``summary.csv``, ``summary.html``)
    methods : variant names (``average``, ``best-view``, ``mvs``, ``full``, ``full-no-select``,
        ``full-no-align``, ``full-1-iter``, ``full-3-iter``, ``full-residual``, or ``all``) for rows without a ``method`` cell;
        default ``full``
    sets : ``key=value`` config overrides applied to every case
    workers : local Dask cluster of this many one-thread workers (1: this process, no cluster)
    dask_address : an existing cluster's scheduler instead (``tcp://host:8786``)
    fanout : ``"cases"`` (cases side by side) or ``"pairs"`` (the ``full`` cases in turn, their
        pair tasks on the cluster; module doc)

    Cases run in Dask workers, which need a shared Prefect API server: run it inside
    :func:`consistentex.flows.runtime.ensure_prefect_server` or with ``PREFECT_API_URL`` set
    (:func:`run_sweep` does; a deployment's worker does). Returns ``{"rows", "table", "counts"}``.
    Raises :class:`InputError` for a bad manifest (before anything runs).
    """
    from consistentex.tasks.store import run_lock

    check_fanout(fanout)
    cases = load_manifest(manifest)
    out_dir = Path(out)
    units = plan(cases, out_dir, methods, sets)
    with run_lock(out_dir):
        atomic_write(out_dir / "sweep.json", sweep_record(manifest, methods, sets, units))
        rows, failed, todo = sort_units(units)
        for u in failed:
            _write_marker(u, rows[u.name])
        if todo:
            turn, side = [], []
            for u in todo:
                (turn if in_turn(u, fanout, workers, dask_address) else side).append(u)
            done_before = len(units) - len(todo)
            seeds = donors(units)
            donor_names = {d.name for d in seeds.values()}
            case_order: dict[str, int] = {}
            for k, u in enumerate(units):
                case_order.setdefault(u.case.id, k)
            turn.sort(key=lambda u: (case_order[u.case.id], u.name not in donor_names))  # a case's donor first
            if turn:  # first: the cases side by side start from their stores
                sub = _run_cases_in_turn.with_options(task_runner=_runner(workers, dask_address))
                with _batch(turn, seeds) as batch:
                    rows.update(sub(batch, progress, done_before, len(units)))
            if side:
                sub = _run_cases.with_options(task_runner=_runner(workers, dask_address))
                with _batch(side, seeds) as batch:
                    rows.update(sub(batch, progress, done_before + len(turn), len(units), workers))
        else:
            _progress_artifact(len(units), len(units))
        ordered = label_rows(units, [rows[u.name] for u in units])
        table = write_summaries(out_dir, manifest, ordered, ran=len(todo))
        try:
            from prefect.artifacts import create_table_artifact

            create_table_artifact(table_records(table), key="sweep-summary",
                                  description=f"texture_sweep of {Path(manifest).name}: mean ± std per method")
        except Exception:
            pass
    counts = {s: sum(r["status"] == s for r in ordered) for s in ("done", "failed")}
    return {"rows": ordered, "table": table, "counts": counts, "ran": len(todo)}


def run_sweep(manifest: str, out: str, methods: list[str] | None = None, sets: list[str] | None = None,
              workers: int = 2, dask_address: str | None = None, progress: bool = False,
              fanout: str = "cases") -> dict:
    """:func:`texture_sweep`, inside a loopback Prefect server when its cases run on Dask workers
    and no ``PREFECT_API_URL`` is configured."""
    from contextlib import nullcontext

    from consistentex.flows.runtime import ensure_prefect_server

    dask = dask_address is not None or int(workers) > 1
    with ensure_prefect_server() if dask else nullcontext():
        return texture_sweep(manifest, out, methods, sets, workers, dask_address, progress, fanout)
