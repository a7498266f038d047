"""Procedural meshes and textures, so a demo and the tests need no data files.

Three generators, all deterministic functions of their arguments and a seed:

- :func:`procedural_mesh`: a closed triangle mesh ("blob": an icosphere displaced by a smooth
  random radial bump; "torus"), optionally with a per-vertex spherical / toroidal UV.
- :func:`solid_texture`: a 3D colour function (stripes, checker, spots, smooth noise, with hard
  edges), evaluated at surface points, so a mesh needs no UV to be "textured".
- :func:`procedural_texture_image` and :func:`pattern_image`: 2D images with detail (stripes,
  checker, text-like glyphs) for meshes that have UVs but no image, and the foreign patterns that
  :mod:`consistentex.perturb` pastes into views.

Hard edges are deliberate: blur and misalignment of a texture are then measurable.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

MESH_KINDS = ("blob", "torus")
PATTERN_KINDS = ("stripes", "checker", "noise", "glyphs")


def _rng(seed: int, *salt: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), *salt]))


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative int, got {seed!r}")
    return int(seed)


# --------------------------------------------------------------------------------------------
# meshes


def _radial_bump(directions: np.ndarray, rng: np.random.Generator, n_terms: int = 6) -> np.ndarray:
    """(V,) smooth function on the unit sphere: a sum of low-frequency plane waves, in [-1, 1]."""
    k = rng.normal(size=(n_terms, 3))
    k *= rng.uniform(1.0, 3.0, size=(n_terms, 1)) / np.linalg.norm(k, axis=1, keepdims=True)
    phase = rng.uniform(0, 2 * np.pi, size=n_terms)
    weight = rng.uniform(0.5, 1.0, size=n_terms)
    f = np.cos(directions @ k.T + phase) @ weight
    f -= f.mean()
    return f / max(np.abs(f).max(), 1e-12)


def _spherical_uv(directions: np.ndarray) -> np.ndarray:
    u = 0.5 + np.arctan2(directions[:, 1], directions[:, 0]) / (2 * np.pi)
    v = 0.5 + np.arcsin(np.clip(directions[:, 2], -1.0, 1.0)) / np.pi
    return np.stack([u, v], axis=1)


def procedural_mesh(
    kind: str = "blob",
    subdivisions: int = 4,
    seed: int = 0,
    *,
    amplitude: float = 0.25,
    with_uv: bool = False,
):
    """A closed, consistently wound (outward normals) triangle mesh in the unit frame.

    Parameters
    ----------
    kind : {"blob", "torus"}
        "blob": an icosphere whose radius is ``1 + amplitude * bump(direction)``, with ``bump`` a
        smooth random function of the direction (star-shaped, hence never self-intersecting).
        "torus": a torus around the z axis (major radius 1, minor 0.35), its tube radius modulated
        by ``amplitude`` times a smooth function of the two angles.
    subdivisions : int
        Resolution. Blob: icosphere subdivisions (3: 1280 faces, 4: 5120, 5: 20480). Torus:
        ``16 * 2**(subdivisions-2)`` major by half as many minor sections (4: 64x32 = 4096 faces,
        5: 128x64 = 16384).
    seed : int
        Seed of the bump function.
    amplitude : float
        Relative size of the bump, in [0, 0.6]; 0 gives a sphere / plain torus.
    with_uv : bool
        Also return a per-vertex UV. Blob: spherical (longitude, latitude); torus: (major angle,
        minor angle), both in [0, 1]. The UV is per vertex, so faces that cross the seam (u or
        v wrapping from 1 to 0) interpolate across the whole texture there.

    Returns
    -------
    vertices : (V, 3) float64
        Scaled so that the bounding sphere about the origin has radius 1.
    faces : (F, 3) int64
        Counter-clockwise seen from outside.
    uv : (V, 2) float64, only when ``with_uv``
        OpenGL convention (v = 0 at the bottom row of the image).
    """
    import trimesh

    if kind not in MESH_KINDS:
        raise InputError(f"procedural_mesh kind must be one of {MESH_KINDS}, got {kind!r}")
    if isinstance(subdivisions, bool) or not isinstance(subdivisions, (int, np.integer)) or not 1 <= subdivisions <= 6:
        raise InputError(f"subdivisions must be an int in [1, 6], got {subdivisions!r}")
    if not 0.0 <= float(amplitude) <= 0.6:
        raise InputError(f"amplitude must be in [0, 0.6], got {amplitude!r}")
    seed = _check_seed(seed)
    rng = _rng(seed, 101)

    if kind == "blob":
        sphere = trimesh.creation.icosphere(subdivisions=int(subdivisions))
        d = np.asarray(sphere.vertices, dtype=np.float64)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        r = 1.0 + float(amplitude) * _radial_bump(d, rng)
        vertices = d * r[:, None]
        faces = np.asarray(sphere.faces, dtype=np.int64)
        uv = _spherical_uv(d)
    else:
        major_r, minor_r = 1.0, 0.35
        n_major = 16 * 2 ** (int(subdivisions) - 2) if subdivisions >= 2 else 8
        n_minor = max(n_major // 2, 4)
        torus = trimesh.creation.torus(major_r, minor_r, major_sections=n_major, minor_sections=n_minor)
        v0 = np.asarray(torus.vertices, dtype=np.float64)
        faces = np.asarray(torus.faces, dtype=np.int64)
        theta = np.arctan2(v0[:, 1], v0[:, 0])  # around the z axis
        rho = np.hypot(v0[:, 0], v0[:, 1])
        phi = np.arctan2(v0[:, 2], rho - major_r)  # around the tube
        # Modulate the tube radius by a smooth periodic function of (theta, phi).
        a, b = rng.integers(1, 4, size=2), rng.integers(0, 3, size=2)
        ph = rng.uniform(0, 2 * np.pi, size=2)
        f = np.cos(a[0] * theta + b[0] * phi + ph[0]) + 0.5 * np.cos(a[1] * theta - b[1] * phi + ph[1])
        f /= 1.5
        tube = minor_r * (1.0 + 0.5 * float(amplitude) * f)
        ring = major_r + tube * np.cos(phi)
        vertices = np.stack([ring * np.cos(theta), ring * np.sin(theta), tube * np.sin(phi)], axis=1)
        uv = np.stack([(theta / (2 * np.pi)) % 1.0, (phi / (2 * np.pi)) % 1.0], axis=1)

    vertices = vertices / np.linalg.norm(vertices, axis=1).max()
    if with_uv:
        return vertices, faces, uv
    return vertices, faces


# --------------------------------------------------------------------------------------------
# 3D solid texture


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) float64 saturated, well separated sRGB colours in [0, 1]."""
    hues = (rng.uniform() + np.arange(n) / n + rng.uniform(-0.03, 0.03, size=n)) % 1.0
    sat = rng.uniform(0.55, 0.95, size=n)
    val = rng.uniform(0.45, 0.95, size=n)
    return _hsv_to_rgb(hues, sat, val)


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    i = np.floor(h * 6.0).astype(np.int64) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack(
        [np.stack(c, axis=-1) for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))]
    )  # (6, n, 3)
    return table[i, np.arange(len(h))]


