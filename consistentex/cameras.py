"""Cameras: the one internal convention of consistentex, and conversions at the edges.

Internal convention (stated here and nowhere else): **OpenCV**. The camera frame has x to the
right, y down and z forward (the viewing direction). A camera holds the world-to-camera rotation
``R`` (3, 3) and translation ``t`` (3,), so a world point ``X`` maps to camera coordinates
``x_c = R @ X + t``, and intrinsics ``K`` (3, 3) map it to pixels ``u ~ K @ x_c``. Pixel centres
are at integer coordinates: pixel ``(row y, column x)`` covers ``[x - 0.5, x + 0.5]``.

pyrender and nerfstudio's ``transforms.json`` use **OpenGL** camera-to-world matrices: x right,
y up, z backward. :func:`opencv_to_opengl_c2w` and :func:`opengl_c2w_to_opencv` convert; the
intrinsics of nerfstudio (``fl_x, fl_y, cx, cy``) use the same pixel-centre convention as here
up to the half-pixel shift handled in :mod:`consistentex.views_io`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError

# Flipping y and z turns an OpenCV camera frame into an OpenGL one and back.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera in the OpenCV convention.

    Attributes
    ----------
    K : (3, 3) float64
        Intrinsics; ``K[0, 0] = fx``, ``K[1, 1] = fy``, ``K[:2, 2] = (cx, cy)`` in pixels.
    R : (3, 3) float64
        World-to-camera rotation.
    t : (3,) float64
        World-to-camera translation.
    width, height : int
        Image size in pixels.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    name: str = field(default="")

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        R = np.asarray(self.R, dtype=np.float64)
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        if K.shape != (3, 3) or R.shape != (3, 3) or t.shape != (3,):
            raise InputError(
                f"camera {self.name!r}: expected K (3, 3), R (3, 3), t (3,), "
                f"got {K.shape}, {R.shape}, {t.shape}"
            )
        if not (np.isfinite(K).all() and np.isfinite(R).all() and np.isfinite(t).all()):
            raise InputError(f"camera {self.name!r}: non-finite intrinsics or pose")
        if abs(np.linalg.det(R) - 1.0) > 1e-4 or not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
            raise InputError(f"camera {self.name!r}: R is not a rotation (det {np.linalg.det(R):.4g})")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError(f"camera {self.name!r}: focal lengths must be positive, got {K[0, 0]}, {K[1, 1]}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise InputError(f"camera {self.name!r}: image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, (3,) float64."""
        return -self.R.T @ self.t

    @property
    def world_to_camera(self) -> np.ndarray:
        """(4, 4) float64 world-to-camera matrix (OpenCV)."""
        M = np.eye(4)
        M[:3, :3] = self.R
        M[:3, 3] = self.t
        return M

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points.

        Parameters
        ----------
        X : (..., 3) float
            World points.

        Returns
        -------
        uv : (..., 2) float64
            Pixel coordinates ``(x, y)``.
        z : (...,) float64
            Depth along the optical axis (camera z); points behind the camera have ``z <= 0``.
        """
        Xc = np.asarray(X, dtype=np.float64) @ self.R.T + self.t
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = Xc @ self.K.T
            uv = uvw[..., :2] / uvw[..., 2:3]
        return uv, z

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space rays through every pixel centre.

        Returns
        -------
        origin : (3,) float64
        dirs : (H, W, 3) float64
            Unnormalized directions with camera-frame z component 1, so that
            ``origin + depth * dirs`` is the point at that depth.
        """
        ys, xs = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        pix = np.stack([xs, ys, np.ones_like(xs)], axis=-1)
        d_cam = pix @ np.linalg.inv(self.K).T
        return self.center, d_cam @ self.R  # R^T applied on the right of row vectors

    def to_dict(self) -> dict:
        return {
            "K": self.K.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "width": self.width,
            "height": self.height,
            "name": self.name,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(np.array(d["K"]), np.array(d["R"]), np.array(d["t"]), d["width"], d["height"], d.get("name", ""))


def intrinsics(width: int, height: int, fov_y_deg: float) -> np.ndarray:
    """Intrinsics of a centred pinhole with vertical field of view ``fov_y_deg``, (3, 3) float64."""
    f = 0.5 * height / np.tan(np.deg2rad(fov_y_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``(R, t)`` (OpenCV) of a camera at ``eye`` looking at ``target``.

    ``up`` is the world direction that should appear upward in the image; when it is parallel
    to the viewing direction another axis is used.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    if abs(np.dot(up, z)) > 0.999 * np.linalg.norm(up):
        up = np.array([0.0, 0.0, -1.0]) if abs(z[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
        up = up if abs(np.dot(up, z)) < 0.999 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)  # right-handed with y = z cross x pointing down (away from up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=0)
    return R, -R @ eye


def opencv_to_opengl_c2w(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """OpenCV world-to-camera ``(R, t)`` -> OpenGL camera-to-world (4, 4) float64."""
    c2w = np.eye(4)
    c2w[:3, :3] = R.T @ _CV_TO_GL
    c2w[:3, 3] = -R.T @ t
    return c2w


def opengl_c2w_to_opencv(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenGL camera-to-world (4, 4) -> OpenCV world-to-camera ``(R, t)``.

    Raises :class:`InputError` when the matrix is not finite or its rotation part is not a
    rotation (singular, scaled or reflected).
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape not in ((4, 4), (3, 4)):
        raise InputError(f"camera-to-world matrix must be 4x4 or 3x4, got shape {c2w.shape}")
    if not np.isfinite(c2w).all():
        raise InputError("camera-to-world matrix has non-finite entries")
    Rgl = c2w[:3, :3]
    det = np.linalg.det(Rgl)
    if abs(det) < 1e-8:
        raise InputError("camera-to-world matrix is singular (its 3x3 part has determinant 0)")
    if abs(det - 1.0) > 1e-3 or not np.allclose(Rgl.T @ Rgl, np.eye(3), atol=1e-3):
        raise InputError(f"camera-to-world rotation is not orthonormal (determinant {det:.4g})")
    R_c2w = Rgl @ _CV_TO_GL
    R = R_c2w.T
    t = -R @ c2w[:3, 3]
    return R, t


def camera_to_pyrender_pose(cam: Camera) -> np.ndarray:
    """The (4, 4) OpenGL camera-to-world pose pyrender expects for ``cam``."""
    return opencv_to_opengl_c2w(cam.R, cam.t)


def stack_cameras(cameras: list[Camera]) -> dict[str, np.ndarray]:
    """Cameras as arrays for storage: ``K (n,3,3)``, ``R (n,3,3)``, ``t (n,3)``, ``size (n,2)`` (w, h)."""
    return {
        "K": np.stack([c.K for c in cameras]),
        "R": np.stack([c.R for c in cameras]),
        "t": np.stack([c.t for c in cameras]),
        "size": np.array([[c.width, c.height] for c in cameras], dtype=np.int64),
    }


def unstack_cameras(arrs: dict[str, np.ndarray]) -> list[Camera]:
    """Inverse of :func:`stack_cameras`."""
    return [
        Camera(arrs["K"][i], arrs["R"][i], arrs["t"][i], int(arrs["size"][i][0]), int(arrs["size"][i][1]), name=f"view{i:03d}")
        for i in range(len(arrs["K"]))
    ]
