"""The run report: one self-contained HTML page (no external assets) of every stage.

Images are embedded as base64 PNG thumbnails, charts as inline SVG, styles inline; the page
opens in any browser from a file, a zip or an e-mail. :class:`Report` collects sections in order
and writes the page atomically; :func:`write_report` assembles the standard pipeline report
(summary, candidate views, labels, result against ground truth, metrics, timings).
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .errors import InputError
from .fileio import atomic_write

# Distinct, colour-blind-tolerant first colours (Tableau 10), then golden-ratio hues.
_BASE_PALETTE = np.array(
    [[78, 121, 167], [242, 142, 43], [225, 87, 89], [118, 183, 178], [89, 161, 79],
     [237, 201, 72], [176, 122, 161], [255, 157, 167], [156, 117, 95], [186, 176, 172]],
    dtype=np.uint8,
)
UNLABELLED_COLOR = (60, 60, 60)
BACKGROUND_COLOR = (255, 255, 255)

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px;color:#222;background:#fafafa}
h1{font-size:1.6em;margin-bottom:4px} h2{font-size:1.2em;margin-top:28px;border-bottom:1px solid #ccc;padding-bottom:4px}
.grid{display:flex;flex-wrap:wrap;gap:10px} figure{margin:0;text-align:center;font-size:.8em}
figure img{display:block;border:3px solid transparent;image-rendering:auto;background:#fff}
figure.marked img{border-color:#d62728} figure.marked figcaption{color:#d62728;font-weight:600}
table{border-collapse:collapse;font-size:.9em;margin:6px 0} th,td{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#eee} td:first-child,th:first-child{text-align:left}
.legend{display:flex;flex-wrap:wrap;gap:12px;margin:6px 0;font-size:.85em}
.swatch{display:inline-block;width:14px;height:14px;vertical-align:middle;margin-right:4px;border:1px solid #888}
.row{display:flex;gap:10px;align-items:flex-start;margin-bottom:8px} pre{background:#f0f0f0;padding:8px;overflow:auto}
"""


# ----------------------------------------------------------------------------- images


def default_palette(n: int) -> np.ndarray:
    """``(n, 3) uint8 sRGB`` distinct colours: Tableau 10 first, then golden-ratio hues."""
    import colorsys

    n = int(n)
    if n < 0:
        raise InputError(f"palette size must be >= 0, got {n}")
    out = [tuple(c) for c in _BASE_PALETTE[: min(n, len(_BASE_PALETTE))]]
    k = 0
    while len(out) < n:
        h = (0.13 + 0.618033988749895 * k) % 1.0
        s, v = (0.65, 0.85) if k % 2 == 0 else (0.45, 0.65)
        out.append(tuple(int(round(255 * c)) for c in colorsys.hsv_to_rgb(h, s, v)))
        k += 1
    return np.array(out, dtype=np.uint8).reshape(n, 3)


