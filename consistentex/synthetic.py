"""Synthetic candidate views with ground truth: the embedded default generator of Stage I.

The ground-truth appearance comes from, in order of preference: an image given by the user
applied through the mesh's UVs (or through new xatlas UVs when the mesh has none); the mesh's
own texture; a procedural solid texture (a colour
function of the 3D point, so no UVs are needed). The clean renders of that appearance are the
ground truth; the candidates are the clean renders with the paper's three inconsistencies
applied (:mod:`consistentex.perturb`): changed content in a fraction of the views, smooth
illumination fields, local drift of details.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from .cameras import Camera
from .mesh import Mesh, _as_rgb8, load_image_rgb
from .perturb import PerturbConfig, PerturbResult, perturb_views
from .procedural import solid_texture
from .render import GBuffers, albedo_of, render_gbuffers


@dataclass(frozen=True)
class GroundTruth:
    """Where a synthetic run's true appearance comes from.

    ``mesh`` is the mesh with its true texture when that is an image (``albedo`` is then
    ``"texture"``); otherwise ``albedo`` is a solid-texture callable
    ``points (N, 3) unit frame -> (N, 3) float32 sRGB in [0, 1]``.
    """

    mesh: Mesh
    albedo: str | Callable[[np.ndarray], np.ndarray]
    kind: str  # "image", "image-xatlas", "own", "solid"
    description: str = ""  # one line for the terminal and the report: "ground truth: ..."


def describe_ground_truth(mesh: Mesh, texture: str | np.ndarray | None = None) -> tuple[str, str]:
    """``(kind, one-line description)`` of the ground truth :func:`ground_truth` would choose,
    without computing it (no image decoding, no xatlas): for the terminal before a run starts.

    kind is ``"image"`` (``texture`` through the mesh's UVs), ``"image-xatlas"`` (through new
    xatlas UVs: the mesh has none), ``"own"`` (the mesh's own texture) or ``"solid"``
    (procedural).
    """
    if texture is not None:
        name = "the given image" if isinstance(texture, np.ndarray) else str(texture)
        if mesh.uv is not None:
            return "image", f"ground truth: {name} through the mesh's UVs"
        return "image-xatlas", f"ground truth: {name} through xatlas UVs (the mesh has no UVs)"
    if mesh.has_texture:
        if mesh.missing_textures:
            return "own", ("ground truth: the mesh's own texture, with its material's base colour where it is missing ("
                           + "; ".join(mesh.missing_textures) + ")")
        return "own", "ground truth: the mesh's own texture"
    return "solid", "ground truth: procedural (the mesh has no texture; give --texture IMAGE to use an image)"


def ground_truth(mesh: Mesh, texture: str | np.ndarray | None = None, seed: int = 0) -> GroundTruth:
    """Choose the true appearance of ``mesh`` (see module docstring); ``description`` says which
    in one line (:func:`describe_ground_truth`)."""
    kind, desc = describe_ground_truth(mesh, texture)
    if texture is not None:
        img = load_image_rgb(texture) if not isinstance(texture, np.ndarray) else _as_rgb8(texture)
        fm = np.zeros(mesh.n_faces, np.int32)
        if mesh.uv is not None:
            return GroundTruth(replace(mesh, textures=(img,), face_material=fm), "texture", kind, desc)
        # No UVs: unwrap with xatlas. Faces keep their order (vertices are split along seams),
        # so face ids and barycentrics of renders of the input mesh index this mesh too.
        from .bake.atlas import uv_atlas

        atlas = uv_atlas(mesh, use_existing_uv=False, size=max(img.shape[:2]))
        m = Mesh(atlas.vertices, atlas.faces, uv=atlas.uv, textures=(img,), face_material=fm,
                 to_unit=mesh.to_unit, source=mesh.source)
        return GroundTruth(m, "texture", kind, desc)
    if mesh.has_texture:
        return GroundTruth(mesh, "texture", kind, desc)
    return GroundTruth(mesh, lambda pts: solid_texture(pts, seed=seed), kind, desc)


@dataclass(frozen=True, eq=False)
class SyntheticViews:
    """Candidate views and their ground truth.

    Attributes
    ----------
    images : (n, H, W, 3) uint8 sRGB, the perturbed candidates
    clean : (n, H, W, 3) uint8 sRGB, the clean renders (ground truth)
    masks : (n, H, W) bool
    perturbation : PerturbResult (fields, corrupted views and regions)
    """

    images: np.ndarray
    clean: np.ndarray
    masks: np.ndarray
    perturbation: PerturbResult

    def record(self) -> dict:
        return self.perturbation.record()


def synthesize_views(gt: GroundTruth, cameras: list[Camera], gbuffers: GBuffers | None = None,
                     perturb: PerturbConfig | dict | None = None) -> SyntheticViews:
    """Render clean views of the ground truth and perturb them."""
    gb = gbuffers if gbuffers is not None else render_gbuffers(gt.mesh, cameras, albedo=None)
    clean = np.stack([albedo_of(gt.mesh, gb.face_id[k], gb.bary[k], gt.albedo) for k in range(gb.n_views)])
    res = perturb_views(clean, gb.mask, perturb)
    return SyntheticViews(res.images, clean, gb.mask, res)
