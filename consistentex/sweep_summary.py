"""The results of a sweep: one row per case and method, the per-method table, the paired table
(95 % t-intervals, differences to ``full`` per case, per kind of inconsistency), ``summary.csv``,
``paired.csv`` and ``summary.html``.

Pure: rows are plain dicts (strict JSON values); no Prefect, no Dask. ``summary.html`` is one
self-contained file (inline SVG plots, no scripts) linking to each case's ``report.html``.
"""

from __future__ import annotations

import csv
import html
import io
import math
from pathlib import Path

from .fileio import atomic_write
from .manifest import PAPER_TABLE

#: Columns of ``summary.csv``, in order. ``seam_error`` is the mean colour jump across label
#: boundaries in held-out renders (:func:`consistentex.metrics.seam_error`, ``seam``), in sRGB
#: units of 0-255; ``seconds`` the case's wall time in its worker; ``peak_rss_mb`` the worker
#: process's peak resident memory during the case (Linux: VmHWM, reset at the case's start);
#: ``consensus_psnr`` what the views' common illumination and drift leave of the truth
#: (:mod:`consistentex.consensus`; synthetic cases with either), the PSNR to hold ``psnr`` against;
#: ``kind`` and ``severity`` the case's inconsistency (:func:`consistentex.evalset.inconsistency_of`:
#: ``content`` / ``0.6``, ``all`` / ``0.9/0.25/3``, ``none``; ``imported`` for views made elsewhere).
ROW_FIELDS = ("case", "method", "status", "error", "psnr", "ssim", "seam_error", "coverage", "seconds",
              "peak_rss_mb", "attempts", "report", "consensus_psnr", "kind", "severity")
#: Columns that depend only on the inputs (bit for bit on the CPU): what two sweeps of one manifest
#: must agree on, however they were interrupted.
DETERMINISTIC_FIELDS = ("case", "method", "status", "error", "psnr", "ssim", "seam_error", "coverage", "report",
                        "consensus_psnr", "kind", "severity")
QUALITY = (("psnr", "PSNR (dB)", "{:.2f}", True), ("ssim", "SSIM", "{:.4f}", True),
           ("seam_error", "seam error", "{:.2f}", False), ("coverage", "coverage", "{:.3f}", True),
           ("seconds", "seconds", "{:.1f}", False), ("peak_rss_mb", "peak RSS (MB)", "{:.0f}", False),
           ("consensus_psnr", "consensus PSNR (dB)", "{:.2f}", True))
#: The numeric columns of ``summary.csv`` (read back as float): the quality columns.
_FLOAT_FIELDS = frozenset(k for k, *_ in QUALITY)
#: How the paper's table names each variant.
LABELS = {"average": "Average (baseline)", "best-view": "Best view (baseline)", "mvs": "MVS-Texturing (baseline)",
          "full": "Ours (full)", "full-no-select": "Ours w/o view selection", "full-no-align": "Ours w/o alignment",
          "full-1-iter": "Ours, 1 iteration (no alternation)", "full-residual": "Ours, residual alternation",
          "full-3-iter": "Ours, 3 iterations (the paper's alternation)"}


def case_row(case: str, method: str, status: str, error: str | None = None, metrics: dict | None = None,
             seconds: float | None = None, peak_rss_mb: float | None = None, attempts: int | None = None,
             report: str | None = None, kind: str = "", severity: str = "") -> dict:
    """One row of ``summary.csv`` from a case's ``metrics.json`` dict (None where undefined)."""
    m = metrics or {}
    seam = m.get("seam_error")
    seam = seam.get("seam") if isinstance(seam, dict) else seam
    return {"case": case, "method": method, "status": status, "error": error or "",
            "psnr": _num(m.get("psnr")), "ssim": _num(m.get("ssim")), "seam_error": _num(seam),
            "coverage": _num(m.get("coverage")), "seconds": _num(seconds, 3), "peak_rss_mb": _num(peak_rss_mb, 1),
            "attempts": attempts, "report": report or "", "consensus_psnr": _num(m.get("consensus_psnr")),
            "kind": kind, "severity": severity}


def _num(v, digits: int | None = None):
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(f):
        return None
    return round(f, digits) if digits is not None else f


