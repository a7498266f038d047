"""The plan of a sweep, without Prefect: its units (case x method), their keys and markers, and
the summary of a sweep whose every unit is finished, so that a rerun with nothing to do answers
in seconds, before Prefect, a server or a cluster starts (:func:`summarize_if_finished`).
:mod:`consistentex.flows.sweep` runs the rest.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from consistentex import __version__
from consistentex.errors import ConsistentexError
from consistentex.fileio import atomic_write
from consistentex.manifest import Case, case_overrides, load_manifest, parse_methods
from consistentex.sweep_summary import (
    case_row,
    method_table,
    write_paired_csv,
    write_summary_csv,
    write_summary_html,
)

CASE_FILE = "case.json"
#: Methods of a sweep when neither ``--method`` nor the manifest's ``method`` column name any.
DEFAULT_METHODS = ("full",)
#: texture_sweep's ways of spreading a sweep over the cluster (:mod:`consistentex.flows.sweep`).
FANOUTS = ("cases", "pairs")


@dataclass(frozen=True)
class Unit:
    """One case run with one method: where it goes and its resolved config (or why it has none)."""

    case: Case
    method: str  # variant name (consistentex.manifest.VARIANTS)
    out: Path
    config: dict | None
    key: str
    error: str | None = None  # a config that does not validate: the case fails without running

    @property
    def name(self) -> str:
        return f"{self.case.id}/{self.method}"


def unit_key(case: Case, config: dict | None) -> str:
    """What a finished case's result depends on: its resolved config, its input files' paths and
    sizes and times, and the package version."""
    from consistentex.tasks.store import config_hash

    files = {}
    for name in ("mesh", "views", "texture"):
        p = getattr(case, name)
        if p is not None:
            try:
                st = os.stat(p)
                files[name] = [str(p), st.st_size, st.st_mtime_ns]
            except OSError:
                files[name] = [str(p), None, None]
    return config_hash({"config": config, "files": files, "version": __version__})


def plan(cases: list[Case], out: str | Path, methods=None, sets=None) -> list[Unit]:
    """Every (case, method) of the sweep, in manifest order then method order.

    ``methods``: variant names for the rows without a ``method`` cell (default ``full``);
    ``sets``: ``key=value`` overrides for every case, before the variant's and the row's own.
    Pair tasks run in the case's own worker (``runtime.workers=1``, no address)."""
    from consistentex.config import load_config

    methods = parse_methods(methods or ()) or DEFAULT_METHODS
    units = []
    for case in cases:
        for v in case.methods or methods:
            method, overrides = case_overrides(case, v)
            out_dir = Path(out) / case.id / v
            try:
                cfg = load_config(None, [*(sets or ()), *overrides, "runtime.workers=1", "runtime.dask_address=null"],
                                  method=method).model_dump(mode="json")
                err = None
            except ConsistentexError as exc:
                cfg, err = None, f"{type(exc).__name__}: {_one_line(exc)}"
            units.append(Unit(case, v, out_dir, cfg, unit_key(case, cfg), err))
    return units


def _one_line(exc: BaseException) -> str:
    s = str(exc).strip().splitlines()
    return s[0] if s else type(exc).__name__


def read_marker(unit: Unit, status: str = "done") -> dict | None:
    """The unit's ``case.json`` when it says ``status`` for this key (and, for done, the run's
    outputs are there). A sweep reads only done markers: failed units run again."""
    p = unit.out / CASE_FILE
    try:
        m = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    if m.get("status") != status or m.get("key") != unit.key or "row" not in m:
        return None
    if status != "done":
        return m
    if not all((unit.out / f).is_file() for f in ("metrics.json", "report.html")):
        return None
    return m


def _write_marker(unit: Unit, row: dict) -> None:
    unit.out.mkdir(parents=True, exist_ok=True)
    atomic_write(unit.out / CASE_FILE, json.dumps({"status": row["status"], "key": unit.key, "row": row}, indent=2))


def sort_units(units: list[Unit]) -> tuple[dict, list[Unit], list[Unit]]:
    """``(rows, failed, todo)``: the summary rows already known (``{unit.name: row}``: finished
    units from their markers, and units whose config does not validate as failed rows), those
    failed units (their markers are not written yet), and the units still to run."""
    rows, failed, todo = {}, [], []
    for u in units:
        marker = read_marker(u)
        if marker is not None:
            rows[u.name] = marker["row"]
        elif u.error is not None:
            rows[u.name] = case_row(u.case.id, u.method, "failed", error=u.error)
            failed.append(u)
        else:
            todo.append(u)
    return rows, failed, todo


def donors(units: list[Unit]) -> dict[str, Unit]:
    """``{unit.name: donor}``: for each case, the unit whose finished run store the case's other
    methods start from (:func:`seed_run`), its ``full`` run when it has one (else its first unit
    of method 'full'); cases without one have no donor. A seeded run computes only the stages
    whose config or inputs differ from the donor's (the store's markers decide, as for any rerun
    into one folder with another config), so ``full --iterations 1`` reuses the whole first
    iteration of ``full``, and the baselines and ablations its cameras, renders and views."""
    by_case: dict[str, list[Unit]] = {}
    for u in units:
        by_case.setdefault(u.case.id, []).append(u)
    out = {}
    for group in by_case.values():
        full = [u for u in group if u.config is not None and u.config.get("method") == "full"]
        if not full:
            continue
        donor = next((u for u in full if u.method == "full"), full[0])
        out.update({u.name: donor for u in group if u is not donor and u.config is not None})
    return out