def label_image(
    face_id: np.ndarray,
    labels: np.ndarray,
    palette: np.ndarray | None = None,
    background: Sequence[int] = BACKGROUND_COLOR,
    unlabelled: Sequence[int] = UNLABELLED_COLOR,
) -> np.ndarray:
    """Colour every pixel by the label of its face.

    Parameters
    ----------
    face_id : (H, W) or (n, H, W) int
        Visible face per pixel, ``-1`` on background.
    labels : (F,) int
        Label of each face (a view index); negative = unlabelled.
    palette : (k, 3) uint8 sRGB, optional
        Colour of label ``j`` is ``palette[j % k]``; :func:`default_palette` of
        ``labels.max() + 1`` when None.

    Returns
    -------
    (H, W, 3) or (n, H, W, 3) uint8 sRGB
    """
    fid = np.asarray(face_id)
    lab = np.asarray(labels).reshape(-1)
    if not np.issubdtype(fid.dtype, np.integer) or fid.ndim not in (2, 3):
        raise InputError(f"face_id must be an (H, W) or (n, H, W) integer array, got {fid.dtype} {fid.shape}")
    if not np.issubdtype(lab.dtype, np.integer):
        raise InputError(f"labels must be integers, got {lab.dtype}")
    if fid.size and fid.max() >= len(lab):
        raise InputError(f"face_id refers to face {int(fid.max())} but labels has only {len(lab)} entries")
    pal = default_palette(max(int(lab.max(initial=-1)) + 1, 1)) if palette is None else np.asarray(palette, dtype=np.uint8)
    if pal.ndim != 2 or pal.shape[1] != 3 or len(pal) == 0:
        raise InputError(f"palette must be a non-empty (k, 3) array, got shape {pal.shape}")
    out = np.empty(fid.shape + (3,), dtype=np.uint8)
    out[:] = np.asarray(background, dtype=np.uint8)
    fg = fid >= 0
    lp = lab[fid[fg]]
    cols = np.empty((len(lp), 3), dtype=np.uint8)
    cols[:] = np.asarray(unlabelled, dtype=np.uint8)
    ok = lp >= 0
    cols[ok] = pal[lp[ok] % len(pal)]
    out[fg] = cols
    return out


def error_heatmap(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, vmax: float | None = None) -> tuple[np.ndarray, float]:
    """Per-pixel colour error as an inferno heat map.

    Parameters
    ----------
    a, b : (H, W, 3) uint8 sRGB
    mask : (H, W) bool, optional
        Pixels outside are drawn white.
    vmax : float, optional
        L2 error (``[0, 255]`` units) mapped to the brightest colour; the 99th percentile of
        the masked error when None.

    Returns
    -------
    heat : (H, W, 3) uint8 sRGB
    vmax : float
    """
    import cv2

    a = np.asarray(a)
    b = np.asarray(b)
    if a.shape != b.shape or a.ndim != 3 or a.shape[-1] != 3:
        raise InputError(f"error_heatmap needs two (H, W, 3) images of one shape, got {a.shape} and {b.shape}")
    err = np.linalg.norm(a.astype(np.float64) - b.astype(np.float64), axis=-1)
    m = np.ones(err.shape, bool) if mask is None else np.asarray(mask, dtype=bool)
    if m.shape != err.shape:
        raise InputError(f"mask must be {err.shape}, got {m.shape}")
    if vmax is None:
        vmax = float(np.percentile(err[m], 99)) if m.any() else 1.0
    vmax = max(float(vmax), 1e-6)
    u8 = np.clip(err / vmax * 255.0, 0, 255).astype(np.uint8)
    heat = cv2.applyColorMap(u8, cv2.COLORMAP_INFERNO)[..., ::-1].copy()
    heat[~m] = 255
    return heat, vmax