def write_summary_csv(path: str | Path, rows: list[dict]) -> Path:
    """``summary.csv``: :data:`ROW_FIELDS`, one row per case and method, empty cells where
    undefined; floats as Python's shortest round-trip repr (so equal values read back equal)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(ROW_FIELDS), lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in ROW_FIELDS})
    return atomic_write(Path(path), buf.getvalue())


def read_summary_csv(path: str | Path) -> list[dict]:
    """The rows of a ``summary.csv`` (numbers as float, ``attempts`` as int, empty as None)."""
    out = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            row = {}
            for k in ROW_FIELDS:
                v = r.get(k, "")
                if k in _FLOAT_FIELDS:
                    row[k] = float(v) if v != "" else None
                elif k == "attempts":
                    row[k] = int(v) if v != "" else None
                else:
                    row[k] = v
            out.append(row)
    return out


def _stats(values: list[float]) -> dict:
    v = [x for x in values if x is not None]
    if not v:
        return {"mean": None, "std": None, "min": None, "max": None}
    mean = sum(v) / len(v)
    std = math.sqrt(sum((x - mean) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
    return {"mean": mean, "std": std, "min": min(v), "max": max(v)}


def method_table(rows: list[dict]) -> list[dict]:
    """Per method (paper-table order, then any other): cases, done, failed, and mean / sample std /
    min / max of every :data:`QUALITY` column over the done cases. Means over the cases every
    method finished (``*_common``) make methods comparable when some failed."""
    methods = _methods(rows)
    done = [r for r in rows if r["status"] == "done"]
    common = set.intersection(*[{r["case"] for r in done if r["method"] == m} for m in methods]) if methods else set()
    out = []
    for m in methods:
        mine = [r for r in rows if r["method"] == m]
        ok = [r for r in mine if r["status"] == "done"]
        entry = {"method": m, "label": LABELS.get(m, m), "cases": len(mine), "done": len(ok),
                 "failed": sum(r["status"] == "failed" for r in mine), "common_cases": len(common)}
        for k, *_ in QUALITY:
            entry[k] = _stats([r[k] for r in ok])
            entry[f"{k}_common"] = _stats([r[k] for r in ok if r["case"] in common])["mean"]
        out.append(entry)
    return out


def table_records(table: list[dict]) -> list[dict]:
    """:func:`method_table` flattened for a Prefect table artifact (strings, ``mean ± std``)."""
    recs = []
    for e in table:
        rec = {"method": e["label"], "done": f"{e['done']}/{e['cases']}", "failed": e["failed"]}
        for k, name, fmt, _ in QUALITY:
            s = e[k]
            rec[name] = "n/a" if s["mean"] is None else f"{fmt.format(s['mean'])} ± {fmt.format(s['std'])}"
        recs.append(rec)
    return recs


# --- confidence intervals and paired differences ---------------------------------------------

#: The reference of the paired differences.
REFERENCE = "full"
#: Metrics of the paired table: (column, name, format); differences to the reference for the
#: first two (higher is better).
PAIRED_METRICS = (("psnr", "PSNR (dB)", "{:.2f}"), ("ssim", "SSIM", "{:.4f}"),
                  ("consensus_psnr", "consensus PSNR (dB)", "{:.2f}"))
#: Differences smaller than this count as ties (half the table's last digit).
TIES = {"psnr": 0.005, "ssim": 0.00005}
#: Kinds in table order (:func:`consistentex.evalset.inconsistency_of`); others after, sorted.
KIND_ORDER = ("content", "illumination", "drift", "all", "none", "imported")
#: Columns of ``paired.csv``: one row per group (``kind``, ``severity``; ``*`` for every case),
#: method and metric; the ``diff_*`` columns the method minus :data:`REFERENCE` over the cases both
#: finished (empty for the reference itself, for ``consensus_psnr`` and without a reference).
PAIRED_FIELDS = ("kind", "severity", "method", "metric", "n", "mean", "std", "ci_low", "ci_high", "pairs",
                 "diff_mean", "diff_std", "diff_ci_low", "diff_ci_high", "diff_p", "wins", "losses", "ties",
                 "significant")


def t_interval(values, level: float = 0.95) -> dict:
    """Mean, sample standard deviation and two-sided ``level`` t-interval of the mean of ``values``
    (None dropped): ``{"n", "mean", "std", "ci_low", "ci_high"}``; std and interval None under 2."""
    v = [float(x) for x in values if x is not None]
    out = {"n": len(v), "mean": None, "std": None, "ci_low": None, "ci_high": None}
    if not v:
        return out
    out["mean"] = mean = math.fsum(v) / len(v)
    if len(v) > 1:
        from scipy.stats import t

        out["std"] = std = math.sqrt(math.fsum((x - mean) ** 2 for x in v) / (len(v) - 1))
        half = float(t.ppf(0.5 + level / 2, len(v) - 1)) * std / math.sqrt(len(v))
        out["ci_low"], out["ci_high"] = mean - half, mean + half
    return out


def paired_difference(values: dict, reference: dict, tie: float = 0.0, level: float = 0.95) -> dict:
    """``values[c] - reference[c]`` over the cases ``c`` that both have (not None): their
    :func:`t_interval` (``pairs``, not ``n``), the two-sided paired t-test's ``p`` (None under 2
    pairs or with no spread), ``wins`` / ``losses`` / ``ties`` (``|difference| <= tie``) and
    ``significant`` (the interval excludes 0; None without an interval)."""
    d = [values[c] - reference[c] for c in values
         if values[c] is not None and reference.get(c) is not None]
    out = t_interval(d, level)
    out["pairs"] = out.pop("n")
    out["wins"] = sum(x > tie for x in d)
    out["losses"] = sum(x < -tie for x in d)
    out["ties"] = len(d) - out["wins"] - out["losses"]
    out["p"] = None
    if out["std"]:
        from scipy.stats import t

        stat = out["mean"] / (out["std"] / math.sqrt(len(d)))
        out["p"] = float(2 * t.sf(abs(stat), len(d) - 1))
    out["significant"] = None if out["ci_low"] is None else bool(out["ci_low"] > 0 or out["ci_high"] < 0)
    return out


def _group_key(kind: str, severity: str):
    try:
        sev = (0, float(severity), "")
    except ValueError:
        sev = (1, 0.0, severity)
    k = KIND_ORDER.index(kind) if kind in KIND_ORDER else len(KIND_ORDER) + (kind == "")
    return (k, kind, sev)


def _methods(rows: list[dict]) -> list[str]:
    methods = [m for m in PAPER_TABLE if any(r["method"] == m for r in rows)]
    return methods + sorted({r["method"] for r in rows} - set(methods))


def paired_table(rows: list[dict], reference: str = REFERENCE, level: float = 0.95) -> list[dict]:
    """The paper's table with intervals: groups of cases (every case, then per ``kind`` and
    ``severity`` when rows have them), each ``{"kind", "severity", "cases", "methods"}`` (``*``:
    every case). A method's entry: ``method``, ``label``, ``runs``, ``done``, ``failed``, a
    :func:`t_interval` of every :data:`PAIRED_METRICS` column over its done cases, and ``diff``:
    per PSNR and SSIM its :func:`paired_difference` to ``reference`` (None for the reference
    itself or when the sweep has none)."""
    methods = _methods(rows)
    groups = [("*", "*")]

    def group(r):
        return (r.get("kind") or "", r.get("severity") or "")

    kinds = {group(r) for r in rows}
    if kinds != {("", "")}:
        groups += sorted(kinds, key=lambda g: _group_key(*g))
    out = []
    for kind, sev in groups:
        mine = rows if kind == "*" else [r for r in rows if group(r) == (kind, sev)]
        done = [r for r in mine if r["status"] == "done"]
        ref = {r["case"]: r for r in done if r["method"] == reference}
        entries = []
        for m in methods:
            runs = [r for r in mine if r["method"] == m]
            ok = [r for r in done if r["method"] == m]
            if not runs:
                continue
            e = {"method": m, "label": LABELS.get(m, m), "runs": len(runs), "done": len(ok),
                 "failed": sum(r["status"] == "failed" for r in runs), "diff": None}
            for k, *_ in PAIRED_METRICS:
                e[k] = t_interval([r.get(k) for r in ok], level)
            if ref and m != reference:
                e["diff"] = {k: paired_difference({r["case"]: r.get(k) for r in ok},
                                                  {c: r.get(k) for c, r in ref.items()}, TIES[k], level)
                             for k in TIES}
            entries.append(e)
        out.append({"kind": kind, "severity": sev, "cases": len({r["case"] for r in mine}), "methods": entries})
    return out


def paired_records(groups: list[dict]) -> list[dict]:
    """:func:`paired_table` flattened: the rows of ``paired.csv`` (:data:`PAIRED_FIELDS`)."""
    recs = []
    for g in groups:
        for e in g["methods"]:
            for k, *_ in PAIRED_METRICS:
                s = e[k]
                rec = {"kind": g["kind"], "severity": g["severity"], "method": e["method"], "metric": k,
                       **{f: s[f] for f in ("n", "mean", "std", "ci_low", "ci_high")}}
                d = (e["diff"] or {}).get(k)
                if d is not None:
                    rec.update(pairs=d["pairs"], wins=d["wins"], losses=d["losses"], ties=d["ties"],
                               significant=d["significant"],
                               **{f"diff_{f}": d[f] for f in ("mean", "std", "ci_low", "ci_high", "p")})
                recs.append(rec)
    return recs


def write_paired_csv(path: str | Path, rows: list[dict], reference: str = REFERENCE) -> Path:
    """``paired.csv``: :func:`paired_records` of ``rows`` (:data:`PAIRED_FIELDS`; empty cells where
    undefined, ``significant`` as true / false)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(PAIRED_FIELDS), lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in paired_records(paired_table(rows, reference)):
        w.writerow({k: ("" if r.get(k) is None else str(r[k]).lower() if isinstance(r.get(k), bool) else r[k])
                    for k in PAIRED_FIELDS})
    return atomic_write(Path(path), buf.getvalue())


