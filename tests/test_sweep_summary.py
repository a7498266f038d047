"""The sweep's tables: 95 % t-intervals and paired differences to ``full`` against scipy's
``t.interval`` / ``ttest_rel`` and a hand-computed example; pairs only where both methods
finished; one case (no interval); per kind and severity; ``summary.csv`` / ``paired.csv``; the
HTML marks the differences whose interval excludes 0."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from scipy import stats

from consistentex.sweep_summary import (
    PAIRED_FIELDS,
    ROW_FIELDS,
    case_row,
    paired_difference,
    paired_markdown,
    paired_table,
    read_summary_csv,
    summary_html,
    t_interval,
    write_paired_csv,
    write_summary_csv,
)


def _row(case, method, psnr, ssim=None, kind="", severity="", status="done", consensus=None):
    if status != "done":
        return case_row(case, method, status, error="boom", kind=kind, severity=severity)
    m = {"psnr": psnr, "ssim": ssim if ssim is not None else psnr / 40, "coverage": 1.0,
         "consensus_psnr": consensus}
    return case_row(case, method, "done", metrics=m, seconds=1.0, kind=kind, severity=severity)


def test_t_interval_by_hand_and_against_scipy():
    # by hand: mean 2.5, s = sqrt(5/3), t(0.975, 3) = 3.182446305..., half = t s / 2
    ci = t_interval([1.0, 2.0, 3.0, 4.0, None])
    half = 3.182446305284263 * math.sqrt(5 / 3) / 2
    assert ci["n"] == 4 and ci["mean"] == 2.5 and ci["std"] == pytest.approx(math.sqrt(5 / 3), rel=1e-12)
    assert (ci["ci_low"], ci["ci_high"]) == pytest.approx((2.5 - half, 2.5 + half), rel=1e-9)
    v = np.random.default_rng(0).normal(25, 3, 17)
    lo, hi = stats.t.interval(0.95, len(v) - 1, loc=v.mean(), scale=stats.sem(v))
    ci = t_interval(list(v))
    assert (ci["ci_low"], ci["ci_high"]) == pytest.approx((lo, hi), rel=1e-12)
    assert t_interval([3.0]) == {"n": 1, "mean": 3.0, "std": None, "ci_low": None, "ci_high": None}
    assert t_interval([None])["mean"] is None


def test_paired_difference_against_ttest_rel_pairs_only_where_both_finished():
    rng = np.random.default_rng(1)
    full = rng.normal(28, 2, 9)
    other = full - 1.0 + rng.normal(0, 0.8, 9)
    rows = []
    for c in range(9):
        rows.append(_row(f"c{c}", "full", float(full[c]), status="failed" if c == 0 else "done"))
        rows.append(_row(f"c{c}", "average", float(other[c]), status="failed" if c in (1, 2) else "done"))
    both = [c for c in range(9) if c not in (0, 1, 2)]
    ref = stats.ttest_rel(other[both], full[both])
    lo, hi = ref.confidence_interval(0.95)
    (every,) = paired_table(rows)
    e = {x["method"]: x for x in every["methods"]}
    assert e["full"]["diff"] is None and e["full"]["done"] == 8 and e["average"]["done"] == 7
    d = e["average"]["diff"]["psnr"]
    assert d["pairs"] == 6
    assert d["mean"] == pytest.approx(float(np.mean(other[both] - full[both])), rel=1e-12)
    assert (d["ci_low"], d["ci_high"]) == pytest.approx((lo, hi), rel=1e-9)
    assert d["p"] == pytest.approx(ref.pvalue, rel=1e-9)
    assert d["significant"] == (hi < 0 or lo > 0)
    assert d["wins"] + d["losses"] + d["ties"] == 6
    assert d["wins"] == int(np.sum(other[both] - full[both] > 0.005))
    # the unpaired intervals of each method use all the cases it finished
    ci = stats.t.interval(0.95, 6, loc=np.mean(other[[c for c in range(9) if c not in (1, 2)]]),
                          scale=stats.sem(other[[c for c in range(9) if c not in (1, 2)]]))
    assert (e["average"]["psnr"]["ci_low"], e["average"]["psnr"]["ci_high"]) == pytest.approx(ci, rel=1e-9)


def test_wins_losses_ties_and_a_difference_without_spread():
    d = paired_difference({"a": 10.0, "b": 11.0, "c": 12.004, "d": 9.0}, {"a": 9.0, "b": 12.0, "c": 12.0}, tie=0.005)
    assert (d["pairs"], d["wins"], d["losses"], d["ties"]) == (3, 1, 1, 1)
    same = paired_difference({"a": 1.5, "b": 2.5}, {"a": 1.0, "b": 2.0})
    assert same["mean"] == 0.5 and same["std"] == 0.0 and same["p"] is None
    assert (same["ci_low"], same["ci_high"], same["significant"]) == (0.5, 0.5, True)
    assert paired_difference({"a": 1.0}, {"b": 1.0})["pairs"] == 0


def test_a_single_case_table_says_no_interval():
    rows = [_row("c0", "full", 30.0, consensus=31.0), _row("c0", "mvs", 27.0)]
    html = summary_html(rows)
    assert "1 case: no CI" in html and "1 pair: no CI" in html and 'class="sig' not in html
    (every,) = paired_table(rows)
    d = {e["method"]: e for e in every["methods"]}["mvs"]["diff"]["psnr"]
    assert d["pairs"] == 1 and d["mean"] == -3.0 and d["ci_low"] is None and d["significant"] is None


def _kinds_rows():
    rows = []
    for c in range(6):
        kind, sev = (("content", "0.3"), ("content", "0.9"), ("all", "0.9/0.25/3"))[c % 3]
        base = 25.0 + c
        rows.append(_row(f"c{c}", "full", base, kind=kind, severity=sev, consensus=base + 1))
        rows.append(_row(f"c{c}", "full-no-align", base - 3.0 - 0.1 * c, kind=kind, severity=sev, consensus=base))
        rows.append(_row(f"c{c}", "average", base + (0.5 if c % 2 else -0.5), kind=kind, severity=sev))
    return rows


def test_groups_per_kind_and_severity_in_order():
    groups = paired_table(_kinds_rows())
    assert [(g["kind"], g["severity"], g["cases"]) for g in groups] == [
        ("*", "*", 6), ("content", "0.3", 2), ("content", "0.9", 2), ("all", "0.9/0.25/3", 2)]
    assert [e["method"] for e in groups[0]["methods"]] == ["average", "full", "full-no-align"]
    sub = {e["method"]: e for e in groups[3]["methods"]}  # cases 2 and 5
    assert sub["full-no-align"]["diff"]["psnr"]["mean"] == pytest.approx(-3.35)
    assert sub["full"]["consensus_psnr"]["mean"] == pytest.approx(29.5)


def test_html_marks_the_differences_whose_interval_excludes_zero():
    html = summary_html(_kinds_rows())
    assert "<script" not in html.lower()
    row = next(r for r in html.split("<tr>") if r.startswith("<td class=l>Ours w/o alignment"))
    assert 'class="sig down"' in row and "▼" in row  # -3 dB on every case: real
    avg = next(r for r in html.split("<tr>") if r.startswith("<td class=l>Average (baseline)"))
    assert "sig" not in avg and "3/3/0" in avg  # +-0.5 dB: not distinguishable from 0
    assert "all three at once, severities 0.9/0.25/3" in html and "content, severity 0.3: 2 cases" in html


def test_markdown_table_per_kind_marks_the_real_differences():
    rows = _kinds_rows()
    md = paired_markdown(rows)                      # every case, then each kind (severities together)
    blocks = md.split("**")[1::2]
    assert blocks == ["every case", "content", "all"]
    line = next(ln for ln in md.splitlines() if ln.startswith("| full-no-align"))
    d = paired_table(rows)[0]["methods"][2]["diff"]["psnr"]
    assert f"{d['mean']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}] *" in line and f"| 0/{d['losses']} |" in line
    avg = next(ln for ln in md.splitlines() if ln.startswith("| average"))
    assert "*" not in avg
    assert paired_markdown(rows, "*").count("**") == 2
    assert paired_markdown(rows, "all").count("**content ") == 2     # severities 0.3 and 0.9
    with pytest.raises(ValueError, match="groups"):
        paired_markdown(rows, "severity")


def test_without_full_no_differences():
    rows = [_row("c0", "average", 20.0), _row("c1", "average", 21.0)]
    html = summary_html(rows)
    assert "no full runs in this sweep" in html and "W/L/T" not in html


def test_summary_csv_keeps_its_columns_and_adds_kind_and_severity(tmp_path):
    assert ROW_FIELDS[:13] == ("case", "method", "status", "error", "psnr", "ssim", "seam_error", "coverage",
                               "seconds", "peak_rss_mb", "attempts", "report", "consensus_psnr")
    assert ROW_FIELDS[13:] == ("kind", "severity")
    rows = _kinds_rows()
    p = write_summary_csv(tmp_path / "summary.csv", rows)
    back = read_summary_csv(p)
    assert [(r["kind"], r["severity"], r["psnr"]) for r in back] == [(r["kind"], r["severity"], r["psnr"]) for r in rows]
    old = tmp_path / "old.csv"  # a summary.csv written before the two columns: read back, kinds empty
    old.write_text(",".join(ROW_FIELDS[:13]) + "\nc0,full,done,,30.5,0.9,,,,,1,,\n")
    (r,) = read_summary_csv(old)
    assert r["psnr"] == 30.5 and r["kind"] == "" and paired_table([r])[0]["kind"] == "*"


def test_paired_csv_is_the_table(tmp_path):
    rows = _kinds_rows() + [_row("c9", "average", 0.0, kind="content", severity="0.3", status="failed")]
    p = write_paired_csv(tmp_path / "paired.csv", rows)
    with open(p, newline="") as f:
        recs = list(csv.DictReader(f))
    assert tuple(recs[0]) == PAIRED_FIELDS
    assert len(recs) == 4 * 3 * 3  # groups x methods x metrics
    groups = paired_table(rows)
    r = next(x for x in recs if (x["kind"], x["method"], x["metric"]) == ("*", "full-no-align", "psnr"))
    d = {e["method"]: e for e in groups[0]["methods"]}["full-no-align"]["diff"]["psnr"]
    assert float(r["diff_mean"]) == d["mean"] and float(r["diff_ci_high"]) == d["ci_high"]
    assert r["significant"] == "true" and int(r["pairs"]) == 6 and r["diff_p"] != ""
    ref = next(x for x in recs if (x["kind"], x["method"], x["metric"]) == ("*", "full", "psnr"))
    assert ref["diff_mean"] == "" and ref["significant"] == "" and int(ref["n"]) == 6
    cons = next(x for x in recs if (x["kind"], x["method"], x["metric"]) == ("*", "average", "consensus_psnr"))
    assert cons["n"] == "0" and cons["mean"] == "" and cons["diff_mean"] == ""
