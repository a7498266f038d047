"""Mesh ingestion: load, validate and normalize triangle meshes.

Every supported file (OBJ, PLY, STL, OFF, GLB, glTF) is read with trimesh and flattened into
one :class:`Mesh`. A scene of several parts keeps each part's UVs and texture: parts are
concatenated, ``face_material`` says which entry of ``textures`` a face samples, and a part
with no texture image gets a 1x1 texture of its base colour.

Rendering happens in an internal unit frame (bounding-box centre at the origin, bounding
sphere of radius 1); :attr:`Mesh.to_unit` is the similarity that maps input coordinates
there, and every output is written back in the input's own coordinates.
"""

from __future__ import annotations

import hashlib
import logging
import os
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import MeshError

log = logging.getLogger(__name__)

SUPPORTED_FORMATS = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
DEFAULT_MAX_FACES = 2_000_000


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh, optionally textured.

    Attributes
    ----------
    vertices : (V, 3) float64
        Vertex positions, in the input file's coordinates.
    faces : (F, 3) int64
        Vertex indices of each triangle, counter-clockwise seen from outside.
    uv : (V, 2) float64 or None
        Texture coordinates (OpenGL convention: v = 0 at the bottom row of the image).
    textures : tuple of (H, W, 3) uint8 sRGB
        One image per material; empty when the mesh has no texture.
    face_material : (F,) int32 or None
        Index into ``textures`` of each face; None when untextured.
    to_unit : (4, 4) float64
        Similarity from input coordinates to the unit frame used for rendering.
    source : str
        Where the mesh came from (path or a procedural name).
    missing_textures : tuple of str
        Texture images the file's materials name but that could not be found (loaded with
        ``missing_texture="warn"``; those parts carry their material's base colour instead).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    textures: tuple = ()
    face_material: np.ndarray | None = None
    to_unit: np.ndarray = field(default_factory=lambda: np.eye(4))
    source: str = ""
    missing_textures: tuple = ()

    @property
    def n_faces(self) -> int:
        return int(len(self.faces))

    @property
    def has_texture(self) -> bool:
        return self.uv is not None and len(self.textures) > 0 and self.face_material is not None

    @property
    def unit_vertices(self) -> np.ndarray:
        """(V, 3) float64 vertices in the unit frame."""
        return self.vertices @ self.to_unit[:3, :3].T + self.to_unit[:3, 3]

    def from_unit(self, X: np.ndarray) -> np.ndarray:
        """Map (..., 3) points from the unit frame back to input coordinates."""
        inv = np.linalg.inv(self.to_unit)
        return np.asarray(X) @ inv[:3, :3].T + inv[:3, 3]

    def face_normals(self, unit: bool = True) -> np.ndarray:
        """(F, 3) float64 unit face normals (in the unit frame by default)."""
        V = self.unit_vertices if unit else self.vertices
        tri = V[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.maximum(norm, 1e-30)

    def vertex_normals(self, unit: bool = True) -> np.ndarray:
        """(V, 3) float64 area-weighted unit vertex normals (in the unit frame by default; a
        vertex in no face gets +z). See :func:`vertex_normals`."""
        return vertex_normals(self.unit_vertices if unit else self.vertices, self.faces)

    def face_areas(self, unit: bool = True) -> np.ndarray:
        """(F,) float64 triangle areas."""
        V = self.unit_vertices if unit else self.vertices
        tri = V[self.faces]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    def fingerprint(self) -> str:
        """A stable hash of geometry, UVs and textures (hex, 16 chars)."""
        h = hashlib.sha256()
        for a in (self.vertices, self.faces, self.uv, self.face_material, *self.textures):
            if a is not None:
                a = np.ascontiguousarray(a)
                h.update(str(a.dtype).encode() + str(a.shape).encode())
                h.update(a.tobytes())
        return h.hexdigest()[:16]

    def without_texture(self) -> "Mesh":
        """The same geometry with UVs kept but textures dropped (what a user would texture)."""
        return replace(self, textures=(), face_material=None)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals: the sum of the (un-normalized, length = twice the
    area) normals of the faces around each vertex, normalized.

    Parameters
    ----------
    vertices : (V, 3) float array
    faces : (F, 3) integer array, counter-clockwise seen from outside

    Returns
    -------
    (V, 3) float64 unit vectors; a vertex in no face (or whose faces cancel) gets +z.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    tri = V[F]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(V)
    for c in range(3):
        np.add.at(vn, F[:, c], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    out = vn / np.maximum(norm, 1e-300)
    out[norm[:, 0] <= 1e-30] = (0.0, 0.0, 1.0)
    return out


def load_mesh(
    path: str | os.PathLike,
    texture: str | os.PathLike | np.ndarray | None = None,
    max_faces: int = DEFAULT_MAX_FACES,
    missing_texture: str = "error",
) -> Mesh:
    """Load, validate and normalize a mesh file.

    Parameters
    ----------
    path
        OBJ, PLY, STL, OFF, GLB or glTF file.
    texture
        Optional image (path or (H, W, 3) uint8 sRGB) applied through the mesh's UVs, replacing
        any texture of the file (spot's OBJ names no MTL: pass ``spot_texture.png`` here).
    max_faces
        Refuse meshes with more faces than this.
    missing_texture
        What to do when an OBJ's MTL file, or a texture image it names, is missing:
        ``"error"`` (raise :class:`MeshError`) or ``"warn"`` (log a warning, record the names in
        :attr:`Mesh.missing_textures`, and give those parts their material's base colour).
        Ignored when ``texture`` is given (it replaces the file's textures).

    Raises
    ------
    MeshError
        Missing, empty or unreadable file, a directory, unsupported format, no faces, non-finite
        vertices, indices out of range, all faces degenerate, more faces than ``max_faces``, a
        missing MTL texture (unless ``missing_texture="warn"``).
    """
    import trimesh

    p = Path(path)
    if not p.exists():
        raise MeshError(f"mesh file not found: {p}")
    check_mesh_file(p)
    ext = p.suffix.lower()
    if missing_texture not in ("error", "warn"):
        raise MeshError(f"missing_texture must be 'error' or 'warn', got {missing_texture!r}")
    missing: list[str] = []
    if ext == ".obj" and texture is None:
        missing = missing_obj_textures(p)
        if missing and missing_texture == "error":
            raise MeshError(f"mesh {p}: {missing[0]}" + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
                            + "; put the file there, give --texture IMAGE, or allow it (--allow-missing-texture)")
        for m in missing:
            log.warning("mesh %s: %s; those faces get the material's base colour", p, m)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scene = trimesh.load(str(p), force="scene", process=False)
    except IndexError as exc:  # trimesh indexing past its arrays: bad indices or a truncated file
        raise MeshError(f"cannot read mesh {p}: indices out of range or a truncated {ext[1:].upper()} file ({exc})") from None
    except Exception as exc:  # trimesh raises many types; all mean "unreadable"
        raise MeshError(f"cannot read mesh {p}: it is not a valid {ext[1:].upper()} file "
                        f"({type(exc).__name__}: {exc})") from None

    names_mtl = True
    if ext == ".obj":
        with open(p, "rb") as fh:
            names_mtl = b"mtllib" in fh.read()

    parts = []
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry.get(geom_name)
        if geom is None or not hasattr(geom, "faces") or geom.faces is None or len(geom.faces) == 0:
            continue
        parts.append((np.asarray(transform, dtype=np.float64), geom))
    if not parts:
        raise MeshError(f"mesh {p} has no faces")

    verts, faces, uvs, fmat, textures = [], [], [], [], []
    any_uv = False
    offset = 0
    for transform, geom in parts:
        V = np.asarray(geom.vertices, dtype=np.float64)
        F = np.asarray(geom.faces)
        if F.ndim != 2 or F.shape[1] != 3:
            raise MeshError(f"mesh {p}: faces must be triangles, got shape {F.shape}")
        V = V @ transform[:3, :3].T + transform[:3, 3]
        uv, img = _part_texture(geom, names_mtl)
        any_uv |= uv is not None
        verts.append(V)
        faces.append(F.astype(np.int64) + offset)
        uvs.append(uv if uv is not None else np.zeros((len(V), 2)))
        fmat.append(np.full(len(F), len(textures), dtype=np.int32))
        textures.append(img)
        offset += len(V)

    V = np.concatenate(verts)
    F = np.concatenate(faces)
    if ext == ".obj" and texture is None and not missing:
        named = obj_texture_files(p)
        if named and not any(_has_image(g) for _, g in parts):
            # on disk, but the OBJ reader dropped it (trimesh takes no map_Kd options): the same
            # silent fallback to the base colour as a missing file
            missing = [f"texture {n!r} named in {m} could not be loaded (map_Kd options such as -s or -bm "
                       "are not supported; remove them)" for m, n in named]
            if missing_texture == "error":
                raise MeshError(f"mesh {p}: {missing[0]}" + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
            for m in missing:
                log.warning("mesh %s: %s; those faces get the material's base colour", p, m)
    if texture is not None:
        if not any_uv:
            raise MeshError(f"mesh {p} has no UV coordinates, so a texture image cannot be applied")
        img = load_image_rgb(texture) if not isinstance(texture, np.ndarray) else _as_rgb8(texture)
        textures = [img for _ in textures]
    has_tex = any_uv and any(t is not None for t in textures)
    uv = np.concatenate(uvs) if any_uv else None
    if has_tex:
        textures = [t if t is not None else np.full((1, 1, 3), 200, np.uint8) for t in textures]
        face_material = np.concatenate(fmat)
    else:
        textures, face_material = [], None
    m = validate_mesh(V, F, uv=uv, textures=tuple(textures), face_material=face_material, max_faces=max_faces, source=str(p))
    return replace(m, missing_textures=tuple(missing)) if missing else m


def describe_up_axis(path: str | os.PathLike, up: str) -> str:
    """One line saying which axis of the mesh file is taken as up (``rig.up``) and why: glTF
    is Y-up by its specification; other formats carry no up axis, so ``--up`` decides."""
    ext = Path(path).suffix.lower()
    if ext in (".glb", ".gltf"):
        return f"up axis: {up} (glTF is Y-up by its specification)" if up == "+y" else f"up axis: {up} (set in the config; glTF is Y-up by its specification)"
    if up == "+y":
        return f"up axis: +y (the default; {ext[1:].upper() or 'this'} files carry none: pass --up z for a Z-up file)"
    return f"up axis: {up}"


def check_mesh_file(path: str | os.PathLike) -> Path:
    """Cheap checks of a mesh path before anything is read: it exists, is a file (not a
    directory), is not empty and has a supported extension. Raises :class:`MeshError`."""
    p = Path(path)
    if not p.exists():
        raise MeshError(f"mesh file not found: {p}")
    if p.is_dir():
        raise MeshError(f"mesh path {p} is a directory; expected a mesh file ({', '.join(SUPPORTED_FORMATS)})")
    if not p.is_file():
        raise MeshError(f"mesh path is not a regular file: {p}")
    ext = p.suffix.lower()
    if ext not in SUPPORTED_FORMATS:
        raise MeshError(f"unsupported mesh format {ext or '(none)'!r} for {p}; expected one of {', '.join(SUPPORTED_FORMATS)}")
    if p.stat().st_size == 0:
        raise MeshError(f"mesh file {p} is empty (0 bytes)")
    return p


def check_obj_vertices(path: str | os.PathLike) -> None:
    """A quick scan of an OBJ file's vertex lines for non-finite coordinates, before any mesh
    library is imported (a bad file is refused in a fraction of a second; the full validation
    of :func:`load_mesh` says the same). Other formats, and OBJ files over 512 MB, pass.
    Raises :class:`MeshError` naming how many vertices are bad and the first one's index."""
    import re

    p = Path(path)
    if p.suffix.lower() != ".obj" or p.stat().st_size > 512 * 2**20:
        return
    data = p.read_bytes()
    vertex = rb"(?m)^[ \t]*v[ \t]+"
    bad_vertex = re.compile(vertex + rb"[^\r\n#]*\b[-+]?(?i:nan|inf)")
    first = bad_vertex.search(data)
    if first is None:
        return
    n_bad = sum(1 for _ in bad_vertex.finditer(data))
    index = sum(1 for _ in re.finditer(vertex, data[: first.start()]))
    raise MeshError(f"{p}: {n_bad} vertices are not finite (first at index {index})")


def _obj_statement(line: str, key: str) -> str | None:
    """The argument of an OBJ/MTL statement ``key ARG...`` (spaces in ARG kept), or None."""
    parts = line.strip().split(None, 1)
    if len(parts) == 2 and parts[0] == key:
        return parts[1].strip()
    return None


def _map_file(arg: str) -> str:
    """The file name of an MTL ``map_Kd [-options] FILE`` argument."""
    toks = arg.split()
    if not toks or not toks[0].startswith("-"):
        return arg  # a plain name, maybe with spaces ("fuze uv.jpg")
    # options take 1-3 numeric values, or 'on'/'off'; the file is what follows them
    i = 0
    while i < len(toks) and toks[i].startswith("-"):
        i += 1
        while i < len(toks) - 1 and (toks[i] in ("on", "off") or _is_number(toks[i])):
            i += 1
    return " ".join(toks[i:])


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _has_image(geom) -> bool:
    mat = getattr(getattr(geom, "visual", None), "material", None)
    return mat is not None and (getattr(mat, "image", None) is not None or getattr(mat, "baseColorTexture", None) is not None)


def _obj_maps(path: Path):
    """(mtllib name, MTL path or None, [(map_Kd file, found on disk)]) for each mtllib of an OBJ."""
    with open(path, "r", errors="replace") as fh:
        libs = [a for a in (_obj_statement(line, "mtllib") for line in fh if line.startswith("mtllib")) if a]
    out = []
    for lib in libs:
        mtl = path.parent / lib
        if not mtl.is_file():
            out.append((lib, None, []))
            continue
        maps = []
        with open(mtl, "r", errors="replace") as fh:
            for line in fh:
                arg = _obj_statement(line, "map_Kd")
                if arg is None:
                    continue
                name = _map_file(arg).replace("\\", "/")
                # trimesh also finds an image by its bare name beside the MTL or the OBJ
                here = (mtl.parent / name, path.parent / name, mtl.parent / Path(name).name, path.parent / Path(name).name)
                if name:
                    maps.append((name, any(c.is_file() for c in here)))
        out.append((lib, mtl, maps))
    return out


def obj_texture_files(path: str | os.PathLike) -> list[tuple[str, str]]:
    """``(MTL file name, image name)`` of every ``map_Kd`` image of an OBJ that exists on disk."""
    return [(mtl.name, n) for _, mtl, maps in _obj_maps(Path(path)) if mtl is not None for n, ok in maps if ok]


def missing_obj_textures(path: str | os.PathLike) -> list[str]:
    """What an OBJ names but lacks: one line per ``mtllib`` file that does not exist and per
    ``map_Kd`` image (relative to its MTL file) that does not exist. Empty when all is there.

    trimesh drops a missing texture without a word (the part becomes its material's base
    colour, white for most exporters), which would silently change a synthetic ground truth.
    """
    out: list[str] = []
    for lib, mtl, maps in _obj_maps(Path(path)):
        if mtl is None:
            out.append(f"its material file {lib!r} is missing")
            continue
        out += [f"texture {n!r} named in {mtl.name} is missing" for n, ok in maps if not ok]
    return out


def _part_texture(geom, names_mtl: bool) -> tuple[np.ndarray | None, np.ndarray | None]:
    """UVs (V, 2) and texture image (H, W, 3) uint8 of one trimesh part, or Nones."""
    visual = getattr(geom, "visual", None)
    if visual is None or getattr(visual, "kind", None) != "texture":
        return None, None
    uv = getattr(visual, "uv", None)
    mat = getattr(visual, "material", None)
    img = None
    if mat is not None and names_mtl:
        img = getattr(mat, "baseColorTexture", None)
        if img is None:
            img = getattr(mat, "image", None)
        if img is None:
            color = getattr(mat, "baseColorFactor", None)
            if color is None:
                color = getattr(mat, "diffuse", None)
            if color is not None:
                c = np.asarray(color, dtype=np.float64).reshape(-1)[:3]
                c = c * 255.0 if c.max() <= 1.0 and c.dtype.kind == "f" else c
                img = np.clip(c, 0, 255).astype(np.uint8).reshape(1, 1, 3)
    if img is not None and not isinstance(img, np.ndarray):
        img = np.asarray(img.convert("RGB"))
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape != (len(geom.vertices), 2):
            uv = None
    return uv, img


def validate_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray | None = None,
    textures: tuple = (),
    face_material: np.ndarray | None = None,
    max_faces: int = DEFAULT_MAX_FACES,
    source: str = "",
) -> Mesh:
    """Check arrays, drop degenerate faces (with a warning) and compute the unit transform.

    Raises :class:`MeshError` naming ``source`` for every refused input.
    """
    where = source or "mesh"
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
        raise MeshError(f"{where}: vertices must have shape (V, 3) with V > 0, got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise MeshError(f"{where}: no faces (faces array has shape {F.shape})")
    if F.dtype.kind not in "iu":
        raise MeshError(f"{where}: face indices must be integers, got dtype {F.dtype}")
    F = F.astype(np.int64)
    if len(F) > max_faces:
        raise MeshError(f"{where}: {len(F)} faces exceeds the limit of {max_faces} (raise max_faces to allow it)")
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        raise MeshError(f"{where}: {int(bad.sum())} vertices are not finite (first at index {int(np.flatnonzero(bad)[0])})")
    if F.min() < 0 or F.max() >= len(V):
        raise MeshError(f"{where}: face indices out of range [0, {len(V) - 1}]: min {F.min()}, max {F.max()}")
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape != (len(V), 2) or not np.isfinite(uv).all():
            raise MeshError(f"{where}: UVs must be finite with shape ({len(V)}, 2), got {uv.shape}")

    tri = V[F]
    extent = float(np.linalg.norm(V.max(0) - V.min(0)))
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    degenerate = repeated | (area2 <= (1e-12 * max(extent, 1e-300) ** 2))
    if degenerate.all():
        raise MeshError(f"{where}: all {len(F)} faces are degenerate (zero area)")
    if degenerate.any():
        n = int(degenerate.sum())
        msg = f"{where}: dropped {n} degenerate face(s) of {len(F)}"
        warnings.warn(msg, stacklevel=2)
        log.warning(msg)
        F = F[~degenerate]
        if face_material is not None:
            face_material = np.asarray(face_material)[~degenerate]

    lo, hi = V.min(0), V.max(0)
    center = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(V - center, axis=1).max())
    if radius <= 0:
        raise MeshError(f"{where}: all vertices coincide")
    to_unit = np.eye(4)
    to_unit[:3, :3] *= 1.0 / radius
    to_unit[:3, 3] = -center / radius
    fm = None if face_material is None else np.asarray(face_material, dtype=np.int32)
    tex = tuple(_as_rgb8(t) for t in textures)
    if fm is not None and (len(tex) == 0 or fm.min() < 0 or fm.max() >= len(tex)):
        raise MeshError(f"{where}: face_material indexes {len(tex)} textures out of range")
    return Mesh(V, F, uv=uv, textures=tex, face_material=fm, to_unit=to_unit, source=source)


def load_image_rgb(path: str | os.PathLike, max_pixels: int | None = None) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 sRGB; raise :class:`MeshError` when unreadable."""
    from PIL import Image

    p = Path(path)
    if not p.is_file():
        raise MeshError(f"image file not found: {p}")
    try:
        with Image.open(p) as im:
            if max_pixels is not None and im.width * im.height > max_pixels:
                raise MeshError(f"image {p} has {im.width}x{im.height} pixels, over the limit of {max_pixels}")
            return np.asarray(im.convert("RGB"))
    except MeshError:
        raise
    except Exception as exc:
        raise MeshError(f"cannot decode image {p}: {exc}") from None


def _as_rgb8(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise MeshError(f"texture must be (H, W, 3) or (H, W, 4), got {a.shape}")
    a = a[..., :3]
    if a.dtype != np.uint8:
        if a.dtype.kind == "f":
            a = np.clip(np.round(a * 255.0), 0, 255)
        a = a.astype(np.uint8)
    return np.ascontiguousarray(a)