# --- HTML -------------------------------------------------------------------------------------

_CSS = """body{font-family:sans-serif;margin:2em;max-width:1200px}table{border-collapse:collapse;margin:1em 0}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f3f3f3}td.l,th.l{text-align:left}
.best{font-weight:bold}.failed{color:#b00}svg{margin:0.5em 1em 1em 0;border:1px solid #ddd}
.sig{font-weight:bold}.up{color:#070;background:#eaf6ea}.down{color:#b00;background:#fbeaea}
tr.grp th{text-align:left;background:#e6ecf5}small{color:#555}"""
_COLORS = ("#4e79a7", "#f28e2b", "#e15759", "#76b7b2", "#59a14f", "#edc948", "#b07aa1", "#ff9da7", "#9c755f")


def _fmt(v, fmt):
    return "n/a" if v is None else fmt.format(v)


def _paper_table(table: list[dict]) -> str:
    cols = [q for q in QUALITY]
    head = "".join(f"<th>{html.escape(name)}</th>" for _, name, _, _ in cols)
    best = {}
    for k, _, _, higher in cols[:3]:
        vals = [e[k]["mean"] for e in table if e[k]["mean"] is not None]
        if vals:
            best[k] = max(vals) if higher else min(vals)
    body = []
    for e in table:
        cells = []
        for k, _, fmt, _ in cols:
            s = e[k]
            cls = ' class="best"' if k in best and s["mean"] == best[k] else ""
            txt = "n/a" if s["mean"] is None else f"{fmt.format(s['mean'])} ± {fmt.format(s['std'])}"
            cells.append(f"<td{cls}>{txt}</td>")
        body.append(f"<tr><td class=l>{html.escape(e['label'])}</td><td>{e['done']}/{e['cases']}</td>"
                    f"<td>{e['failed']}</td>{''.join(cells)}</tr>")
    return (f"<table><tr><th class=l>method</th><th>done</th><th>failed</th>{head}</tr>{''.join(body)}</table>"
            "<p>mean ± sample standard deviation over the cases each method finished; bold: best mean of "
            "PSNR, SSIM (higher is better) and seam error (lower is better).</p>")


