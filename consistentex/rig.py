"""The over-complete camera rig of Stage I: rings of azimuths at several elevations, plus top
and bottom views, framed on the mesh's bounding sphere (radius 1 in the unit frame)."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .cameras import Camera, intrinsics, look_at
from .errors import InputError

_UP = {"+y": (0.0, 1.0, 0.0), "+z": (0.0, 0.0, 1.0), "-y": (0.0, -1.0, 0.0), "-z": (0.0, 0.0, -1.0), "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0)}


class RigConfig(BaseModel):
    """Where the candidate cameras are. Angles in degrees, sizes in pixels."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    width: int = Field(512, ge=16, le=8192, description="Image width in pixels.")
    height: int = Field(512, ge=16, le=8192, description="Image height in pixels.")
    fov_deg: float = Field(40.0, gt=5, lt=150, description="Vertical field of view.")
    elevations_deg: tuple[float, ...] = Field((-25.0, 5.0, 35.0), description="Elevation of each ring of cameras above the equator.")
    n_azimuth: int = Field(8, ge=1, le=360, description="Cameras per ring, evenly spaced in azimuth.")
    stagger: bool = Field(True, description="Offset every other ring by half an azimuth step, so rings do not line up.")
    top: bool = Field(True, description="Add a camera straight above the object.")
    bottom: bool = Field(True, description="Add a camera straight below the object.")
    margin: float = Field(1.08, ge=1.0, le=4.0, description="Distance factor over the tightest framing of the bounding sphere.")
    up: str = Field("+y", description="World axis that points up: one of +y, +z, -y, -z, +x, -x.")

    def n_views(self) -> int:
        return len(self.elevations_deg) * self.n_azimuth + int(self.top) + int(self.bottom)


def default_rig(config: RigConfig | None = None) -> list[Camera]:
    """Cameras (OpenCV convention, unit frame) of the over-complete rig.

    The bounding sphere of the unit frame has radius 1; each camera sits at the distance where
    that sphere fills the smaller field of view (times ``margin``) and looks at the origin.
    """
    cfg = config or RigConfig()
    if cfg.up not in _UP:
        raise InputError(f"rig up axis must be one of {sorted(_UP)}, got {cfg.up!r}")
    up = np.array(_UP[cfg.up])
    # An orthonormal frame (e1, e2 horizontal; up vertical).
    e1 = np.array([0.0, 0.0, 1.0]) if abs(up[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = e1 - up * np.dot(e1, up)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    K = intrinsics(cfg.width, cfg.height, cfg.fov_deg)
    fov_min = 2 * np.arctan(min(cfg.width / (2 * K[0, 0]), cfg.height / (2 * K[1, 1])))
    dist = cfg.margin / np.sin(fov_min / 2)

    dirs = []
    for r, elev in enumerate(cfg.elevations_deg):
        off = 0.5 if (cfg.stagger and r % 2 == 1) else 0.0
        for a in range(cfg.n_azimuth):
            az = 2 * np.pi * (a + off) / cfg.n_azimuth
            el = np.deg2rad(elev)
            dirs.append(np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * up)
    if cfg.top:
        dirs.append(up.copy())
    if cfg.bottom:
        dirs.append(-up)
    cams = []
    for k, d in enumerate(dirs):
        eye = dist * d
        # Looking straight up or down, "up" in the image is e1.
        img_up = up if abs(np.dot(d, up)) < 0.99 else e1
        R, t = look_at(eye, np.zeros(3), img_up)
        cams.append(Camera(K, R, t, cfg.width, cfg.height, name=f"view{k:03d}"))
    return cams