def solid_texture(points: np.ndarray, seed: int = 0) -> np.ndarray:
    """Colour of a deterministic 3D procedural material at surface points.

    Layers, from back to front: a smooth colour field (sum of low-frequency 3D sinusoids),
    coloured stripes along a random direction (hard edges), a 3D checker (hard edges) blended in
    as light/dark modulation, and small round spots on a jittered lattice. No UV is needed: the
    colour is a function of position only.

    Parameters
    ----------
    points : (N, 3) float64
        Surface points in the unit frame (bounding sphere of radius 1).
    seed : int
        Picks the palette, directions and frequencies.

    Returns
    -------
    (N, 3) float32 sRGB in [0, 1]
    """
    P = np.asarray(points)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3), got {P.shape}")
    if not np.issubdtype(P.dtype, np.floating):
        raise InputError(f"points must be floating point, got dtype {P.dtype}")
    P = P.astype(np.float64)
    if not np.all(np.isfinite(P)):
        raise InputError("points must be finite, got NaN or inf")
    rng = _rng(_check_seed(seed), 202)
    pal = _palette(rng, 5)

    # Smooth field: blends between the first two palette colours.
    k = rng.normal(size=(4, 3)) * 2.0
    ph = rng.uniform(0, 2 * np.pi, size=4)
    smooth = 0.5 + 0.5 * np.tanh(1.5 * np.sin(P @ k.T + ph).mean(axis=1) * 2.0)
    color = pal[0] * (1 - smooth[:, None]) + pal[1] * smooth[:, None]

    # Stripes: bands of a warped coordinate along a random direction; 3 colours + background.
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    w = rng.normal(size=3) * 3.0
    s = (P @ n) * rng.uniform(5.0, 7.0) + 0.4 * np.sin(P @ w)
    band = np.floor(s).astype(np.int64) % 4
    frac = s - np.floor(s)
    in_stripe = (band < 3) & (frac < 0.55)
    color = np.where(in_stripe[:, None], pal[2 + np.clip(band, 0, 2)], color)

    # 3D checker along a random rotation: light/dark modulation.
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    cell = np.floor((P @ Q) * rng.uniform(3.5, 5.0)).astype(np.int64)
    checker = cell.sum(axis=1) % 2 == 0
    color = np.where(checker[:, None], color * 0.62, np.minimum(color * 1.08 + 0.04, 1.0))

    # Spots: small dark discs around a jittered lattice.
    freq = rng.uniform(9.0, 12.0)
    g = P * freq + rng.uniform(0, 1, size=3)
    nearest = np.floor(g) + 0.5
    spot = np.linalg.norm(g - nearest, axis=1) < 0.22
    color = np.where(spot[:, None], np.array([0.06, 0.05, 0.08]), color)

    return np.clip(color, 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------------------------
# 2D patterns and texture images


def pattern_image(height: int, width: int, seed: int = 0, kind: str | None = None) -> np.ndarray:
    """A 2D foreign pattern: stripes, checker, band-limited noise or text-like glyphs.

    Parameters
    ----------
    height, width : int
        Output size in pixels.
    seed : int
        Picks colours, frequencies, orientation (and the kind when ``kind`` is None).
    kind : {"stripes", "checker", "noise", "glyphs"} or None
        None: drawn from the seed.

    Returns
    -------
    (height, width, 3) float32 sRGB in [0, 1]
    """
    import cv2

    if kind is not None and kind not in PATTERN_KINDS:
        raise InputError(f"pattern kind must be one of {PATTERN_KINDS} or None, got {kind!r}")
    if int(height) < 1 or int(width) < 1:
        raise InputError(f"pattern size must be positive, got {height}x{width}")
    h, w = int(height), int(width)
    rng = _rng(_check_seed(seed), 303)
    if kind is None:
        kind = PATTERN_KINDS[int(rng.integers(len(PATTERN_KINDS)))]
    pal = _palette(rng, 3)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    period = rng.uniform(6.0, 14.0)  # pixels
    angle = rng.uniform(0, np.pi)
    if kind == "stripes":
        s = (xx * np.cos(angle) + yy * np.sin(angle)) / period
        idx = np.floor(s).astype(np.int64) % 3
        out = pal[idx]
    elif kind == "checker":
        u = (xx * np.cos(angle) + yy * np.sin(angle)) / period
        v = (-xx * np.sin(angle) + yy * np.cos(angle)) / period
        idx = (np.floor(u).astype(np.int64) + np.floor(v).astype(np.int64)) % 2
        out = pal[idx]
    elif kind == "noise":
        cells = max(2, int(round(max(h, w) / period)))
        coarse = rng.uniform(0, 1, size=(cells, cells, 3)).astype(np.float32)
        field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        out = pal[0] * (1 - field) + pal[1] * field
    else:  # glyphs: rows of random characters, like text
        canvas = np.empty((h, w, 3), dtype=np.uint8)  # cv2.putText draws on 8-bit images only
        canvas[:] = np.rint(pal[0] * 255.0).astype(np.uint8)
        scale = max(0.3, min(h, w) / 160.0)
        line = max(8, int(round(24 * scale)))
        letters = "ABCDEFGHJKLMNPRSTUVWXYZ0123456789#%&@"
        for row, y in enumerate(range(line, h + line, line)):
            text = "".join(letters[i] for i in rng.integers(len(letters), size=max(1, w // max(4, line // 2))))
            color = tuple(int(round(255.0 * c)) for c in pal[1 + row % 2])
            cv2.putText(canvas, text, (2, y - line // 5), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, color,
                        max(1, int(round(1.5 * scale))), cv2.LINE_8)
        out = canvas.astype(np.float32) / 255.0
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def procedural_texture_image(size: int = 512, seed: int = 0) -> np.ndarray:
    """A square texture with detail at several scales, for meshes with UVs but no image.

    A 4x4 grid of tiles, each a :func:`pattern_image` of a kind cycling through stripes, checker,
    noise and glyphs (so every region has hard edges or text-like detail), separated by thin
    dark lines.

    Parameters
    ----------
    size : int
        Width and height in pixels, >= 16.
    seed : int

    Returns
    -------
    (size, size, 3) uint8 sRGB
    """
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 16:
        raise InputError(f"texture size must be an int >= 16, got {size!r}")
    seed = _check_seed(seed)
    rng = _rng(seed, 404)
    size = int(size)
    img = np.zeros((size, size, 3), dtype=np.float32)
    edges = np.linspace(0, size, 5).round().astype(int)
    for i in range(4):
        for j in range(4):
            y0, y1, x0, x1 = edges[i], edges[i + 1], edges[j], edges[j + 1]
            kind = PATTERN_KINDS[(i + j + int(rng.integers(4))) % 4]
            img[y0:y1, x0:x1] = pattern_image(y1 - y0, x1 - x0, seed=int(rng.integers(2**31)), kind=kind)
    line = max(1, size // 256)
    for e in edges[1:-1]:
        img[e - line : e + line, :] = 0.05
        img[:, e - line : e + line] = 0.05
    return np.rint(img * 255.0).astype(np.uint8)
