"""Write textured meshes: binary glTF (GLB) and OBJ + MTL + PNG, in the input mesh's coordinates.

Both take one UV per vertex (an :class:`~consistentex.bake.atlas.Atlas`'s ``vertices, faces, uv``)
in the OpenGL convention of :mod:`consistentex.mesh` (``v = 0`` at the image bottom) and one
``(H, W, 3) uint8 sRGB`` texture.

* GLB: one mesh, one primitive (POSITION, NORMAL, TEXCOORD_0, uint16/uint32 indices), a PBR
  metallic-roughness material with ``metallicFactor 0`` and ``roughnessFactor 1`` whose
  ``baseColorTexture`` is the PNG (sRGB, as glTF requires for base colour), optionally
  ``KHR_materials_unlit``. glTF puts the texture origin at the top-left, so ``v`` is written as
  ``1 - v``. Positions are float32 (glTF has no float64 positions): they match the input to
  float32 precision (~6e-8 relative).
* OBJ: ``v``/``vt``/``vn`` with one shared index per corner (positions written with 17
  significant digits, exact), an MTL naming the PNG as ``map_Kd``; OBJ keeps the OpenGL ``v``.

Every file is written to a temporary name in its directory and renamed into place, so a crash
leaves either the old file or the complete new one; for OBJ the OBJ itself is renamed last.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from .errors import InputError
from .fileio import atomic_write, png_bytes
from .mesh import vertex_normals  # noqa: F401  (the one implementation; export_* take raw arrays)


def export_glb(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    texture: np.ndarray,
    normals: np.ndarray | None = None,
    unlit: bool = False,
    name: str = "consistentex",
) -> Path:
    """Write a textured mesh as a binary glTF 2.0 file.

    Parameters
    ----------
    path
        Output ``.glb`` file (parent directory must exist).
    vertices : (V, 3) float
        Positions in the input mesh's coordinates.
    faces : (F, 3) int
        Counter-clockwise triangles.
    uv : (V, 2) float
        Texture coordinates, OpenGL convention (``v = 0`` at the image bottom).
    texture : (H, W, 3) uint8 sRGB
        Base colour image.
    normals : (V, 3) float, optional
        Vertex normals; area-weighted face normals by default.
    unlit
        Add ``KHR_materials_unlit`` (viewers that support it show the texture without lighting).
    name
        Name of the mesh, node and material.

    Returns
    -------
    Path of the written file.
    """
    import pygltflib as gl

    V, F, UV, tex, N = _check(vertices, faces, uv, texture, normals)
    pos = V.astype(np.float32)
    nrm = N.astype(np.float32)
    tc = np.stack([UV[:, 0], 1.0 - UV[:, 1]], axis=1).astype(np.float32)  # glTF: origin top-left
    idx_type = np.uint16 if len(V) < 65535 else np.uint32
    idx = F.astype(idx_type).reshape(-1)
    png = png_bytes(tex)

    blob = bytearray()
    views = []

    def add_view(data: bytes, target: int | None) -> int:
        while len(blob) % 4:
            blob.append(0)
        views.append(gl.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(data)
        return len(views) - 1

    v_pos = add_view(pos.tobytes(), gl.ARRAY_BUFFER)
    v_nrm = add_view(nrm.tobytes(), gl.ARRAY_BUFFER)
    v_tc = add_view(tc.tobytes(), gl.ARRAY_BUFFER)
    v_idx = add_view(idx.tobytes(), gl.ELEMENT_ARRAY_BUFFER)
    v_img = add_view(png, None)
    while len(blob) % 4:
        blob.append(0)

    accessors = [
        gl.Accessor(bufferView=v_pos, componentType=gl.FLOAT, count=len(pos), type=gl.VEC3,
                    min=[float(x) for x in pos.min(0)], max=[float(x) for x in pos.max(0)]),
        gl.Accessor(bufferView=v_nrm, componentType=gl.FLOAT, count=len(nrm), type=gl.VEC3),
        gl.Accessor(bufferView=v_tc, componentType=gl.FLOAT, count=len(tc), type=gl.VEC2),
        gl.Accessor(bufferView=v_idx, componentType=gl.UNSIGNED_SHORT if idx_type == np.uint16 else gl.UNSIGNED_INT,
                    count=len(idx), type=gl.SCALAR, min=[int(idx.min())], max=[int(idx.max())]),
    ]
    material = gl.Material(
        name=name,
        pbrMetallicRoughness=gl.PbrMetallicRoughness(
            baseColorTexture=gl.TextureInfo(index=0, texCoord=0), baseColorFactor=[1.0, 1.0, 1.0, 1.0],
            metallicFactor=0.0, roughnessFactor=1.0,
        ),
        doubleSided=False,
        alphaMode=gl.OPAQUE,
    )
    extensions_used = []
    if unlit:
        material.extensions = {"KHR_materials_unlit": {}}
        extensions_used.append("KHR_materials_unlit")
    gltf = gl.GLTF2(
        asset=gl.Asset(version="2.0", generator="consistentex"),
        scene=0,
        scenes=[gl.Scene(nodes=[0])],
        nodes=[gl.Node(mesh=0, name=name)],
        meshes=[gl.Mesh(name=name, primitives=[gl.Primitive(
            attributes=gl.Attributes(POSITION=0, NORMAL=1, TEXCOORD_0=2), indices=3, material=0, mode=gl.TRIANGLES)])],
        materials=[material],
        textures=[gl.Texture(sampler=0, source=0)],
        samplers=[gl.Sampler(magFilter=gl.LINEAR, minFilter=gl.LINEAR_MIPMAP_LINEAR, wrapS=gl.REPEAT, wrapT=gl.REPEAT)],
        images=[gl.Image(bufferView=v_img, mimeType="image/png")],
        accessors=accessors,
        bufferViews=views,
        buffers=[gl.Buffer(byteLength=len(blob))],
        extensionsUsed=extensions_used,
    )
    gltf.set_binary_blob(bytes(blob))
    data = b"".join(gltf.save_to_bytes())
    out = Path(path)
    atomic_write(out, data)
    return out


def export_obj(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    texture: np.ndarray,
    normals: np.ndarray | None = None,
    texture_name: str | None = None,
    material_name: str = "consistentex",
) -> Path:
    """Write a textured mesh as OBJ + MTL + PNG next to each other.

    The MTL and PNG take the OBJ's stem (``mesh.obj`` -> ``mesh.mtl``, ``mesh.png``) unless
    ``texture_name`` names the PNG. Arrays as in :func:`export_glb`; UVs keep the OpenGL
    convention. Returns the OBJ's path.
    """
    V, F, UV, tex, N = _check(vertices, faces, uv, texture, normals)
    obj = Path(path)
    mtl = obj.with_suffix(".mtl")
    png = obj.parent / (texture_name or (obj.stem + ".png"))
    if png.suffix.lower() != ".png" or "/" in (texture_name or "") or "\\" in (texture_name or ""):
        raise InputError(f"texture_name must be a bare file name ending in .png, got {texture_name!r}")
    for p in (obj, mtl, png):
        if any(c.isspace() for c in p.name):
            raise InputError(f"OBJ/MTL file names must not contain whitespace, got {p.name!r}")
    if any(c.isspace() for c in material_name) or not material_name:
        raise InputError(f"material_name must be a non-empty word without whitespace, got {material_name!r}")

    mtl_text = (
        "# written by consistentex\n"
        f"newmtl {material_name}\n"
        "Ka 0 0 0\nKd 1 1 1\nKs 0 0 0\nNs 1\nd 1\nillum 1\n"
        f"map_Kd {png.name}\n"
    )
    buf = io.StringIO()
    buf.write("# written by consistentex\n")
    buf.write(f"mtllib {mtl.name}\n")
    np.savetxt(buf, V, fmt="v %.17g %.17g %.17g")
    np.savetxt(buf, UV, fmt="vt %.17g %.17g")
    np.savetxt(buf, N, fmt="vn %.9g %.9g %.9g")
    buf.write(f"usemtl {material_name}\n")
    f1 = F + 1
    np.savetxt(buf, np.repeat(f1, 3, axis=1), fmt="f %d/%d/%d %d/%d/%d %d/%d/%d")
    atomic_write(png, png_bytes(tex))
    atomic_write(mtl, mtl_text.encode())
    atomic_write(obj, buf.getvalue().encode())
    return obj


def _check(vertices, faces, uv, texture, normals):
    V = np.asarray(vertices)
    F = np.asarray(faces)
    UV = np.asarray(uv)
    tex = np.asarray(texture)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0 or V.dtype.kind not in "fiu":
        raise InputError(f"vertices must be a non-empty (V, 3) float array, got {V.dtype} {V.shape}")
    V = V.astype(np.float64)
    if not np.isfinite(V).all():
        raise InputError(f"vertices must be finite, got {int((~np.isfinite(V)).any(1).sum())} non-finite rows")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0 or F.dtype.kind not in "iu":
        raise InputError(f"faces must be a non-empty (F, 3) integer array, got {F.dtype} {F.shape}")
    F = F.astype(np.int64)
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(f"face indices must be in [0, {len(V) - 1}], got [{F.min()}, {F.max()}]")
    if UV.shape != (len(V), 2) or UV.dtype.kind not in "fiu" or not np.isfinite(UV).all():
        raise InputError(f"uv must be finite with shape ({len(V)}, 2) (one UV per vertex), got {UV.dtype} {UV.shape}")
    UV = UV.astype(np.float64)
    if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8 or tex.shape[0] == 0 or tex.shape[1] == 0:
        raise InputError(f"texture must be (H, W, 3) uint8 sRGB, got {tex.dtype} {tex.shape}")
    if normals is None:
        N = vertex_normals(V, F)
    else:
        N = np.asarray(normals, dtype=np.float64)
        if N.shape != V.shape or not np.isfinite(N).all():
            raise InputError(f"normals must be finite with shape {V.shape}, got {N.shape}")
        norm = np.linalg.norm(N, axis=1, keepdims=True)
        if (norm < 1e-12).any():
            raise InputError(f"normals must be non-zero, got {int((norm < 1e-12).sum())} zero rows")
        N = N / norm
    return V, F, UV, np.ascontiguousarray(tex), N