def _group_label(g: dict) -> str:
    kind, sev = g["kind"], g["severity"]
    if kind == "*":
        text = "every kind"
    elif kind == "all":
        text = f"all three at once, severities {sev} (content/illumination/drift)"
    elif kind in ("none", "imported", ""):
        text = {"none": "no inconsistency", "imported": "views made elsewhere", "": "kind unknown"}[kind]
    else:
        text = f"{kind}, severit{'ies' if '/' in sev else 'y'} {sev}"
    return f"{text}: {g['cases']} case{'s' * (g['cases'] != 1)}"


def _ci_cell(s: dict, fmt: str, signed: bool = False) -> str:
    def f(v):
        if not signed:
            return fmt.format(v)
        text = fmt.replace("{:", "{:+").format(v)
        return text.replace("-", "+") if float(text) == 0 else text   # no -0.00

    n = s.get("n", s.get("pairs"))
    if s["mean"] is None:
        return "<td>n/a</td>"
    if s["ci_low"] is None:
        return f"<td>{f(s['mean'])} <small>({n} {'pair' if signed else 'case'}: no CI)</small></td>"
    return f"<td>{f(s['mean'])} <small>[{f(s['ci_low'])}, {f(s['ci_high'])}]</small></td>"


def _diff_cells(d: dict | None, fmt: str, is_ref: bool) -> str:
    if is_ref:
        return "<td>reference</td><td></td>"
    if d is None or not d["pairs"]:
        return "<td>n/a</td><td></td>"
    cell = _ci_cell(d, fmt, signed=True)
    if d["significant"]:
        up = d["mean"] > 0
        cell = cell.replace("<td>", f'<td class="sig {"up" if up else "down"}">', 1).replace(
            "</td>", " ▲</td>" if up else " ▼</td>")
    return f"{cell}<td>{d['wins']}/{d['losses']}/{d['ties']}</td>"


