"""Import and export candidate views as nerfstudio / instant-ngp ``transforms.json``.

nerfstudio stores OpenGL camera-to-world ``transform_matrix`` per frame and pinhole intrinsics
``fl_x, fl_y, cx, cy, w, h`` globally or per frame, with ``file_path`` relative to the json.
Its ``cx, cy`` put pixel centres at ``i + 0.5`` (the image's top-left corner is (0, 0)); the
internal convention (:mod:`consistentex.cameras`) puts them at ``i``, so ``cx`` differs by 0.5.

The forms other tools write are accepted as nerfstudio's and instant-ngp's loaders read them
(:data:`ACCEPTED_KEYS`): the field of view ``camera_angle_x`` / ``camera_angle_y`` (radians) of
the original NeRF synthetic scenes and Blender exporters instead of ``fl_x`` / ``fl_y``; ``w, h``
from the image when absent; ``cx, cy`` at the image centre when absent; lens distortion
(``k1..k4, p1, p2`` of ``camera_model`` OPENCV, or ``k1..k4`` of OPENCV_FISHEYE / ``is_fisheye``)
undone on import (:func:`undistort_view`), so every imported view is a pinhole view. Keys that
describe a NeRF's scene box or how another tool moved its poses (``aabb_scale``, ``scale``,
``offset``, ``applied_transform``, ...) are ignored: poses are read as the frames give them.

Poses in the json are in the **mesh's own coordinates** (so views made by other tools around
the input mesh import directly); inside consistentex cameras live in the unit frame, so import
and export apply ``mesh.to_unit``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cameras import Camera, opencv_to_opengl_c2w, opengl_c2w_to_opencv
from .errors import ViewsError
from .mesh import Mesh

DEFAULT_MAX_PIXELS = 4096 * 4096

#: The keys of a transforms.json that are read, globally or per frame (a frame's value wins),
#: and those that are accepted and ignored; anything else is ignored too.
ACCEPTED_KEYS = {
    "frames": "list of views (required)",
    "file_path": "image of a frame, relative to the json; without a suffix .png/.jpg/.jpeg is tried",
    "transform_matrix": "4x4 OpenGL camera-to-world pose in the mesh's coordinates (required per frame)",
    "mask_path": "optional mask image of a frame (white = object); else the image's alpha, else the silhouette",
    "fl_x, fl_y": "focal lengths in pixels (one of them alone: both equal)",
    "camera_angle_x, camera_angle_y": "horizontal / vertical field of view in radians, when fl_x / fl_y are absent",
    "cx, cy": "principal point in pixels, top-left corner at (0, 0); default the image centre",
    "w, h": "image size in pixels; default the image's own size (checked against it when given)",
    "k1, k2, k3, k4, p1, p2": "lens distortion (nerfstudio's radial-tangential model, or k1..k4 of the fisheye "
                              "model); undone on import",
    "camera_model": "OPENCV, PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL (perspective) or OPENCV_FISHEYE; "
                    "others are refused",
    "is_fisheye": "instant-ngp's flag for the fisheye model",
}
IGNORED_KEYS = ("aabb_scale", "scale", "offset", "applied_transform", "applied_scale", "orientation_override",
                "ply_file_path", "depth_file_path", "sharpness", "colmap_im_id", "integer_depth_scale",
                "enable_depth_loading")

_PERSPECTIVE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
_FISHEYE_MODELS = ("OPENCV_FISHEYE",)
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


@dataclass(frozen=True)
class Intrinsics:
    """A frame's lens as read from a transforms.json.

    Attributes
    ----------
    K : (3, 3) float64, internal convention (pixel centres at integer coordinates)
    width, height : int
    distortion : (6,) float64 ``k1, k2, k3, k4, p1, p2`` (all zero: a pinhole)
    fisheye : bool, the equidistant fisheye model (``k1..k4``; ``p1, p2`` must be zero)
    """

    K: np.ndarray
    width: int
    height: int
    distortion: np.ndarray
    fisheye: bool

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.distortion != 0))


def _number(v, key: str, where: str) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ViewsError(f"{where}: intrinsic {key!r} is not a number: {v!r}") from None
    if not np.isfinite(x):
        raise ViewsError(f"{where}: intrinsic {key!r} is not finite")
    return x


def frame_intrinsics(meta: dict, frame: dict, image_size: tuple[int, int], where: str) -> Intrinsics:
    """The intrinsics of one frame: its own keys, else the json's global ones, else the defaults
    of nerfstudio's and instant-ngp's loaders (see :data:`ACCEPTED_KEYS`).

    Parameters
    ----------
    meta : the whole json (global keys)
    frame : the frame's dict
    image_size : ``(H, W)`` of the frame's image
    where : what to name in an error (``"transforms.json frame 3"``)

    Raises
    ------
    ViewsError : a non-numeric or non-finite value, no focal length (neither ``fl_x``/``fl_y`` nor
        ``camera_angle_x``/``camera_angle_y``), a field of view outside (0, pi), a size that
        disagrees with the image, a camera model that is not a pinhole or fisheye lens.
    """

    def get(key):
        v = frame.get(key, meta.get(key))
        return None if v is None else _number(v, key, where)

    H, W = image_size
    w, h = get("w"), get("h")
    if (w is not None and int(w) != W) or (h is not None and int(h) != H):
        raise ViewsError(f"{where}: the image is {W}x{H} but w, h say {int(w or W)}x{int(h or H)}")
    fx, fy = get("fl_x"), get("fl_y")
    for key, size, axis in (("camera_angle_x", W, "x"), ("camera_angle_y", H, "y")):
        angle = get(key)
        if angle is None:
            continue
        if not 0 < angle < np.pi:
            raise ViewsError(f"{where}: {key} = {angle} is not a field of view in radians (0 < angle < pi)")
        f = 0.5 * size / np.tan(0.5 * angle)
        if axis == "x" and fx is None:
            fx = f
        elif axis == "y" and fy is None:
            fy = f
    if fx is None and fy is None:
        raise ViewsError(f"{where}: no focal length: give fl_x / fl_y (pixels) or camera_angle_x / camera_angle_y "
                         "(radians), per frame or globally")
    fx = fy if fx is None else fx
    fy = fx if fy is None else fy
    if fx <= 0 or fy <= 0:
        raise ViewsError(f"{where}: focal length fl_x, fl_y = {fx}, {fy} must be positive")
    cx, cy = get("cx"), get("cy")
    cx = W / 2 if cx is None else cx
    cy = H / 2 if cy is None else cy
    model = frame.get("camera_model", meta.get("camera_model"))
    fisheye = bool(frame.get("is_fisheye", meta.get("is_fisheye", False)))
    if model is not None:
        if model in _FISHEYE_MODELS:
            fisheye = True
        elif model not in _PERSPECTIVE_MODELS:
            raise ViewsError(f"{where}: camera_model {model!r} is not supported; expected one of "
                             f"{', '.join(_PERSPECTIVE_MODELS + _FISHEYE_MODELS)} (pinhole or fisheye lenses)")
    dist = np.array([get(k) or 0.0 for k in _DISTORTION_KEYS], dtype=np.float64)
    if fisheye and np.any(dist[4:] != 0):
        raise ViewsError(f"{where}: the fisheye model has no tangential terms, but p1, p2 = {dist[4]}, {dist[5]}")
    K = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]])
    return Intrinsics(K, W, H, dist, fisheye)


def distort_normalized(x: np.ndarray, y: np.ndarray, distortion: np.ndarray, fisheye: bool) -> tuple[np.ndarray, np.ndarray]:
    """Apply a lens model to normalized pinhole coordinates (``x = X/Z, y = Y/Z``).

    Perspective (nerfstudio's radial-tangential model, OpenCV's for ``k4 = 0``):
    ``r2 = x^2 + y^2``, ``d = 1 + k1 r2 + k2 r2^2 + k3 r2^3 + k4 r2^4``,
    ``x' = d x + 2 p1 x y + p2 (r2 + 2 x^2)``, ``y' = d y + p1 (r2 + 2 y^2) + 2 p2 x y``.
    Fisheye (equidistant, OpenCV's ``cv2.fisheye``): ``theta = atan(r)``,
    ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``, ``x' = theta_d / r x``.
    """
    k1, k2, k3, k4, p1, p2 = (float(v) for v in distortion)
    r2 = x * x + y * y
    if fisheye:
        r = np.sqrt(r2)
        th = np.arctan(r)
        t2 = th * th
        thd = th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(r > 1e-12, thd / r, 1.0)
        return x * s, y * s
    d = 1 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
    return (d * x + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            d * y + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def undistort_view(image: np.ndarray, mask: np.ndarray | None, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray | None]:
    """The pinhole view (same ``K`` and size) of an image taken through a distorting lens.

    Every output pixel is projected through the lens model (:func:`distort_normalized`) and the
    input sampled there (bilinear for the image, nearest for the mask). Output pixels whose
    source falls outside the input image are black and outside the returned mask.

    Parameters
    ----------
    image : (H, W, 3) uint8 sRGB
    mask : (H, W) bool or None
    intr : the frame's :class:`Intrinsics`

    Returns
    -------
    (image, mask) : (H, W, 3) uint8 and (H, W) bool (the valid pixels, and ``mask`` where given)
    """
    import cv2

    H, W = image.shape[:2]
    K = intr.K
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    xd, yd = distort_normalized(x, y, intr.distortion, intr.fisheye)
    mx = (K[0, 0] * xd + K[0, 2]).astype(np.float32)
    my = (K[1, 1] * yd + K[1, 2]).astype(np.float32)
    out = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    inside = (mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1) & np.isfinite(mx) & np.isfinite(my)
    if mask is not None:
        inside &= cv2.remap(mask.astype(np.uint8), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=0).astype(bool)
    out[~inside] = 0
    return out, inside


@dataclass(frozen=True, eq=False)
class ImportedViews:
    """Views brought in from elsewhere.

    Attributes
    ----------
    images : (n, H, W, 3) uint8 sRGB
    masks : (n, H, W) bool or None
        From ``mask_path`` or the image's alpha; None when no frame had either (the caller then
        uses the mesh's own silhouette).
    cameras : list of Camera, in the unit frame of the mesh
    names : list of str, the frames' ``file_path``
    """

    images: np.ndarray
    masks: np.ndarray | None
    cameras: list
    names: list


def _similarity_parts(M: np.ndarray) -> tuple[float, np.ndarray]:
    s = float(np.cbrt(np.linalg.det(M[:3, :3])))
    return s, M[:3, 3]


def _world_to_unit_camera(R: np.ndarray, t: np.ndarray, to_unit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Re-express a world-to-camera pose given in input coordinates in the unit frame."""
    s, c = _similarity_parts(to_unit)  # X_u = s X + c
    # x_c = R X + t = R (X_u - c)/s + t; scaling the camera frame by s keeps pixels the same.
    return R, s * t - R @ c


def _unit_to_world_camera(R: np.ndarray, t: np.ndarray, to_unit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s, c = _similarity_parts(to_unit)
    return R, (t + R @ c) / s


def _read_image(path: Path, max_pixels: int) -> tuple[np.ndarray, np.ndarray | None]:
    from PIL import Image

    if not path.is_file():
        raise ViewsError(f"view image not found: {path}")
    try:
        with Image.open(path) as im:
            if im.width * im.height > max_pixels:
                raise ViewsError(f"view image {path} is {im.width}x{im.height}, over the limit of {max_pixels} pixels")
            im.load()
            alpha = np.asarray(im.getchannel("A")) > 127 if im.mode in ("RGBA", "LA") else None
            return np.asarray(im.convert("RGB")), alpha
    except ViewsError:
        raise
    except Exception as exc:
        raise ViewsError(f"cannot decode view image {path}: {exc}") from None


def load_transforms(path: str | os.PathLike, mesh: Mesh, max_pixels: int = DEFAULT_MAX_PIXELS) -> ImportedViews:
    """Read a nerfstudio ``transforms.json`` and its images.

    Raises :class:`ViewsError` for: an unreadable json, no frames, missing intrinsics, a
    ``file_path`` that leaves the json's folder, a missing or undecodable image, a size that
    disagrees with ``w, h``, a non-finite or singular matrix, an image over ``max_pixels``.
    """
    p = Path(path)
    if not p.is_file():
        raise ViewsError(f"transforms file not found: {p}")
    try:
        meta = json.loads(p.read_text())
    except Exception as exc:
        raise ViewsError(f"cannot parse {p} as JSON: {exc}") from None
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not frames:
        raise ViewsError(f"{p}: no 'frames' listed")
    root = p.parent.resolve()
    images, masks, cams, names = [], [], [], []
    any_mask = False
    for k, fr in enumerate(frames):
        where = f"{p} frame {k}"
        rel = fr.get("file_path")
        if not isinstance(rel, str):
            raise ViewsError(f"{where}: missing 'file_path'")
        img_path = (root / rel).resolve()
        if root not in img_path.parents:
            raise ViewsError(f"{where}: file_path {rel!r} leaves the folder of the json ({root})")
        if not img_path.suffix and not img_path.exists():
            for ext in (".png", ".jpg", ".jpeg"):
                if img_path.with_suffix(ext).exists():
                    img_path = img_path.with_suffix(ext)
                    break
        img, alpha = _read_image(img_path, max_pixels)
        intr = frame_intrinsics(meta, fr, img.shape[:2], where)
        w, h, K = intr.width, intr.height, intr.K
        try:
            c2w = np.asarray(fr.get("transform_matrix"), dtype=np.float64)
        except (TypeError, ValueError):
            raise ViewsError(f"{where}: transform_matrix is not a numeric matrix") from None
        try:
            R, t = opengl_c2w_to_opencv(c2w)
        except Exception as exc:
            raise ViewsError(f"{where}: {exc}") from None
        R, t = _world_to_unit_camera(R, t, mesh.to_unit)
        try:
            cams.append(Camera(K, R, t, w, h, name=rel))
        except Exception as exc:
            raise ViewsError(f"{where}: {exc}") from None
        mask = alpha
        if "mask_path" in fr:
            mrel = fr["mask_path"]
            mpath = (root / mrel).resolve()
            if root not in mpath.parents:
                raise ViewsError(f"{where}: mask_path {mrel!r} leaves the folder of the json ({root})")
            mimg, _ = _read_image(mpath, max_pixels)
            if mimg.shape[:2] != (h, w):
                raise ViewsError(f"{where}: mask {mpath.name} is {mimg.shape[1]}x{mimg.shape[0]}, expected {w}x{h}")
            mask = mimg.mean(axis=2) > 127
        if intr.distorted:
            img, valid = undistort_view(img, mask, intr)
            mask = valid
        any_mask |= mask is not None
        images.append(img)
        masks.append(mask)
        names.append(rel)
    sizes = {im.shape for im in images}
    if len(sizes) != 1:
        raise ViewsError(f"{p}: all views must share one size, got {sorted(s[:2] for s in sizes)}")
    mask_arr = None
    if any_mask:
        mask_arr = np.stack([m if m is not None else np.ones(images[0].shape[:2], bool) for m in masks])
    return ImportedViews(np.stack(images), mask_arr, cams, names)


def save_transforms(path: str | os.PathLike, mesh: Mesh, cameras: list[Camera], images: np.ndarray,
                    masks: np.ndarray | None = None, image_dir: str = "images") -> Path:
    """Write views as a nerfstudio ``transforms.json`` (poses in the mesh's own coordinates).

    Images are written as PNG (with the mask as alpha when given) under ``image_dir`` beside the
    json; every file is written to a temporary name first and renamed.
    """
    from PIL import Image

    p = Path(path)
    d = p.parent
    (d / image_dir).mkdir(parents=True, exist_ok=True)
    frames = []
    for k, cam in enumerate(cameras):
        rel = f"{image_dir}/view_{k:03d}.png"
        arr = images[k]
        if masks is not None:
            arr = np.dstack([arr, (masks[k] * 255).astype(np.uint8)])
        tmp = d / (rel + ".tmp.png")
        Image.fromarray(arr).save(tmp)
        os.replace(tmp, d / rel)
        R, t = _unit_to_world_camera(cam.R, cam.t, mesh.to_unit)
        frames.append({
            "file_path": rel,
            "transform_matrix": opencv_to_opengl_c2w(R, t).tolist(),
            "fl_x": cam.K[0, 0], "fl_y": cam.K[1, 1],
            "cx": cam.K[0, 2] + 0.5, "cy": cam.K[1, 2] + 0.5,
            "w": cam.width, "h": cam.height,
        })
    meta = {"camera_model": "OPENCV", "frames": frames}
    tmp = p.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta, indent=2))
    os.replace(tmp, p)
    return p