#: What :func:`seed_run` copies from a donor's run folder: the run store, and the views' cameras
#: file that the views stage writes beside it (its output: without it the stage counts as not done).
SEEDED = ("candidates", "run.zarr")


def seed_run(donor: Path, out: Path) -> bool:
    """Start the run folder ``out`` from the finished run folder ``donor`` of the same case: copy its
    store (and :data:`SEEDED`) unless ``out`` has a store already (a run that stopped half-way
    resumes from its own). Each is copied under a temporary name, then renamed: nothing is half
    there after a crash. Returns whether it copied."""
    import shutil

    if (out / "run.zarr").exists() or not (donor / "run.zarr").is_dir():
        return False
    out.mkdir(parents=True, exist_ok=True)
    for name in SEEDED:            # the store last: its presence says the seeding is complete
        src, dst = donor / name, out / name
        if not src.exists() or dst.exists():
            continue
        tmp = out / f".{name}.seeding"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src, tmp)
        os.replace(tmp, dst)
    return True


def sweep_record(manifest: str, methods, sets, units: list[Unit]) -> str:
    """``sweep.json``: what was asked (manifest, methods, overrides, version) and the plan."""
    return json.dumps({
        "manifest": str(Path(manifest).resolve()), "methods": list(parse_methods(methods or ()) or DEFAULT_METHODS),
        "sets": list(sets or ()), "version": __version__,
        "runs": [{"case": u.case.id, "method": u.method, "out": str(u.out), "key": u.key} for u in units]},
        indent=2)


def inconsistency(unit: Unit) -> dict:
    """The ``kind`` and ``severity`` columns of the unit's row, from its resolved config
    (:func:`consistentex.evalset.inconsistency_of`; ``imported`` for views made elsewhere, empty
    when the config does not validate)."""
    from consistentex.evalset import inconsistency_of

    if unit.case.views is not None:
        return {"kind": "imported", "severity": ""}
    if unit.config is None:
        return {"kind": "", "severity": ""}
    kind, severity = inconsistency_of(unit.config.get("perturb", {}))
    return {"kind": kind, "severity": severity}


def label_rows(units: list[Unit], rows: list[dict]) -> list[dict]:
    """``rows`` (one per unit, in the same order) with their units' :func:`inconsistency`: known at
    summary time, so markers written before these columns existed need no rerun."""
    return [{**r, **inconsistency(u)} for u, r in zip(units, rows)]


def write_summaries(out_dir: Path, manifest: str, rows: list[dict], ran: int, unfinished: int = 0) -> dict:
    """``summary.csv``, ``paired.csv`` and ``summary.html`` of the sweep's rows (in plan order);
    ``unfinished``: runs of the sweep not among ``rows`` (a summary of a sweep still running, or
    stopped, says so). Returns the per-method table."""
    write_summary_csv(out_dir / "summary.csv", rows)
    write_paired_csv(out_dir / "paired.csv", rows)
    note = f"{ran} run now, {len(rows) - ran} finished before."
    if unfinished:
        note = f"A partial summary: {len(rows)} runs finished, {unfinished} not (yet)."
    write_summary_html(out_dir / "summary.html", rows, title=f"consistentex sweep: {Path(manifest).name}", note=note)
    return method_table(rows)


def _finished(units: list[Unit], partial: bool) -> tuple[dict, list[Unit]]:
    """``(rows, todo)`` of :func:`sort_units`; ``partial``: units whose last run failed (their
    failed marker) are rows too, not left to do."""
    known, _, todo = sort_units(units)
    if partial:
        for u in list(todo):
            if (m := read_marker(u, "failed")) is not None:
                known[u.name] = m["row"]
                todo.remove(u)
    return known, todo


def summarize_if_finished(manifest: str, out: str, methods=None, sets=None, cases: list[Case] | None = None,
                          partial: bool = False) -> dict | None:
    """When every unit of the sweep is finished already (done, or failed for a config that does
    not validate), write its summaries again and return what :func:`texture_sweep` would
    (``{"rows", "table", "counts", "ran": 0, "unfinished": 0}``); else None and nothing written.
    Call it under the sweep folder's lock. ``partial``: summarize the units finished so far
    whatever is left (``unfinished`` counts the rest; ``sweep.json`` is left as it is), which is
    safe beside a sweep still running (markers and summaries are written atomically); there a
    unit whose last run failed counts as failed, not as unfinished (also one a running sweep
    is retrying now), and with no unit finished nothing is written (``rows`` empty)."""
    out_dir = Path(out)
    units = plan(cases if cases is not None else load_manifest(manifest), out_dir, methods, sets)
    for attempt in range(2):
        known, todo = _finished(units, partial)
        if todo and not partial:
            return None
        finished = [u for u in units if u.name in known]
        rows = label_rows(finished, [known[u.name] for u in finished])
        if partial and not finished:  # other methods or sets than the sweep's: keep its summaries
            table = {}
            break
        out_dir.mkdir(parents=True, exist_ok=True)
        if not partial:
            atomic_write(out_dir / "sweep.json", sweep_record(manifest, methods, sets, units))
        table = write_summaries(out_dir, manifest, rows, ran=0, unfinished=len(todo))
        # a sweep that finished while this read its markers wrote its whole summary: write it again
        if not todo or attempt or _finished(units, partial)[1]:
            break
    counts = {s: sum(r["status"] == s for r in rows) for s in ("done", "failed")}
    return {"rows": rows, "table": table, "counts": counts, "ran": 0, "unfinished": len(todo)}
