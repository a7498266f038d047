"""Headless G-buffers: exact face ids from pyrender, the rest computed exactly from them.

pyrender renders one pass per view in which every face carries its id (plus one) encoded in
its flat vertex colour, into a framebuffer with multisampling turned off (pyrender's default 4x
multisampling blends ids at triangle edges). Everything else is computed in float64 from the
face id of each pixel and its camera ray, so it is exact and perspective-correct:

* barycentrics: the ray-triangle intersection (Moller-Trumbore, no inside test);
* depth: the camera-z of that intersection (unit-frame units);
* normal: the face's geometric normal (unit frame);
* albedo: the texture sampled bilinearly at the interpolated UV, unlit.

The GL platform is EGL unless ``PYOPENGL_PLATFORM`` says otherwise (pyrender's pinned PyOpenGL
3.1.0 has a working EGL platform on Python 3.11; its OSMesa platform needs a newer PyOpenGL).
"""

from __future__ import annotations

import ctypes.util
import os
import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .cameras import Camera, camera_to_pyrender_pose
from .errors import InputError, RenderError
from .mesh import Mesh
from .sampling import remap_points  # sample_texture's sampler; render.remap_points stays a public name

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

_LOCK = threading.Lock()
_RENDERERS: dict[tuple[int, int], object] = {}


@dataclass(frozen=True, eq=False)
class GBuffers:
    """Per-view geometry buffers of ``n`` views of size ``H x W`` (channel-last).

    Attributes
    ----------
    face_id : (n, H, W) int32
        Index of the visible face, ``-1`` on background.
    bary : (n, H, W, 3) float32
        Perspective-correct barycentric coordinates of the visible point in its face.
    depth : (n, H, W) float32
        Camera-z of the visible point in unit-frame units; 0 on background.
    normal : (n, H, W, 3) float32
        Unit face normal (unit frame) of the visible face; 0 on background.
    mask : (n, H, W) bool
        ``face_id >= 0``.
    albedo : (n, H, W, 3) uint8 sRGB or None
        Unlit colour of the surface, when the mesh is textured or an albedo function was given.
    """

    face_id: np.ndarray
    bary: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    mask: np.ndarray
    albedo: np.ndarray | None = None

    @property
    def n_views(self) -> int:
        return int(self.face_id.shape[0])

    def points(self, mesh: Mesh, i: int) -> np.ndarray:
        """(H, W, 3) float64 unit-frame surface point of every pixel of view ``i`` (0 on background)."""
        return surface_points(mesh, self.face_id[i], self.bary[i])


def subset_gbuffers(gb: GBuffers, views) -> GBuffers:
    """The G-buffers of ``views`` only (indices into ``gb``), albedo dropped."""
    idx = np.asarray(views, dtype=np.int64).reshape(-1)
    return GBuffers(gb.face_id[idx], gb.bary[idx], gb.depth[idx], gb.normal[idx], gb.mask[idx], albedo=None)


def restrict_gbuffers(gb: GBuffers, usable: np.ndarray) -> GBuffers:
    """The G-buffers of views that see the surface only where ``usable (n, H, W) bool``: every
    other pixel is background (face -1, mask False; depth, normal and barycentrics kept, so a
    cut-out pixel still occludes nothing that it did not). Visibility tests against the result
    (:func:`consistentex.correspond.visible_in`, the correspondences, the face statistics) then
    never use a cut-out pixel. Albedo dropped."""
    usable = np.asarray(usable, dtype=bool)
    if usable.shape != gb.mask.shape:
        raise InputError(f"usable masks must have the G-buffers' shape {gb.mask.shape}, got {usable.shape}")
    keep = usable & gb.mask
    return GBuffers(np.where(keep, gb.face_id, -1).astype(gb.face_id.dtype), gb.bary, gb.depth, gb.normal, keep,
                    albedo=None)


def _check_gl_libraries() -> None:
    platform = os.environ.get("PYOPENGL_PLATFORM", "egl")
    lib = {"egl": "EGL", "osmesa": "OSMesa"}.get(platform)
    if lib and ctypes.util.find_library(lib) is None:
        pkg = "libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri" if lib == "EGL" else "libosmesa6"
        raise RenderError(f"headless OpenGL library lib{lib} not found (PYOPENGL_PLATFORM={platform}); install Debian packages: {pkg}")