def views_seeing_mesh(mesh: Mesh, cameras: list[Camera]) -> np.ndarray:
    """(n,) bool: whether camera k sees any of the mesh's vertices or face centroids (in front
    of it, inside its image). Cheap (a projection, no rendering) and conservative for the
    question "does any view see the mesh at all"; occlusion is not considered."""
    V = mesh.unit_vertices
    P = np.concatenate([V, V[mesh.faces].mean(axis=1)])
    seen = np.zeros(len(cameras), bool)
    for k, cam in enumerate(cameras):
        Xc = P @ np.asarray(cam.R).T + np.asarray(cam.t).reshape(1, 3)
        front = Xc[:, 2] > 1e-9
        if not front.any():
            continue
        uvw = Xc[front] @ np.asarray(cam.K).T
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        seen[k] = bool(((u >= -0.5) & (u <= cam.width - 0.5) & (v >= -0.5) & (v <= cam.height - 0.5)).any())
    return seen


def check_views_see_mesh(mesh: Mesh, cameras: list[Camera], where: str = "the views") -> np.ndarray:
    """:func:`views_seeing_mesh`, raising :class:`ViewsError` when no camera sees the mesh
    (a run would texture nothing). Returns the (n,) bool mask."""
    seen = views_seeing_mesh(mesh, cameras)
    if not seen.any():
        raise ViewsError(f"none of the {len(cameras)} views of {where} sees the mesh (every camera looks away "
                         "from it or frames it out); check that the poses are in the mesh's own coordinates")
    return seen