def _paired_html(rows: list[dict], reference: str = REFERENCE) -> str:
    """The paper's table: every case, then per kind and severity (:func:`paired_table`)."""
    groups = paired_table(rows, reference)
    has_ref = any(r["method"] == reference for r in rows)
    ref_name = html.escape(reference)
    head = "<tr><th class=l>method</th><th>done</th>"
    for k, name, _ in PAIRED_METRICS:
        head += f"<th>{html.escape(name)}</th>"
        if k in TIES and has_ref:
            head += f"<th>Δ {html.escape(name.split(' ')[0])} to {ref_name}</th><th>W/L/T</th>"
    head += "</tr>"
    ncol = 2 + len(PAIRED_METRICS) + (2 * len(TIES) if has_ref else 0)

    def body(g: dict) -> str:
        out = []
        for e in g["methods"]:
            cells = ""
            for k, _, fmt in PAIRED_METRICS:
                cells += _ci_cell(e[k], fmt)
                if k in TIES and has_ref:
                    cells += _diff_cells((e["diff"] or {}).get(k), fmt, e["method"] == reference)
            out.append(f"<tr><td class=l>{html.escape(e['label'])}</td><td>{e['done']}/{e['runs']}</td>{cells}</tr>")
        return "".join(out)

    every = f"<table>{head}{body(groups[0])}</table>"
    by_kind = ""
    if len(groups) > 1:
        by_kind = ("<h3>Per kind of inconsistency and severity</h3><table>" + head
                   + "".join(f'<tr class=grp><th colspan={ncol}>{html.escape(_group_label(g))}</th></tr>{body(g)}'
                             for g in groups[1:]) + "</table>")
    if has_ref:
        note = (f"Mean [95 % confidence interval of the mean: t-interval over the cases the method finished]. "
                f"Δ: the method minus {ref_name}, case by case, over the cases both finished (mean [95 % "
                f"paired t-interval]); W/L/T: cases where the method beat {ref_name}, lost to it, tied (within "
                f"{TIES['psnr']:g} dB, {TIES['ssim']:g} SSIM). Bold and ▲ / ▼: the interval excludes 0, the "
                f"method is better / worse than {ref_name} beyond the cases' spread. One case or pair: no "
                f"interval. Also in paired.csv.")
    else:
        note = (f"Mean [95 % t-interval over the cases the method finished]; no {ref_name} runs in this "
                f"sweep, so no paired differences. Also in paired.csv.")
    return f"<h3>{html.escape(_group_label(groups[0]))}</h3>{every}<p>{note}</p>{by_kind}"


