"""Sweep manifests: one texturing case per row, parsed and checked before anything runs.

A manifest is a CSV file (header row) or a YAML list of mappings with these keys:

``id`` (required)
    The case's name and its output folder ``DIR/<id>/``: letters, digits, ``.``, ``_``, ``-``
    (at most 100, starting with a letter or digit), unique in the manifest.
``mesh`` (required)
    The mesh file.
``views`` | ``synthetic``
    Exactly one: a nerfstudio ``transforms.json`` of views made elsewhere, or ``synthetic``
    true (the embedded generator, with ground truth).
``texture`` (optional, synthetic cases only)
    Ground-truth image applied through the mesh's UVs.
``seed`` (optional)
    The run's ``seed`` (a non-negative integer).
``method`` (optional)
    Variants to run for this case (names of :data:`VARIANTS`, separated by spaces, commas or
    ``;``, or a YAML list); empty = the sweep's ``--method`` list.
``flags`` (optional)
    Config overrides for this case: ``key.sub=value`` tokens (``--set`` form) and the CLI
    switches ``--select``, ``--no-select``, ``--no-align``, ``--iterations=N``, ``--up=AXIS``,
    ``--allow-missing-texture``, separated by spaces or ``;`` (or a YAML list).

Paths are absolute (``/data/meshes/a.obj``, ``~/meshes/a.obj``) or relative to the manifest's
folder (``meshes/a.obj``, ``../shared/a.obj``), normalized on the text without following
symbolic links.

What is checked here (structure, names, paths, flag syntax) refuses the whole manifest with one
line naming the file, the row and the case. What needs the files (a missing or corrupt mesh, a
bad ``transforms.json``, a config value out of range) is left to the case itself, which then fails
alone in the sweep.

Pure: no Prefect, no Dask; reads only the manifest file.
"""

from __future__ import annotations

import csv
import os
import re
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError
from .presets import PAPER_TABLE, SWITCHES, VARIANTS, iterations_override  # noqa: F401  (VARIANTS, PAPER_TABLE: public here too)

COLUMNS = ("id", "mesh", "views", "synthetic", "texture", "seed", "method", "flags")
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
_TRUE = {"1", "true", "yes", "y", "on"}
_FALSE = {"", "0", "false", "no", "n", "off"}
_SWITCHES = SWITCHES


@dataclass(frozen=True)
class Case:
    """One row of a manifest, its paths resolved against the manifest's folder.

    Attributes
    ----------
    id : the case's name (its output folder)
    mesh : absolute path of the mesh file (not checked to exist)
    views : absolute path of a ``transforms.json``, or None for synthetic views
    texture : absolute path of the ground-truth image, or None
    seed : the run's seed, or None (the config's default)
    methods : this row's variants, or None (the sweep's)
    overrides : config overrides (``key.sub=value``) from ``flags`` and ``seed``, in order
    row : 1-based data row in the manifest (for messages)
    """

    id: str
    mesh: Path
    views: Path | None = None
    texture: Path | None = None
    seed: int | None = None
    methods: tuple[str, ...] | None = None
    overrides: tuple[str, ...] = ()
    row: int = 0

    @property
    def synthetic(self) -> bool:
        return self.views is None


def variant_config(name: str) -> tuple[str, tuple[str, ...]]:
    """``(method, overrides)`` of the variant ``name``. Raises :class:`InputError` for an unknown name."""
    try:
        return VARIANTS[name]
    except KeyError:
        raise InputError(f"unknown method {name!r}; expected one of {', '.join(VARIANTS)} (or 'all')") from None


def parse_methods(names) -> tuple[str, ...]:
    """Variant names from a string (``"mvs full"``, ``"mvs,full"``), a list, or ``all``; checked,
    duplicates dropped, order kept."""
    if isinstance(names, str):
        names = re.split(r"[\s,;]+", names.strip())
    out: list[str] = []
    for n in names or ():
        n = str(n).strip()
        if not n:
            continue
        for v in PAPER_TABLE if n == "all" else (n,):
            variant_config(v)
            if v not in out:
                out.append(v)
    return tuple(out)


