"""Per-face labels of the baseline methods, one entry point: :func:`label_faces`.

Method 'full' labels its faces in the alternation (:func:`consistentex.stitch.labels.stitch_labels`
on the adjusted, warped views); the baselines label the (selected) candidates directly:

* ``average``: no labels are needed to bake (every texel blends every view); the labels record
  the view that sees each face largest and most frontally, for the report and the seam error;
* ``best-view``: each face's lowest MVS-Texturing data term (``mvs.data_term``), no smoothness;
* ``mvs``: MVS-Texturing's Potts MRF with photo-consistency outlier removal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from consistentex.cameras import Camera
from consistentex.correspond import face_visibility
from consistentex.errors import InputError
from consistentex.mesh import Mesh
from consistentex.render import GBuffers

from .config import MvsConfig

#: Methods :func:`label_faces` labels ('full' labels in the alternation).
BASELINES = ("average", "best-view", "mvs")


@dataclass(frozen=True, eq=False)
class FaceLabels:
    """labels (F,) int64: index into the k views given, -1 for a face no view sees;
    attrs: small JSON-able facts of the labeling (energy, outliers removed)."""

    labels: np.ndarray
    attrs: dict = field(default_factory=dict)


def label_faces(method: str, mesh: Mesh, gb: GBuffers, cameras: list[Camera], images: np.ndarray,
                mvs: MvsConfig | None = None) -> FaceLabels:
    """Per-face labels of baseline ``method`` ('average', 'best-view' or 'mvs') over k views:
    ``gb`` their G-buffers, ``cameras`` their cameras, ``images (k, H, W, 3) uint8``; ``mvs`` the
    MVS-Texturing settings (data term, outlier removal; defaults when None)."""
    from consistentex.stitch.mvs import best_view_labels, mvs_data_terms, mvs_labels

    mvs = mvs or MvsConfig()
    if method not in BASELINES:
        raise InputError(f"label_faces labels the baselines {list(BASELINES)}, got method {method!r} "
                         "('full' labels its faces in the alternation: stitch_labels)")
    if len(cameras) != gb.n_views or len(images) != gb.n_views:
        raise InputError(f"label_faces needs one camera and one image per G-buffer view ({gb.n_views}), "
                         f"got {len(cameras)} cameras and {len(images)} images")
    attrs: dict = {"method": method}
    if method == "average":
        local = np.full(mesh.n_faces, -1, dtype=np.int64)
        fv = face_visibility(mesh, gb, cameras)
        seen = (fv.area_px > 0).any(1)
        local[seen] = (fv.area_px * np.clip(fv.cos_angle, 0, None))[seen].argmax(1)
    elif method == "best-view":
        local = best_view_labels(mvs_data_terms(mesh, gb, images, mode=mvs.data_term))
    else:
        res = mvs_labels(mesh, gb, images, mvs, cameras=cameras)
        local = res.labels
        attrs.update(energy=float(res.energy), outliers_removed=int(res.n_outliers_removed))
    return FaceLabels(np.asarray(local, dtype=np.int64), attrs)