def _renderer(width: int, height: int):
    """A cached pyrender OffscreenRenderer whose framebuffers are single-sampled, one per thread:
    an EGL context is current on one thread at a time, so a renderer made in a task's worker
    thread fails in any other (EGL_BAD_ACCESS, 12290, in eglMakeCurrent)."""
    key = (threading.get_ident(), width, height)
    r = _RENDERERS.get(key)
    if r is not None:
        return r
    _check_gl_libraries()
    try:
        import pyrender
        import pyrender.renderer as prr
        from OpenGL import GL
    except Exception as exc:
        raise RenderError(f"cannot import pyrender/OpenGL with PYOPENGL_PLATFORM={os.environ.get('PYOPENGL_PLATFORM')}: {exc}") from None

    # pyrender hard-codes 4 samples for its main framebuffer; ids must not be blended.
    def _single_sampled(target, samples, fmt, w, h):
        return GL.glRenderbufferStorageMultisample(target, 0, fmt, w, h)

    prr.glRenderbufferStorageMultisample = _single_sampled
    try:
        r = pyrender.OffscreenRenderer(width, height)
    except Exception as exc:
        raise RenderError(f"cannot create a {width}x{height} offscreen OpenGL context ({os.environ.get('PYOPENGL_PLATFORM')}): {exc}") from None
    _RENDERERS[key] = r
    return r


def _id_scene(mesh: Mesh):
    import pyrender

    V = mesh.unit_vertices[mesh.faces].reshape(-1, 3)
    F = np.arange(len(V)).reshape(-1, 3)
    ids = np.arange(1, mesh.n_faces + 1, dtype=np.int64)
    rgb = np.stack([ids & 255, (ids >> 8) & 255, (ids >> 16) & 255, np.full_like(ids, 255)], axis=1).astype(np.uint8)
    colors = np.repeat(rgb, 3, axis=0)
    mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], doubleSided=True, alphaMode="OPAQUE")
    prim = pyrender.Primitive(
        positions=V.astype(np.float32), indices=F.astype(np.uint32), color_0=(colors / 255.0).astype(np.float32), material=mat
    )
    pm = pyrender.Mesh([prim])
    scene = pyrender.Scene(bg_color=[0, 0, 0, 0], ambient_light=[1.0, 1.0, 1.0])
    scene.add(pm)
    return scene


def render_face_ids(mesh: Mesh, cameras: list[Camera]) -> np.ndarray:
    """Exact visible-face index per pixel, ``(n, H, W) int32``, ``-1`` on background.

    All cameras must share one image size.
    """
    import pyrender

    if mesh.n_faces >= 2**24 - 1:
        raise RenderError(f"face ids are encoded in 24 bits; mesh has {mesh.n_faces} faces")
    sizes = {(c.width, c.height) for c in cameras}
    if len(sizes) != 1:
        raise RenderError(f"all cameras must share one image size, got {sorted(sizes)}")
    (w, h) = sizes.pop()
    with _LOCK:
        renderer = _renderer(w, h)
        scene = _id_scene(mesh)
        out = np.empty((len(cameras), h, w), dtype=np.int32)
        node = None
        for k, cam in enumerate(cameras):
            uv, z = cam.project(np.zeros(3))
            zc = float(np.linalg.norm(cam.center))
            pc = pyrender.IntrinsicsCamera(
                fx=cam.K[0, 0], fy=cam.K[1, 1],
                # pyrender puts pixel centres at i + 0.5; the internal convention at i.
                cx=cam.K[0, 2] + 0.5, cy=cam.K[1, 2] + 0.5,
                znear=max(zc - 1.5, 1e-3), zfar=zc + 1.5,
            )
            if node is not None:
                scene.remove_node(node)
            node = scene.add(pc, pose=camera_to_pyrender_pose(cam))
            flags = pyrender.RenderFlags.FLAT | pyrender.RenderFlags.SKIP_CULL_FACES
            color, _ = renderer.render(scene, flags=flags)
            c = color.astype(np.int64)
            out[k] = (c[..., 0] | (c[..., 1] << 8) | (c[..., 2] << 16)) - 1
    if out.max() >= mesh.n_faces:
        raise RenderError("decoded a face id beyond the mesh's face count: the id pass was blended or colour-managed")
    return out


