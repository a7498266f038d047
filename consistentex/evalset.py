"""The evaluation set: a seeded manifest of synthetic cases over shared and procedural meshes.

:func:`write_evalset` writes, into one folder (everything the manifest names lies inside it):

- ``meshes/procedural/``: blobs and tori (:func:`consistentex.procedural.procedural_mesh`, with
  spherical / toroidal UVs), OBJ;
- ``textures/``: their ground-truth images, ``flat`` (one colour with faint noise, or four flat
  tiles: the case where averaging looks best and a texel-exact bake matters) or ``detailed``
  (:func:`consistentex.procedural.procedural_texture_image`: stripes, checkers, noise, glyphs);
  meshes without an image get the procedural solid texture of :mod:`consistentex.synthetic`;
- ``meshes/shared/<name>``: symbolic links to the shared meshes' folders (when ``meshes_dir`` is
  given), so their textures and MTL files resolve; nothing is copied;
- ``manifest.csv``: one row per case.

Every case is synthetic, with exactly one of the paper's three inconsistencies switched on
(``content`` changes, ``illumination`` fields, geometric ``drift``) at one of three severities,
the others off, and its own seed. Case ``i`` takes shape ``i mod S`` and inconsistency
``(i // S + i mod S) mod 9`` (of the 3 x 3 kinds and severities), so the first cases already
cover many shapes and kinds and no (shape, inconsistency) pair repeats within ``9 S`` cases;
the first ``n`` cases of a longer set are the ``n``-case set (CI runs 6 of the same 300).

Pure apart from the files it writes; deterministic for a given ``seed``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .fileio import atomic_write, png_bytes
from .manifest import write_manifest_csv

#: Severities of each inconsistency (low, mid, high) and the config keys that set them; the
#: paper-default perturbation sets all three at once, each case here isolates one.
INCONSISTENCIES = {
    "content": ("perturb.content_severity", (0.3, 0.6, 0.9)),
    "illumination": ("perturb.illumination_severity", (0.1, 0.25, 0.4)),
    "drift": ("perturb.drift_px", (1.0, 3.0, 5.0)),
}
_OFF = {"content": "perturb.content_severity=0", "illumination": "perturb.illumination_severity=0",
        "drift": "perturb.drift_px=0"}
#: Shared meshes used (folder, mesh file, texture to pass or None). Textured ones are their own
#: ground truth; the others get a procedural texture (through their UVs when they have UVs).
SHARED = (
    ("fuze", "fuze.obj", None),
    ("duck", "Duck.glb", None),
    ("bell_pepper", "yellow_bell_pepper_no_stem_low.gltf", None),
    ("spot", "spot_triangulated.obj", "spot_texture.png"),
    ("suzanne", "suzanne.obj", None),
    ("box_textured", "BoxTextured.glb", None),
    ("bunny_uv", "bunny_with_uv.obj", "@detailed"),
    ("milk_truck", "CesiumMilkTruck.glb", None),
    ("teapot", "teapot.obj", None),
    ("mug", "mug.obj", None),
)


@dataclass(frozen=True)
class Shape:
    """One mesh of the set: its manifest path, its texture path (or None), a short description."""

    mesh: str
    texture: str | None
    kind: str


def _flat_texture(size: int, seed: int, tiles: bool) -> np.ndarray:
    rng = np.random.default_rng([seed, 11])
    if not tiles:
        base = rng.integers(40, 220, 3)
        img = base[None, None, :] + rng.normal(0, 1.5, (size, size, 3))
    else:
        cols = rng.integers(30, 230, (4, 3))
        yy, xx = np.mgrid[:size, :size]
        img = cols[(yy >= size // 2).astype(int) * 2 + (xx >= size // 2).astype(int)].astype(float)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _procedural_shapes(folder: Path, n: int, tex_size: int) -> list[Shape]:
    import trimesh

    from .procedural import procedural_mesh, procedural_texture_image

    (folder / "meshes" / "procedural").mkdir(parents=True, exist_ok=True)
    (folder / "textures").mkdir(parents=True, exist_ok=True)
    out = []
    textures = ("flat", "detailed", "solid", "tiles")
    for k in range(n):
        kind = ("blob", "torus")[k % 2]
        tex = textures[(k // 2) % len(textures)]
        sub = 3 + (k // 8) % 2
        V, F, UV = procedural_mesh(kind, subdivisions=sub, seed=k, amplitude=0.15 + 0.05 * (k % 4), with_uv=True)
        name = f"{kind}{k:02d}"
        mesh_rel = f"meshes/procedural/{name}.obj"
        path = folder / mesh_rel
        if not path.exists():
            vis = trimesh.visual.TextureVisuals(uv=UV)
            data = trimesh.Trimesh(V, F, visual=vis, process=False).export(file_type="obj", include_texture=False)
            atomic_write(path, data)
        tex_rel = None
        if tex != "solid":
            tex_rel = f"textures/{name}_{tex}.png"
            if not (folder / tex_rel).exists():
                img = (procedural_texture_image(tex_size, seed=k) if tex == "detailed"
                       else _flat_texture(tex_size, k, tiles=tex == "tiles"))
                atomic_write(folder / tex_rel, png_bytes(img))
        out.append(Shape(mesh_rel, tex_rel, f"{kind} ({len(F)} faces), {tex} texture"))
    return out


def _shared_shapes(folder: Path, meshes_dir: Path, tex_size: int) -> list[Shape]:
    from .procedural import procedural_texture_image

    out = []
    (folder / "meshes" / "shared").mkdir(parents=True, exist_ok=True)
    for name, mesh, tex in SHARED:
        src = meshes_dir / name
        if not (src / mesh).exists():
            continue
        link = folder / "meshes" / "shared" / name
        if not link.exists() and not link.is_symlink():
            os.symlink(src.resolve(), link, target_is_directory=True)
        tex_rel = None
        if tex == "@detailed":
            tex_rel = f"textures/{name}_detailed.png"
            if not (folder / tex_rel).exists():
                (folder / "textures").mkdir(parents=True, exist_ok=True)
                atomic_write(folder / tex_rel, png_bytes(procedural_texture_image(tex_size, seed=len(out) + 100)))
        elif tex is not None:
            tex_rel = f"meshes/shared/{name}/{tex}"
        out.append(Shape(f"meshes/shared/{name}/{mesh}", tex_rel, f"shared {name}"))
    return out


def interleave(shared: list[Shape], procedural: list[Shape]) -> list[Shape]:
    """Shapes in the set's order: procedural and shared alternating (cheap, varied ones first)."""
    out: list[Shape] = []
    for k in range(max(len(shared), len(procedural))):
        if k < len(procedural):
            out.append(procedural[k])
        if k < len(shared):
            out.append(shared[k])
    return out


