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

Every case is synthetic, with its own seed and one *kind* of inconsistency (``kinds``): one of
the paper's three alone (``content`` changes, ``illumination`` fields, geometric ``drift``) at one
of three severities, the others off, or ``all`` three at once at :class:`PerturbConfig`'s default
severities (as in views made by diffusion).

The single cases: the chosen single kinds give ``K`` slots (kind x severity, 9 for the three);
single case ``j`` (id ``c007-drift2``, seed ``seed + j``) takes shape ``j mod S`` and slot
``(j // S + j mod S) mod K``, so the first cases already cover many shapes and kinds and no
(shape, slot) pair repeats within ``K S`` of them. The default kinds (the three alone) give the
300-case set as it has always been; the first ``n`` cases of a longer set are the ``n``-case set
(CI runs 6 of the same 300).

With ``all`` and ``k`` single kinds, every ``(k + 1)``-th case is an ``all`` case, so each kind
gets an equal share. ``all`` case ``m`` (id ``a002-all``, seed ``seed`` + :data:`ALL_SEED_OFFSET`
+ ``m``) takes shape ``m mod S``: they go through every shape (flat, tiled, detailed, solid and
shared textures) in turn. The single cases in between are the rows, ids and seeds of the set
without ``all``: ``--kinds single,all`` extends the 300-case set's first rows, renaming none.

``size`` (``--size``) puts ``rig.width`` and ``rig.height`` into every row's ``flags``; a row's flags
come after a sweep's ``--set``, so they then win over it. Without it, the sweep's settings decide.

Command line (``-h`` for every flag)::

    python -m consistentex.evalset evalset 300 ../shared/data/meshes       # the 300-case set
    python -m consistentex.evalset evalset60 --n 60 --size 192 --kinds single,all \
        --meshes ../shared/data/meshes   # 60 cases at 192 px: each kind alone at 3 severities, and all 3

Pure apart from the files it writes; deterministic for a given ``seed``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .fileio import atomic_write, png_bytes
from .manifest import write_manifest_csv

#: Severities of each inconsistency (low, mid, high) and the config keys that set them; the
#: paper-default perturbation sets all three at once (kind ``all``), the other kinds isolate one.
INCONSISTENCIES = {
    "content": ("perturb.content_severity", (0.3, 0.6, 0.9)),
    "illumination": ("perturb.illumination_severity", (0.1, 0.25, 0.4)),
    "drift": ("perturb.drift_px", (1.0, 3.0, 5.0)),
}
_OFF = {"content": "perturb.content_severity=0", "illumination": "perturb.illumination_severity=0",
        "drift": "perturb.drift_px=0"}
#: Every kind of case, in slot order: the three inconsistencies alone, then all three at once.
KINDS = (*INCONSISTENCIES, "all")
#: The kinds of the 300-case set (each inconsistency alone).
DEFAULT_KINDS = tuple(INCONSISTENCIES)
#: The seeds of the ``all`` cases start here (after ``seed``), apart from the single cases' seeds.
ALL_SEED_OFFSET = 100000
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


def parse_kinds(kinds) -> tuple[str, ...]:
    """The kinds named by ``kinds`` (a string split at commas or spaces, or a list; ``single`` stands
    for the three alone), in :data:`KINDS` order. Raises :class:`InputError` for an unknown name."""
    names = re.split(r"[\s,]+", kinds.strip()) if isinstance(kinds, str) else [str(k).strip() for k in kinds]
    chosen = set()
    for k in filter(None, names):
        if k == "single":
            chosen.update(INCONSISTENCIES)
        elif k in KINDS:
            chosen.add(k)
        else:
            raise InputError(f"unknown kind {k!r}; expected some of {', '.join(KINDS)} or single")
    if not chosen:
        raise InputError(f"no kinds given; expected some of {', '.join(KINDS)} or single")
    return tuple(k for k in KINDS if k in chosen)


def _all_flags() -> list[str]:
    from .perturb import PerturbConfig

    fields = PerturbConfig.model_fields
    return [f"{key}={fields[key.split('.', 1)[1]].default:g}" for key, _ in INCONSISTENCIES.values()]


def evalset_rows(shapes: list[Shape], n: int, seed: int = 0, kinds=DEFAULT_KINDS, size: int | None = None) -> list[dict]:
    """The first ``n`` cases over ``shapes`` with these ``kinds``, at ``size`` px when given (see the
    module docstring): manifest rows."""
    if not shapes:
        raise InputError("no shapes for the evaluation set")
    if size is not None and not 16 <= int(size) <= 8192:
        raise InputError(f"size must be 16 to 8192 px, got {size}")
    kinds = parse_kinds(kinds)
    slots = [(k, level) for k in kinds if k != "all" for level in range(3)]
    every = len(kinds) if "all" in kinds else 0   # every `every`-th case is an 'all' case (0: none)
    rig = [f"rig.width={int(size)}", f"rig.height={int(size)}"] if size is not None else []
    rows = []
    S = len(shapes)
    j = m = 0  # single cases, 'all' cases so far
    for i in range(n):
        if every and i % every == every - 1:
            sh = shapes[m % S]
            rows.append({"id": f"a{m:03d}-all", "mesh": sh.mesh, "synthetic": True, "texture": sh.texture,
                         "seed": seed + ALL_SEED_OFFSET + m, "flags": rig + _all_flags()})
            m += 1
            continue
        r, q = j % S, j // S
        kind, level = slots[(q + r) % len(slots)]
        key, values = INCONSISTENCIES[kind]
        flags = [f"{key}={values[level]:g}"] + [v for k, v in _OFF.items() if k != kind]
        sh = shapes[r]
        rows.append({"id": f"c{j:03d}-{kind}{level + 1}", "mesh": sh.mesh, "synthetic": True,
                     "texture": sh.texture, "seed": seed + j, "flags": rig + flags})
        j += 1
    return rows


def inconsistency_of(perturb: dict) -> tuple[str, str]:
    """``(kind, severity)`` of a resolved ``perturb`` config section (a dict of
    :class:`PerturbConfig`'s fields): ``kind`` is the inconsistency switched on (``content``,
    ``illumination``, ``drift``), ``all`` for the three, ``content+drift`` and the like for two,
    ``none`` for none; ``severity`` its config value (``0.6``), or theirs joined by ``/`` in
    content, illumination, drift order (``0.9/0.25/3``); empty for ``none``."""
    from .perturb import PerturbConfig

    defaults = PerturbConfig.model_fields
    on = []
    for kind, (key, _) in INCONSISTENCIES.items():
        field = key.split(".", 1)[1]
        v = float(perturb.get(field, defaults[field].default))
        if kind == "content" and float(perturb.get("content_fraction", defaults["content_fraction"].default)) <= 0:
            v = 0.0
        if v > 0:
            on.append((kind, v))
    if not on:
        return "none", ""
    kind = "all" if len(on) == len(INCONSISTENCIES) else "+".join(k for k, _ in on)
    return kind, "/".join(f"{v:g}" for _, v in on)


def write_evalset(folder: str | os.PathLike, n: int = 300, meshes_dir: str | os.PathLike | None = None,
                  seed: int = 0, n_procedural: int = 24, texture_size: int = 512, kinds=DEFAULT_KINDS,
                  size: int | None = None) -> Path:
    """Write the ``n``-case evaluation set into ``folder`` (see the module docstring); returns the
    path of its ``manifest.csv``. ``meshes_dir``: the shared meshes (``../shared/data/meshes``;
    None or missing: procedural meshes only); ``kinds``: :func:`parse_kinds`; ``size``: the rig's
    width and height in every row's flags (None: none there). Files already there are kept (same
    seed, same content), so a set can be extended in place. Raises :class:`InputError`."""
    if int(n) < 1:
        raise InputError(f"the number of cases must be at least 1, got {n}")
    kinds = parse_kinds(kinds)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    procedural = _procedural_shapes(out, n_procedural, texture_size)
    shared = _shared_shapes(out, Path(meshes_dir), texture_size) if meshes_dir and Path(meshes_dir).is_dir() else []
    shapes = interleave(shared, procedural)
    return write_manifest_csv(out / "manifest.csv", evalset_rows(shapes, int(n), seed, kinds, size))


def main(argv: list[str] | None = None) -> int:
    """``python -m consistentex.evalset``: writes the set, prints its manifest's path; one line on
    stderr and exit code 2 for bad arguments."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(
        prog="python -m consistentex.evalset",
        description="Write a seeded evaluation set of synthetic cases (meshes, ground-truth textures,\n"
                    "manifest.csv) into OUT, for `consistentex sweep OUT/manifest.csv`.",
        epilog="examples:\n  python -m consistentex.evalset evalset 300 ../shared/data/meshes\n"
               "  python -m consistentex.evalset evalset60 --n 60 --size 192 --kinds single,all "
               "--meshes ../shared/data/meshes",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", metavar="OUT", help="folder of the set (made if missing; files there are kept)")
    ap.add_argument("n_pos", metavar="N", nargs="?", type=int, default=None, help="number of cases (as --n)")
    ap.add_argument("meshes_pos", metavar="MESHES_DIR", nargs="?", default=None, help="shared meshes (as --meshes)")
    ap.add_argument("--n", type=int, default=None, help="number of cases (default 300)")
    ap.add_argument("--meshes", metavar="DIR", default=None,
                    help="folder of the shared meshes, e.g. ../shared/data/meshes (default: procedural meshes only)")
    ap.add_argument("--size", metavar="PX", type=int, default=None,
                    help="rig.width and rig.height of every case, in its flags (they win over a sweep's --set); "
                         "default: none, the sweep's settings decide")
    ap.add_argument("--kinds", default=",".join(DEFAULT_KINDS),
                    help="kinds of cases, comma-separated: content, illumination, drift (each alone at three "
                         "severities), all (the three at once at the default severities), single (the three "
                         "alone); default %(default)s, the 300-case set")
    ap.add_argument("--seed", type=int, default=0, help="seed of case 0 (case i gets seed + i; default 0)")
    ap.add_argument("--texture-size", metavar="PX", type=int, default=512,
                    help="size of the ground-truth texture images (default 512)")
    a = ap.parse_args(argv)
    for flag, pos, opt in (("N", a.n_pos, a.n), ("MESHES_DIR", a.meshes_pos, a.meshes)):
        if pos is not None and opt is not None:
            ap.error(f"{flag} given twice (as an argument and as an option)")
    meshes = a.meshes if a.meshes is not None else a.meshes_pos
    if meshes is not None and not Path(meshes).is_dir():
        print(f"warning: meshes folder not found: {meshes}; procedural meshes only", file=sys.stderr)
    try:
        p = write_evalset(a.out, a.n if a.n is not None else a.n_pos if a.n_pos is not None else 300, meshes,
                          seed=a.seed, texture_size=a.texture_size, kinds=a.kinds, size=a.size)
    except (InputError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