def _strip_plot(rows: list[dict], key: str, title: str, methods: list[str], width: int = 560, height: int = 240) -> str:
    """Every done case's ``key`` per method (one column of dots per method, its mean as a bar)."""
    pts = [(methods.index(r["method"]), r[key]) for r in rows
           if r["status"] == "done" and r.get(key) is not None and r["method"] in methods]
    if not pts:
        return ""
    lo, hi = min(v for _, v in pts), max(v for _, v in pts)
    if hi - lo < 1e-9:
        lo, hi = lo - 1, hi + 1
    pad_l, pad_b, pad_t = 55, 60, 25
    cw = (width - pad_l - 10) / max(1, len(methods))

    def y(v):
        return pad_t + (height - pad_t - pad_b) * (1 - (v - lo) / (hi - lo))

    out = [f'<svg width="{width}" height="{height}" xmlns="http://www.w3.org/2000/svg" font-size="11">',
           f'<text x="{width / 2}" y="15" text-anchor="middle" font-weight="bold">{html.escape(title)}</text>']
    for frac in (0, 0.5, 1):
        v = lo + frac * (hi - lo)
        out.append(f'<text x="{pad_l - 5}" y="{y(v) + 4:.1f}" text-anchor="end">{v:.3g}</text>'
                   f'<line x1="{pad_l}" x2="{width - 10}" y1="{y(v):.1f}" y2="{y(v):.1f}" stroke="#eee"/>')
    for i, m in enumerate(methods):
        cx = pad_l + cw * (i + 0.5)
        vals = [v for j, v in pts if j == i]
        col = _COLORS[i % len(_COLORS)]
        for k, v in enumerate(vals):
            jitter = ((k * 37) % 11 - 5) / 5 * cw * 0.25
            out.append(f'<circle cx="{cx + jitter:.1f}" cy="{y(v):.1f}" r="2.5" fill="{col}" fill-opacity="0.7"/>')
        if vals:
            mv = sum(vals) / len(vals)
            out.append(f'<line x1="{cx - cw * 0.35:.1f}" x2="{cx + cw * 0.35:.1f}" y1="{y(mv):.1f}" y2="{y(mv):.1f}" '
                       f'stroke="black" stroke-width="2"/>')
        out.append(f'<text x="{cx:.1f}" y="{height - pad_b + 14}" text-anchor="end" '
                   f'transform="rotate(-30 {cx:.1f} {height - pad_b + 14})">{html.escape(m)}</text>')
    out.append("</svg>")
    return "".join(out)


def summary_html(rows: list[dict], title: str = "consistentex sweep", note: str = "") -> str:
    """``summary.html``: the paper's table with 95 % intervals and paired differences to ``full``
    (every case, then per kind and severity), the table of methods and ablations (mean and spread), plots of
    quality and of time per case, and every case with its status, error and a link to its
    report (``report`` paths relative to the summary's folder)."""
    table = method_table(rows)
    methods = [e["method"] for e in table]
    plots = "".join(_strip_plot(rows, k, f"{name} per case", methods)
                    for k, name in (("psnr", "held-out PSNR (dB)"), ("ssim", "held-out SSIM"),
                                    ("seam_error", "seam error"), ("seconds", "seconds")))
    n_done = sum(r["status"] == "done" for r in rows)
    n_failed = sum(r["status"] == "failed" for r in rows)
    cases = []
    for r in rows:
        link = (f'<a href="{html.escape(r["report"])}">report</a>' if r["status"] == "done" and r.get("report") else "")
        cls = ' class="failed"' if r["status"] == "failed" else ""
        cases.append(f"<tr{cls}><td class=l>{html.escape(r['case'])}</td><td class=l>{html.escape(r['method'])}</td>"
                     f"<td class=l>{html.escape(r.get('kind') or '')}</td>"
                     f"<td class=l>{html.escape(r.get('severity') or '')}</td>"
                     f"<td class=l>{html.escape(r['status'])}</td><td class=l>{html.escape(r.get('error') or '')}</td>"
                     + "".join(f"<td>{_fmt(r.get(k), fmt)}</td>" for k, _, fmt, _ in QUALITY)
                     + f"<td>{'' if r.get('attempts') is None else r['attempts']}</td><td class=l>{link}</td></tr>")
    qhead = "".join(f"<th>{html.escape(name)}</th>" for _, name, _, _ in QUALITY)
    return (f"<!doctype html><html><head><meta charset=utf-8><title>{html.escape(title)}</title>"
            f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>"
            f"<p>{len(rows)} runs ({len({r['case'] for r in rows})} cases x {len(methods)} methods): "
            f"{n_done} done, {n_failed} failed. {html.escape(note)}</p>"
            f"<h2>The paper's table: intervals and paired differences to {html.escape(REFERENCE)}</h2>"
            f"{_paired_html(rows)}"
            f"<h2>Methods and ablations</h2>{_paper_table(table)}<h2>Per case</h2><div>{plots}</div>"
            f"<h2>Cases</h2><table><tr><th class=l>case</th><th class=l>method</th><th class=l>kind</th>"
            f"<th class=l>severity</th><th class=l>status</th>"
            f"<th class=l>error</th>{qhead}<th>attempts</th><th class=l>report</th></tr>{''.join(cases)}</table>"
            "</body></html>")