def evalset_rows(shapes: list[Shape], n: int, seed: int = 0) -> list[dict]:
    """The first ``n`` cases over ``shapes`` (see the module docstring): manifest rows."""
    if not shapes:
        raise ValueError("no shapes for the evaluation set")
    kinds = [(k, i) for k in INCONSISTENCIES for i in range(3)]
    rows = []
    S = len(shapes)
    for i in range(n):
        r, q = i % S, i // S
        kind, level = kinds[(q + r) % len(kinds)]
        key, values = INCONSISTENCIES[kind]
        flags = [f"{key}={values[level]:g}"] + [v for k, v in _OFF.items() if k != kind]
        sh = shapes[r]
        rows.append({"id": f"c{i:03d}-{kind}{level + 1}", "mesh": sh.mesh, "synthetic": True,
                     "texture": sh.texture, "seed": seed + i, "flags": flags})
    return rows


def write_evalset(folder: str | os.PathLike, n: int = 300, meshes_dir: str | os.PathLike | None = None,
                  seed: int = 0, n_procedural: int = 24, texture_size: int = 512) -> Path:
    """Write the ``n``-case evaluation set into ``folder`` (see the module docstring); returns the
    path of its ``manifest.csv``. ``meshes_dir``: the shared meshes (``../shared/data/meshes``;
    None or missing: procedural meshes only). Files already there are kept (same seed, same
    content), so a set can be extended in place."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    procedural = _procedural_shapes(out, n_procedural, texture_size)
    shared = _shared_shapes(out, Path(meshes_dir), texture_size) if meshes_dir and Path(meshes_dir).is_dir() else []
    shapes = interleave(shared, procedural)
    return write_manifest_csv(out / "manifest.csv", evalset_rows(shapes, n, seed))


if __name__ == "__main__":  # python -m consistentex.evalset OUT [N] [MESHES_DIR]
    import sys

    args = sys.argv[1:]
    if not args:
        sys.exit("usage: python -m consistentex.evalset OUT [N=300] [MESHES_DIR]")
    p = write_evalset(args[0], int(args[1]) if len(args) > 1 else 300, args[2] if len(args) > 2 else None)
    print(p)