def case_overrides(case: Case, variant: str) -> tuple[str, list[str]]:
    """``(method, overrides)`` of ``case`` run as ``variant``: the variant's overrides first, then
    the case's own (its ``flags`` and ``seed``), so that a row can refine a variant."""
    method, extra = variant_config(variant)
    return method, [*extra, *case.overrides]


def parse_flags(flags, where: str = "flags") -> tuple[str, ...]:
    """Config overrides from a ``flags`` cell (string or list of tokens). Raises :class:`InputError`."""
    tokens = re.split(r"[\s;]+", flags.strip()) if isinstance(flags, str) else [str(t).strip() for t in flags or ()]
    out = []
    for tok in tokens:
        if not tok:
            continue
        if tok in _SWITCHES:
            out.append(_SWITCHES[tok])
        elif tok.startswith("--iterations="):
            n = tok.split("=", 1)[1]
            if not n.isdigit() or int(n) < 1:
                raise InputError(f"{where}: {tok!r} needs a positive integer, e.g. --iterations=2")
            out.append(iterations_override(int(n)))
        elif tok.startswith("--up="):
            u = tok.split("=", 1)[1].strip().lower()
            u = u if u[:1] in "+-" else f"+{u}"
            if u not in ("+x", "-x", "+y", "-y", "+z", "-z"):
                raise InputError(f"{where}: {tok!r} is not an axis; expected x, y, z, -x, -y or -z")
            out.append(f"rig.up={u}")
        elif tok.startswith("-"):
            raise InputError(f"{where}: unknown switch {tok!r}; expected key.sub=value or one of "
                             f"{', '.join(sorted(_SWITCHES))}, --iterations=N, --up=AXIS")
        elif "=" not in tok or not tok.split("=", 1)[0].strip():
            raise InputError(f"{where}: {tok!r} must look like key.sub=value")
        else:
            out.append(tok)
    return tuple(out)


def case_path(base: Path, text: str, where: str) -> Path:
    """The file a manifest cell names: an absolute path (``~`` expanded) as it is, a relative one
    against the manifest's folder ``base``; normalized lexically. Raises :class:`InputError` for
    an empty cell. Whether the file exists is the case's to find out (it then fails alone)."""
    t = text.strip()
    if not t:
        raise InputError(f"{where}: empty path")
    p = Path(os.path.expanduser(t))
    return Path(os.path.normpath(p if p.is_absolute() else base / p))


def _bool(v, where: str) -> bool:
    if isinstance(v, bool):
        return v
    s = "" if v is None else str(v).strip().lower()
    if s in _TRUE:
        return True
    if s in _FALSE:
        return False
    raise InputError(f"{where}: synthetic must be true or false, got {v!r}")


def _rows(path: Path) -> list[dict]:
    suffix = path.suffix.lower()
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"manifest {path} is not UTF-8 text; expected a CSV or YAML file") from None
    if suffix in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise InputError(f"manifest {path} is not valid YAML: {str(exc).splitlines()[0]}") from None
        if isinstance(data, dict) and isinstance(data.get("cases"), list):
            data = data["cases"]
        if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
            raise InputError(f"manifest {path} must hold a list of mappings (one case each), got {type(data).__name__}")
        return [{str(k).strip().lower(): v for k, v in r.items()} for r in data]
    if suffix != ".csv":
        raise InputError(f"manifest {path}: unknown format {suffix or '(no suffix)'!r}; expected .csv, .yaml or .yml")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    reader = csv.DictReader(lines)
    if not reader.fieldnames:
        return []
    fields = [(f or "").strip().lower() for f in reader.fieldnames]
    unknown = [f for f in fields if f not in COLUMNS]
    if unknown:
        raise InputError(f"manifest {path}: unknown column {unknown[0]!r}; expected columns {', '.join(COLUMNS)}")
    rows = []
    for r in reader:
        if None in r:
            raise InputError(f"manifest {path} row {len(rows) + 1}: more cells than the {len(fields)} columns")
        rows.append({f: (v.strip() if isinstance(v, str) else v) for f, v in zip(fields, r.values())})
    return rows


