"""Import and export candidate views as nerfstudio ``transforms.json``.

nerfstudio stores OpenGL camera-to-world ``transform_matrix`` per frame and pinhole intrinsics
``fl_x, fl_y, cx, cy, w, h`` globally or per frame, with ``file_path`` relative to the json.
Its ``cx, cy`` put pixel centres at ``i + 0.5`` (the image's top-left corner is (0, 0)); the
internal convention (:mod:`consistentex.cameras`) puts them at ``i``, so ``cx`` differs by 0.5.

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

        def get(key):
            v = fr.get(key, meta.get(key))
            if v is None:
                raise ViewsError(f"{where}: intrinsic {key!r} given neither per frame nor globally")
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ViewsError(f"{where}: intrinsic {key!r} is not a number: {v!r}") from None
            if not np.isfinite(v):
                raise ViewsError(f"{where}: intrinsic {key!r} is not finite")
            return v

        fx, fy, cx, cy = get("fl_x"), get("fl_y"), get("cx"), get("cy")
        w, h = int(get("w")), int(get("h"))
        if img.shape[:2] != (h, w):
            raise ViewsError(f"{where}: image {img_path.name} is {img.shape[1]}x{img.shape[0]} but w, h say {w}x{h}")
        try:
            c2w = np.asarray(fr.get("transform_matrix"), dtype=np.float64)
        except (TypeError, ValueError):
            raise ViewsError(f"{where}: transform_matrix is not a numeric matrix") from None
        try:
            R, t = opengl_c2w_to_opencv(c2w)
        except Exception as exc:
            raise ViewsError(f"{where}: {exc}") from None
        R, t = _world_to_unit_camera(R, t, mesh.to_unit)
        K = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]])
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
