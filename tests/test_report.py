import base64
import io
import os
import re
from html.parser import HTMLParser

import numpy as np
import pytest
from PIL import Image

from consistentex.errors import InputError
from consistentex.metrics import StageTimer
from consistentex.report import Report, default_palette, error_heatmap, label_image, label_legend, write_report

_VOID = {"meta", "img", "br", "hr", "input", "link", "rect"}


class _Checker(HTMLParser):
    """Checks tags are balanced and collects every src/href."""

    def __init__(self):
        super().__init__()
        self.stack, self.refs, self.errors, self.tags = [], [], [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        for k, v in attrs:
            if k in ("src", "href"):
                self.refs.append(v)
        if tag not in _VOID:
            self.stack.append(tag)

    def handle_startendtag(self, tag, attrs):
        self.tags.append(tag)
        for k, v in attrs:
            if k in ("src", "href"):
                self.refs.append(v)

    def handle_endtag(self, tag):
        if tag in _VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"unexpected </{tag}> with open {self.stack[-3:]}")
        else:
            self.stack.pop()


def _check_html(text):
    assert text.startswith("<!DOCTYPE html>")
    p = _Checker()
    p.feed(text)
    p.close()
    assert not p.errors and not p.stack, (p.errors, p.stack)
    assert all(r.startswith("data:") or r.startswith("#") for r in p.refs), p.refs
    assert not re.search(r"url\((?!data:)", text)
    return p


def _views(n=4, size=40, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def test_label_image_colours_by_face_label():
    fid = np.array([[-1, 0, 1], [2, 2, -1]], np.int32)
    labels = np.array([0, 1, -1])
    pal = np.array([[255, 0, 0], [0, 255, 0]], np.uint8)
    img = label_image(fid, labels, pal, background=(1, 2, 3), unlabelled=(9, 9, 9))
    assert img.dtype == np.uint8 and img.shape == (2, 3, 3)
    assert tuple(img[0, 0]) == (1, 2, 3) and tuple(img[0, 1]) == (255, 0, 0)
    assert tuple(img[0, 2]) == (0, 255, 0) and tuple(img[1, 0]) == (9, 9, 9)
    assert label_image(fid[None], labels).shape == (1, 2, 3, 3)
    leg = label_legend(labels, pal)
    assert [n for n, _ in leg] == ["view 0", "view 1", "unlabelled"]
    assert len({tuple(c) for c in default_palette(30)}) == 30
    with pytest.raises(InputError):
        label_image(fid, labels[:1])


def test_error_heatmap_shape_and_mask():
    a, b = _views(2)
    m = np.zeros((40, 40), bool)
    m[5:30, 5:30] = True
    heat, vmax = error_heatmap(a, b, m)
    assert heat.shape == (40, 40, 3) and heat.dtype == np.uint8 and vmax > 0
    assert (heat[~m] == 255).all()
    heat0, _ = error_heatmap(a, a, m)
    assert len({tuple(c) for c in heat0[m]}) == 1  # zero error everywhere: one colour


def test_report_is_self_contained_html(tmp_path):
    views = _views(6)
    fid = np.repeat(np.arange(40 * 40, dtype=np.int32).reshape(1, 40, 40) // 400, 2, axis=0)
    fid[:, :3] = -1
    labels = np.array([0, 1, 2, -1])
    ev = {"result": views[:2], "truth": views[2:4], "mask": np.ones((2, 40, 40), bool),
          "psnr": 12.5, "ssim": 0.31, "psnr_per_view": [12.0, 13.0]}
    timer = StageTimer()
    with timer.stage("render"):
        pass
    with timer.stage("select"):
        sum(range(1000))
    path = write_report(
        tmp_path / "out" / "report.html", "spot <run>",
        summary={"mesh": "spot", "seed": 0, "views": 6},
        candidates=views, corrupted=[1, 4], selected=[0, 2],
        label_views=(fid, labels), evaluation=ev, timings=timer.as_dict(),
    )
    text = path.read_text("utf-8")
    p = _check_html(text)
    assert "spot &lt;run&gt;" in text  # escaped
    # 6 candidates + 2 label renders + 2 x 3 comparison images.
    uris = re.findall(r'src="(data:image/png;base64,[^"]+)"', text)
    assert len(uris) == 14
    im = Image.open(io.BytesIO(base64.b64decode(uris[0].split(",", 1)[1])))
    assert im.format == "PNG" and im.size == (40, 40)
    assert text.count('class="marked"') == 2 and "corrupted" in text
    assert p.tags.count("table") == 3  # summary, metrics, timings
    assert "<svg" in text and "render" in text and "12.5" in text
    assert "unlabelled" in text and "swatch" in text
    assert os.listdir(path.parent) == ["report.html"]


def test_report_api_thumbnails_tables_and_atomic_write(tmp_path, monkeypatch):
    big = np.zeros((600, 300, 3), np.uint8)
    rep = (
        Report("t", thumb_px=160)
        .add_text("Notes", "a & b\n\nsecond")
        .add_images("imgs", [big, np.ones((20, 20), bool), np.full((10, 10, 3), 0.5)], ["big", "mask", "float"])
        .add_table("rows", [{"a": 1, "b": float("nan")}, {"a": 2.123456, "c": float("inf")}])
    )
    out = rep.write(tmp_path / "r.html")
    text = out.read_text()
    _check_html(text)
    assert 'width="80" height="160"' in text  # shrunk to 160 px on the long side
    assert "a &amp; b" in text and "∞" in text and "2.123" in text
    assert os.listdir(tmp_path) == ["r.html"]

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError):
        rep.write(tmp_path / "s.html")
    assert os.listdir(tmp_path) == ["r.html"]  # no temp file, no half-written target
    with pytest.raises(InputError):
        Report("x").add_images("bad", [big], ["a", "b"])


def test_full_method_sections(tmp_path):
    from consistentex.report import checker_composite, write_report

    a = np.zeros((32, 32, 3), np.uint8)
    b = np.full((32, 32, 3), 200, np.uint8)
    c = checker_composite(a, b, tile=8)
    assert (c[:8, :8] == 0).all() and (c[:8, 8:16] == 200).all() and (c[8:16, :8] == 200).all()
    rows = [{"iteration": 0, "energy": 10.0, "changed_fraction": None},
            {"iteration": 1, "energy": 9.5, "changed_fraction": 0.02}]
    p = write_report(tmp_path / "r.html", "t", inputs_vs_result=([a], [b], ["view 3"]),
                     color=([a, a], [b, b], ["view 0", "view 1"]), aligned_pairs=[(a, c, "views 0, 1")],
                     alternation=rows)
    html = p.read_text()
    for s in ("input view 3", "result from view 3", "view 1 adjusted", "views 0, 1: after the warp",
              "Alternation of Stage III and IV", "<polyline"):
        assert s in html, s
    assert html.count("<img") == 2 + 4 + 2