def ray_barycentrics(mesh: Mesh, cam: Camera, face_id: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Barycentrics ``(H, W, 3) float64`` and camera depth ``(H, W) float64`` of each pixel's
    ray hitting its face's plane (exact, perspective-correct; zeros on background)."""
    H, W = face_id.shape
    o, dirs = cam.pixel_rays()
    m = face_id >= 0
    bary = np.zeros((H, W, 3))
    depth = np.zeros((H, W))
    if not m.any():
        return bary, depth
    tri = mesh.unit_vertices[mesh.faces[face_id[m]]]
    d = dirs[m]
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    det = np.where(np.abs(det) < 1e-300, 1e-300, det)
    s = o - tri[:, 0]
    b1 = np.einsum("ij,ij->i", s, p) / det
    q = np.cross(s, e1)
    b2 = np.einsum("ij,ij->i", d, q) / det
    tt = np.einsum("ij,ij->i", e2, q) / det
    bary[m] = np.stack([1 - b1 - b2, b1, b2], axis=1)
    depth[m] = tt  # dirs have camera-z 1, so the ray parameter is the depth
    return bary, depth


def surface_points(mesh: Mesh, face_id: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(..., 3) float64 unit-frame points from face ids and barycentrics (0 where id < 0)."""
    out = np.zeros(face_id.shape + (3,))
    m = face_id >= 0
    tri = mesh.unit_vertices[mesh.faces[face_id[m]]]
    out[m] = np.einsum("nk,nkc->nc", bary[m].astype(np.float64), tri)
    return out


def sample_texture(mesh: Mesh, face_id: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Unlit albedo ``(..., 3) uint8 sRGB`` sampled bilinearly (repeat wrap) at each point's UV."""
    import cv2

    if not mesh.has_texture:
        raise RenderError(f"mesh {mesh.source!r} has no texture to sample")
    out = np.zeros(face_id.shape + (3,), dtype=np.uint8)
    m = face_id >= 0
    fids = face_id[m]
    uv = np.einsum("nk,nkc->nc", bary[m].astype(np.float64), mesh.uv[mesh.faces[fids]])
    mats = mesh.face_material[fids]
    vals = np.zeros((len(fids), 3), dtype=np.uint8)
    for k, tex in enumerate(mesh.textures):
        sel = mats == k
        if not sel.any():
            continue
        th, tw = tex.shape[:2]
        x = (uv[sel, 0] * tw - 0.5).astype(np.float32)
        y = ((1.0 - uv[sel, 1]) * th - 0.5).astype(np.float32)
        vals[sel] = remap_points(tex, x, y, cv2.BORDER_WRAP)
    out[m] = vals
    return out


AlbedoFn = Callable[[np.ndarray], np.ndarray]


def albedo_of(mesh: Mesh, face_id: np.ndarray, bary: np.ndarray, albedo: str | AlbedoFn) -> np.ndarray:
    """Unlit colour ``(H, W, 3) uint8 sRGB`` of one view: the mesh texture (``"texture"``) or a
    solid-texture callable ``points (N, 3) float64 -> (N, 3) float32 sRGB in [0, 1]``."""
    if callable(albedo):
        out = np.zeros(face_id.shape + (3,), dtype=np.uint8)
        m = face_id >= 0
        pts = surface_points(mesh, face_id, bary)[m]
        out[m] = np.clip(np.round(np.asarray(albedo(pts)) * 255.0), 0, 255).astype(np.uint8)
        return out
    return sample_texture(mesh, face_id, bary)


def render_gbuffers(mesh: Mesh, cameras: list[Camera], albedo: str | AlbedoFn | None = "texture") -> GBuffers:
    """Render the G-buffers of ``cameras`` (unit frame).

    Parameters
    ----------
    albedo
        ``"texture"``: sample the mesh's texture when it has one (else no albedo);
        a callable ``points (N, 3) float64 -> (N, 3) float32 sRGB in [0, 1]`` (a solid texture);
        ``None``: no albedo.
    """
    fid = render_face_ids(mesh, cameras)
    n, H, W = fid.shape
    bary = np.zeros((n, H, W, 3), dtype=np.float32)
    depth = np.zeros((n, H, W), dtype=np.float32)
    normal = np.zeros((n, H, W, 3), dtype=np.float32)
    fn = mesh.face_normals()
    shade = callable(albedo) or (albedo == "texture" and mesh.has_texture)
    alb = np.zeros((n, H, W, 3), dtype=np.uint8) if shade else None
    for k, cam in enumerate(cameras):
        b, d = ray_barycentrics(mesh, cam, fid[k])
        bary[k] = b
        depth[k] = d
        m = fid[k] >= 0
        normal[k][m] = fn[fid[k][m]]
        if shade:
            # From the stored float32 barycentrics, so the albedo is reproducible from the buffers.
            alb[k] = albedo_of(mesh, fid[k], bary[k], albedo)
    return GBuffers(fid, bary, depth, normal, fid >= 0, alb)