def load_manifest(path: str | os.PathLike) -> list[Case]:
    """Parse and check a sweep manifest (CSV or YAML list; see the module docstring).

    Returns the cases in file order. Raises :class:`InputError` (one line: file, row, case and
    what was expected) for a missing or malformed file, a missing column, a bad or duplicate id,
    an empty path, both or neither of ``views`` and ``synthetic``,
    ``texture`` with ``views``, a bad seed, an unknown method or a malformed flag.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"manifest not found: {p}" if not p.exists() else f"manifest {p} is not a file")
    base = p.resolve().parent
    rows = _rows(p)
    if not rows:
        raise InputError(f"manifest {p} has no cases; expected a header (id,mesh,synthetic,...) and one row per case")
    cases: list[Case] = []
    seen: dict[str, int] = {}
    for n, r in enumerate(rows, 1):
        unknown = [k for k in r if k not in COLUMNS]
        cid = r.get("id")
        cid = "" if cid is None else str(cid).strip()
        where = f"manifest {p} row {n}" + (f" (case {cid!r})" if cid else "")
        if unknown:
            raise InputError(f"{where}: unknown key {unknown[0]!r}; expected {', '.join(COLUMNS)}")
        if not _ID.match(cid):
            raise InputError(f"{where}: id {cid!r} must be 1-100 letters, digits, '.', '_' or '-' (starting with a letter or digit)")
        if cid in seen:
            raise InputError(f"{where}: id {cid!r} is already used by row {seen[cid]}; ids name output folders and must be unique")
        seen[cid] = n
        mesh = r.get("mesh")
        if mesh is None or not str(mesh).strip():
            raise InputError(f"{where}: no mesh; every case needs a mesh path")
        mesh_p = case_path(base, str(mesh), f"{where}: mesh")
        views = r.get("views")
        views = None if views is None or not str(views).strip() else str(views)
        synthetic = _bool(r.get("synthetic"), where)
        if views is not None and synthetic:
            raise InputError(f"{where}: give either views (a transforms.json) or synthetic=true, not both")
        if views is None and not synthetic:
            raise InputError(f"{where}: give views (a transforms.json) or synthetic=true")
        views_p = case_path(base, views, f"{where}: views") if views is not None else None
        tex = r.get("texture")
        tex = None if tex is None or not str(tex).strip() else str(tex)
        if tex is not None and views is not None:
            raise InputError(f"{where}: texture goes with synthetic=true (it is the synthetic ground truth), not with views")
        tex_p = case_path(base, tex, f"{where}: texture") if tex is not None else None
        seed = r.get("seed")
        seed_v = None
        if seed is not None and str(seed).strip() != "":
            s = str(seed).strip()
            if isinstance(seed, bool) or not s.isdigit():
                raise InputError(f"{where}: seed must be a non-negative integer, got {seed!r}")
            seed_v = int(s)
        try:
            methods = parse_methods(r.get("method")) or None
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        overrides = parse_flags(r.get("flags") or "", f"{where}: flags")
        if seed_v is not None:
            overrides = (*overrides, f"seed={seed_v}")
        cases.append(Case(cid, mesh_p, views_p, tex_p, seed_v, methods, overrides, n))
    return cases


def write_manifest_csv(path: str | os.PathLike, rows: list[dict]) -> Path:
    """Write ``rows`` (mappings of :data:`COLUMNS`; lists joined by spaces) as a manifest CSV,
    atomically. Returns the path."""
    from .fileio import atomic_write
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (" ".join(map(str, r[k])) if isinstance(r.get(k), (list, tuple)) else
                        ("true" if r.get(k) is True else "" if r.get(k) in (None, False) else r.get(k)))
                    for k in COLUMNS})
    atomic_write(Path(path), buf.getvalue())
    return Path(path)