def _to_uint8_rgb(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise InputError(f"image must be (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    if a.dtype == np.bool_:
        a = a.astype(np.uint8) * 255
    elif np.issubdtype(a.dtype, np.floating):
        a = np.clip(np.round(np.nan_to_num(a) * 255.0), 0, 255).astype(np.uint8)
    elif a.dtype != np.uint8:
        raise InputError(f"image must be uint8 sRGB, bool or float in [0, 1], got {a.dtype}")
    return a


def png_data_uri(img: np.ndarray, max_px: int | None = 256, nearest: bool = False) -> tuple[str, int, int]:
    """A ``data:image/png;base64,...`` URI of ``img`` shrunk to at most ``max_px`` per side.

    ``img``: (H, W[, 3|4]) uint8 sRGB, bool, or float sRGB in [0, 1]. ``nearest`` keeps hard
    label colours when shrinking. Returns the URI and the thumbnail's width and height.
    """
    from PIL import Image

    a = _to_uint8_rgb(img)
    im = Image.fromarray(a)
    if max_px is not None and max(im.size) > max_px:
        s = max_px / max(im.size)
        size = (max(1, round(im.width * s)), max(1, round(im.height * s)))
        im = im.resize(size, Image.NEAREST if nearest else Image.LANCZOS)
    buf = io.BytesIO()
    im.save(buf, format="PNG")  # (optimize=True: 3.7x the time for 3 % smaller thumbnails)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii"), im.width, im.height


# ----------------------------------------------------------------------------- html pieces


def _esc(x) -> str:
    return html.escape(str(x), quote=True)


def _fmt(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "–"
        if math.isinf(v):
            return "∞" if v > 0 else "-∞"
        return f"{v:.4g}"
    if v is None:
        return ""
    return str(v)


def _table_html(rows: Mapping | Sequence[Mapping]) -> str:
    if isinstance(rows, Mapping):
        body = "".join(f"<tr><td>{_esc(k)}</td><td>{_esc(_fmt(v))}</td></tr>" for k, v in rows.items())
        return f"<table><tr><th>name</th><th>value</th></tr>{body}</table>"
    rows = list(rows)
    if not all(isinstance(r, Mapping) for r in rows):
        raise InputError("table rows must be a dict or a list of dicts")
    cols: list = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    head = "".join(f"<th>{_esc(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{_esc(_fmt(r.get(c)))}</td>" for c in cols) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _bar_chart_svg(values: Mapping[str, float], unit: str = "s", width: int = 560) -> str:
    """A horizontal bar chart as inline SVG."""
    items = [(str(k), float(v)) for k, v in values.items() if v is not None and math.isfinite(float(v))]
    if not items:
        return ""
    label_w, bar_h, gap = 150, 18, 6
    vmax = max(v for _, v in items) or 1.0
    plot_w = width - label_w - 90
    h = len(items) * (bar_h + gap) + gap
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{h}" role="img" '
             f'style="font:12px sans-serif;background:#fff;border:1px solid #ddd">']
    for i, (k, v) in enumerate(items):
        y = gap + i * (bar_h + gap)
        w = max(1.0, plot_w * v / vmax)
        parts.append(f'<text x="{label_w - 6}" y="{y + bar_h - 5}" text-anchor="end">{_esc(k)}</text>')
        parts.append(f'<rect x="{label_w}" y="{y}" width="{w:.1f}" height="{bar_h}" fill="#4e79a7"/>')
        parts.append(f'<text x="{label_w + w + 4:.1f}" y="{y + bar_h - 5}">{_esc(_fmt(v))} {_esc(unit)}</text>')
    parts.append("</svg>")
    return "".join(parts)


def _line_plot_svg(series: Mapping[str, Sequence[float]], x_label: str = "iteration", width: int = 560,
                   height: int = 180) -> str:
    """Small multiples as inline SVG: one panel per series (each on its own y scale), x = index."""
    items = [(str(k), [float(v) if v is not None and math.isfinite(float(v)) else None for v in vals])
             for k, vals in series.items()]
    items = [(k, v) for k, v in items if any(x is not None for x in v)]
    if not items:
        return ""
    pw, ph, m = 170, 110, 28
    cols = max(1, width // (pw + 10))
    rows = (len(items) + cols - 1) // cols
    W, H = cols * (pw + 10), rows * (ph + 40)
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" role="img" '
             f'style="font:11px sans-serif;background:#fff;border:1px solid #ddd">']
    for n, (name, vals) in enumerate(items):
        ox, oy = (n % cols) * (pw + 10) + m, (n // cols) * (ph + 40) + 20
        pts = [(i, v) for i, v in enumerate(vals) if v is not None]
        lo, hi = min(v for _, v in pts), max(v for _, v in pts)
        span = (hi - lo) or max(abs(hi), 1e-12)
        xmax = max(len(vals) - 1, 1)
        w, h = pw - m, ph - 30
        xy = [(ox + w * i / xmax, oy + h - h * (v - lo) / span) for i, v in pts]
        parts.append(f'<text x="{ox}" y="{oy - 6}">{_esc(name)}</text>')
        parts.append(f'<rect x="{ox}" y="{oy}" width="{w}" height="{h}" fill="none" stroke="#ccc"/>')
        parts.append('<polyline fill="none" stroke="#4e79a7" stroke-width="2" points="'
                     + " ".join(f"{x:.1f},{y:.1f}" for x, y in xy) + '"/>')
        for (x, y), (_, v) in zip(xy, pts):
            parts.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="3" fill="#4e79a7"><title>{_esc(_fmt(v))}</title></circle>')
        parts.append(f'<text x="{ox}" y="{oy + h + 14}">{_esc(_fmt(lo))} .. {_esc(_fmt(hi))}; {x_label} 0..{len(vals) - 1}</text>')
    parts.append("</svg>")
    return "".join(parts)


def mark_regions(image: np.ndarray, region: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: ``image`` with the pixels of ``region (H, W) bool`` blended half with red."""
    out = np.asarray(image, dtype=np.float32).copy()
    out[region] = 0.5 * out[region] + 0.5 * np.float32([255, 0, 0])
    return np.round(out).astype(np.uint8)


def checker_composite(a: np.ndarray, b: np.ndarray, tile: int = 16) -> np.ndarray:
    """(H, W, 3) uint8: tiles of ``a`` and ``b`` alternating like a checkerboard, so that any
    misalignment between the two shows as broken edges at the tile borders."""
    H, W = a.shape[:2]
    yy, xx = np.mgrid[0:H, 0:W]
    pick = ((yy // tile + xx // tile) % 2).astype(bool)
    return np.where(pick[..., None], b, a).astype(np.uint8)


class Report:
    """An HTML report built section by section; :meth:`write` saves it atomically.

    Every ``add_*`` method appends a section and returns ``self``, so calls chain.
    """

    def __init__(self, title: str, thumb_px: int = 192) -> None:
        self.title = str(title)
        self.thumb_px = int(thumb_px)
        self._sections: list[str] = []

    # -- sections -------------------------------------------------------------------------

    def add_text(self, title: str | None, text: str, preformatted: bool = False) -> "Report":
        """A heading (optional) and a paragraph; ``preformatted`` keeps spacing (logs, configs)."""
        body = f"<pre>{_esc(text)}</pre>" if preformatted else "".join(f"<p>{_esc(p)}</p>" for p in str(text).split("\n\n"))
        self._sections.append(self._heading(title) + body)
        return self

    def add_table(self, title: str | None, rows: Mapping | Sequence[Mapping]) -> "Report":
        """A table: a dict gives name/value rows, a list of dicts one row each (columns unioned)."""
        self._sections.append(self._heading(title) + _table_html(rows))
        return self

    def add_images(
        self,
        title: str | None,
        images: Sequence[np.ndarray] | np.ndarray,
        captions: Sequence[str] | None = None,
        marked: Sequence[bool] | None = None,
        legend: Sequence[tuple[str, Sequence[int]]] | None = None,
        max_px: int | None = None,
        nearest: bool = False,
        note: str | None = None,
    ) -> "Report":
        """A grid of thumbnails.

        Parameters
        ----------
        images : sequence of (H, W[, 3]) uint8 sRGB / float [0, 1] / bool, or an (n, H, W[, 3]) stack
        captions : one string per image, optional
        marked : one bool per image, optional; marked images get a red frame (e.g. corrupted views)
        legend : ``[(name, (r, g, b)), ...]`` colour swatches shown above the grid, optional
        max_px : thumbnail size (longest side), default the report's ``thumb_px``
        nearest : shrink with nearest-neighbour sampling (label images)
        """
        imgs = list(images)
        if captions is not None and len(captions) != len(imgs):
            raise InputError(f"{len(imgs)} images but {len(captions)} captions")
        if marked is not None and len(marked) != len(imgs):
            raise InputError(f"{len(imgs)} images but {len(marked)} marks")
        px = self.thumb_px if max_px is None else max_px
        figs = []
        for i, img in enumerate(imgs):
            uri, w, h = png_data_uri(img, px, nearest=nearest)
            cls = ' class="marked"' if marked is not None and marked[i] else ""
            cap = f"<figcaption>{_esc(captions[i])}</figcaption>" if captions is not None else ""
            alt = _esc(captions[i]) if captions is not None else f"image {i}"
            figs.append(f'<figure{cls}><img src="{uri}" width="{w}" height="{h}" alt="{alt}">{cap}</figure>')
        parts = [self._heading(title)]
        if note:
            parts.append(f"<p>{_esc(note)}</p>")
        if legend:
            parts.append(self._legend_html(legend))
        parts.append('<div class="grid">' + "".join(figs) + "</div>")
        self._sections.append("".join(parts))
        return self

    def add_comparison(
        self,
        title: str | None,
        result: np.ndarray,
        truth: np.ndarray,
        mask: np.ndarray | None = None,
        captions: Sequence[str] | None = None,
        max_px: int | None = None,
    ) -> "Report":
        """Result, ground truth and error heat map side by side, one row per view.

        ``result``, ``truth``: (n, H, W, 3) uint8 sRGB; ``mask``: (n, H, W) bool. All rows share
        one heat-map scale (the 99th percentile of the masked error of all views).
        """
        result = np.asarray(result)
        truth = np.asarray(truth)
        if result.ndim == 3:
            result, truth = result[None], truth[None]
            mask = None if mask is None else np.asarray(mask)[None]
        if result.shape != truth.shape or result.ndim != 4:
            raise InputError(f"result and truth must be (n, H, W, 3) stacks of one shape, got {result.shape} and {truth.shape}")
        m = np.ones(result.shape[:3], bool) if mask is None else np.asarray(mask, dtype=bool)
        err = np.linalg.norm(result.astype(np.float64) - truth.astype(np.float64), axis=-1)
        vmax = float(np.percentile(err[m], 99)) if m.any() else 1.0
        px = self.thumb_px if max_px is None else max_px
        rows = []
        for k in range(len(result)):
            heat, _ = error_heatmap(result[k], truth[k], m[k], vmax=vmax)
            name = captions[k] if captions is not None else f"view {k}"
            cells = []
            for img, what in ((result[k], "result"), (truth[k], "ground truth"), (heat, "error")):
                uri, w, h = png_data_uri(img, px)
                cells.append(f'<figure><img src="{uri}" width="{w}" height="{h}" alt="{_esc(name)} {what}">'
                             f"<figcaption>{_esc(name)}: {what}</figcaption></figure>")
            rows.append('<div class="row">' + "".join(cells) + "</div>")
        note = f"<p>Error: L2 colour difference in sRGB [0, 255] units; brightest = {vmax:.3g} (99th percentile); white = not compared.</p>"
        self._sections.append(self._heading(title) + note + "".join(rows))
        return self

    def add_plot(self, title: str | None, series: Mapping[str, Sequence[float]], note: str | None = None) -> "Report":
        """One small line plot per named series (e.g. energy per alternation)."""
        svg = _line_plot_svg(series)
        if svg:
            self._sections.append(self._heading(title) + (f"<p>{_esc(note)}</p>" if note else "") + svg)
        return self

    def add_timings(self, timings: Mapping[str, Mapping], title: str = "Stage timings") -> "Report":
        """A table and an inline-SVG bar chart of :meth:`StageTimer.as_dict` output."""
        rows = []
        for name, t in timings.items():
            row = {"stage": name}
            row.update(t)
            rows.append(row)
        secs = {name: t.get("seconds") for name, t in timings.items()}
        self._sections.append(self._heading(title) + _table_html(rows) + _bar_chart_svg(secs, "s"))
        return self

    def add_html(self, fragment: str) -> "Report":
        """A raw, trusted HTML fragment (must not reference external assets)."""
        self._sections.append(str(fragment))
        return self

    # -- output ---------------------------------------------------------------------------

    def to_html(self) -> str:
        return (
            "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{_esc(self.title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
            f"<h1>{_esc(self.title)}</h1>\n" + "\n".join(f"<section>{s}</section>" for s in self._sections)
            + "\n</body>\n</html>\n"
        )

    def write(self, path: str | os.PathLike) -> Path:
        """Write the page to ``path`` atomically (temporary file in the same folder, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, self.to_html())
        return path

    # -- helpers --------------------------------------------------------------------------

    @staticmethod
    def _heading(title: str | None) -> str:
        return f"<h2>{_esc(title)}</h2>" if title else ""

    @staticmethod
    def _legend_html(legend: Sequence[tuple[str, Sequence[int]]]) -> str:
        items = []
        for name, rgb in legend:
            r, g, b = (int(c) for c in rgb)
            items.append(f'<span><span class="swatch" style="background:rgb({r},{g},{b})"></span>{_esc(name)}</span>')
        return '<div class="legend">' + "".join(items) + "</div>"


def label_legend(labels: np.ndarray, palette: np.ndarray | None = None, names: Mapping[int, str] | None = None) -> list[tuple[str, tuple[int, int, int]]]:
    """``[(name, rgb), ...]`` for every label used in ``labels`` (and "unlabelled" when some are negative)."""
    lab = np.asarray(labels).reshape(-1)
    pal = default_palette(max(int(lab.max(initial=-1)) + 1, 1)) if palette is None else np.asarray(palette, dtype=np.uint8)
    out = []
    for j in np.unique(lab[lab >= 0]):
        name = names.get(int(j), f"view {int(j)}") if names else f"view {int(j)}"
        out.append((name, tuple(int(c) for c in pal[int(j) % len(pal)])))
    if (lab < 0).any():
        out.append(("unlabelled", UNLABELLED_COLOR))
    return out


def _interleave(first, second, captions) -> tuple[list, list]:
    """``[first[0], second[0], first[1], ...]`` and their captions (``captions``: pairs of strings)."""
    imgs, caps = [], []
    for a, b, (ca, cb) in zip(first, second, captions):
        imgs += [a, b]
        caps += [ca, cb]
    return imgs, caps


def write_report(
    path: str | os.PathLike,
    title: str,
    *,
    summary: Mapping | None = None,
    candidates: Sequence[np.ndarray] | np.ndarray | None = None,
    corrupted: Sequence[int] | None = None,
    selected: Sequence[int] | None = None,
    label_views: tuple[np.ndarray, np.ndarray] | None = None,
    evaluation: Mapping | None = None,
    metrics: Mapping | Sequence[Mapping] | None = None,
    timings: Mapping[str, Mapping] | None = None,
    thumb_px: int = 192,
    inputs_vs_result: tuple[np.ndarray, np.ndarray, Sequence[str]] | None = None,
    color: tuple[np.ndarray, np.ndarray, Sequence[str]] | None = None,
    aligned_pairs: Sequence[tuple[np.ndarray, np.ndarray, str]] | None = None,
    alternation: Sequence[Mapping] | None = None,
    warnings: Sequence[str] | None = None,
    regions: tuple[np.ndarray, Sequence[str]] | None = None,
) -> Path:
    """Write the standard run report; every section is optional.

    Parameters
    ----------
    summary : dict
        Run summary (mesh, config hash, seed, ...), shown first as a name/value table.
    candidates : (n, H, W, 3) uint8 sRGB
        Stage I candidate views; those in ``corrupted`` (indices, when known) get a red frame,
        those in ``selected`` (Stage II) a "selected" caption.
    label_views : (face_id (m, H, W) int32, labels (F,) int)
        Renders of the mesh coloured by each face's chosen view (:func:`label_image`), with a legend.
    evaluation : dict
        :func:`consistentex.metrics.evaluate_texture` output: result, truth, mask, psnr, ssim.
    metrics : dict or list of dicts
        Metrics table (``psnr``/``ssim`` of ``evaluation`` are added when not given).
    timings : dict
        :meth:`consistentex.metrics.StageTimer.as_dict` output.
    inputs_vs_result : (inputs (m, H, W, 3) uint8, renders (m, H, W, 3) uint8, captions)
        The textured result rendered from input viewpoints, beside those input views.
    color : (before (k, H, W, 3), after (k, H, W, 3), captions): Stage III a thumbnails.
    regions : (images (m, H, W, 3) uint8, captions): views with the regions cut out of them
        (``selection.regions``) marked, e.g. by :func:`mark_regions`.
    aligned_pairs : [(before (H, W, 3), after (H, W, 3), caption), ...]: Stage III c, e.g.
        :func:`checker_composite` of a view and its neighbour brought into it, before and after the warp.
    alternation : one dict per alternation (energy, lower_bound, changed_fraction, residuals):
        a table and a plot per quantity.
    warnings : lines shown in a box at the top.
    """
    rep = Report(title, thumb_px=thumb_px)
    if warnings:
        rep.add_text("Warnings", "\n\n".join(str(w) for w in warnings))
    if summary:
        rep.add_table("Run summary", summary)
    if candidates is not None:
        cand = list(candidates)
        bad = set(int(i) for i in corrupted) if corrupted is not None else set()
        sel = set(int(i) for i in selected) if selected is not None else set()
        caps = [f"view {i}" + (" (selected)" if i in sel else "") + (" — corrupted" if i in bad else "") for i in range(len(cand))]
        note = "Red frame: a view known to be corrupted." if corrupted is not None else None
        rep.add_images("Candidate views", cand, caps, marked=[i in bad for i in range(len(cand))], note=note)
    if label_views is not None:
        fid, labels = label_views
        fid = np.asarray(fid)
        if fid.ndim == 2:
            fid = fid[None]
        imgs = label_image(fid, labels)
        rep.add_images("Chosen view per face", list(imgs), [f"render {k}" for k in range(len(imgs))],
                       legend=label_legend(labels), nearest=True)
    if evaluation is not None:
        caps = None
        if "psnr_per_view" in evaluation:
            caps = [f"view {k}: {_fmt(p)} dB" for k, p in enumerate(evaluation["psnr_per_view"])]
        rep.add_comparison("Result and ground truth (held-out views)", evaluation["result"], evaluation["truth"],
                           evaluation.get("mask"), caps)
    if inputs_vs_result is not None:
        ins, outs, caps = inputs_vs_result
        rep.add_images("Result rendered from input viewpoints",
                       *_interleave(ins, outs, [(f"input {c}", f"result from {c}") for c in caps]))
    if color is not None:
        before, after, caps = color
        rep.add_images("Stage III a: colour adjustment of the selected views",
                       *_interleave(before, after, [(f"{c} before", f"{c} adjusted") for c in caps]))
    if regions is not None:
        imgs, caps = regions
        rep.add_images("Regions cut out of the selected views (the other views contradict them)", list(imgs), list(caps),
                       note="Red: what the flows, the warp, the labels and the bake do not use of that view.")
    if aligned_pairs:
        before, after, caps = zip(*aligned_pairs)
        rep.add_images("Stage III c: aligned pairs (checkerboard of view i and view j brought into i)",
                       *_interleave(before, after, [(f"{c}: before the warp", f"{c}: after the warp") for c in caps]),
                       note="Tiles alternate between the two views: edges that break at tile borders are misaligned.")
    if alternation:
        rep.add_table("Alternation of Stage III and IV", list(alternation))
        keys = [k for k in alternation[0] if k != "iteration"]
        rep.add_plot("Alternation, per iteration", {k: [row.get(k) for row in alternation] for k in keys})
    met = metrics
    if met is None and evaluation is not None:
        met = {k: evaluation[k] for k in ("psnr", "ssim") if k in evaluation}
    if met:
        rep.add_table("Metrics", met)
    if timings:
        rep.add_timings(timings)
    return rep.write(path)