def write_summary_html(path: str | Path, rows: list[dict], title: str = "consistentex sweep", note: str = "") -> Path:
    return atomic_write(Path(path), summary_html(rows, title, note))


# --- Markdown -----------------------------------------------------------------------------------

def _md_ci(s: dict | None, fmt: str, signed: bool = False) -> str:
    if not s or s.get("mean") is None:
        return "n/a"
    f = ("{:+" + fmt[2:]) if signed else fmt
    if s.get("ci_low") is None:
        return f.format(s["mean"])
    return f"{f.format(s['mean'])} [{f.format(s['ci_low'])}, {f.format(s['ci_high'])}]"


def paired_markdown(rows: list[dict], groups: str = "kind", reference: str = REFERENCE) -> str:
    """:func:`paired_table` as Markdown (for a README or an issue): per group of cases (``groups``:
    ``"*"`` every case only, ``"kind"`` every case then each kind, ``"all"`` each kind and
    severity too) one table of methods: held-out PSNR mean [95 % interval], its paired difference to
    ``reference`` (mean [interval], wins/losses, ``*`` where the interval excludes 0), SSIM, and
    the mean seconds of a run."""
    if groups not in ("*", "kind", "all"):
        raise ValueError(f"groups must be '*', 'kind' or 'all', got {groups!r}")
    if groups == "kind":  # one group per kind, its severities together
        rows = [{**r, "severity": ""} for r in rows]
    out = []
    for g in paired_table(rows, reference):
        if groups == "*" and g["kind"] != "*":
            continue
        name = "every case" if g["kind"] == "*" else f"{g['kind']} {g['severity']}".strip()
        out += [f"**{name}** ({g['cases']} cases)", "",
                f"| method | PSNR (dB) | − {reference}: PSNR (dB) | wins/losses | SSIM | s/run |",
                "| --- | --- | --- | --- | --- | --- |"]
        for e in g["methods"]:
            secs = t_interval([r.get("seconds") for r in rows if r["method"] == e["method"] and r["status"] == "done"
                               and (g["kind"] == "*" or (r.get("kind") or "", r.get("severity") or "")
                                    == (g["kind"], g["severity"]))])
            d = (e["diff"] or {}).get("psnr")
            diff = "" if d is None else _md_ci(d, "{:.2f}", signed=True) + (" *" if d.get("significant") else "")
            wl = "" if d is None else f"{d['wins']}/{d['losses']}"
            fail = f" ({e['failed']} failed)" if e["failed"] else ""
            out.append(f"| {e['method']}{fail} | {_md_ci(e['psnr'], '{:.2f}')} | {diff} | {wl} | "
                       f"{_fmt(e['ssim']['mean'], '{:.4f}')} | {_fmt(secs['mean'], '{:.0f}')} |")
        out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m consistentex.sweep_summary",
                                 description="Print a sweep's paired table as Markdown, from its summary.csv.")
    ap.add_argument("summary", help="a sweep's summary.csv")
    ap.add_argument("--groups", choices=("*", "kind", "all"), default="kind",
                    help="every case only (*), every case and each kind (kind, the default), or each severity too")
    a = ap.parse_args(argv)
    print(paired_markdown(read_summary_csv(a.summary), a.groups))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
