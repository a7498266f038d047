"""consistentex: consistent textures for 3D meshes from inconsistent views.

The public functions are importable from the package root; heavy submodules load on first use.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> submodule that defines it
_EXPORTS = {
    "ConsistentexError": "errors",
    "InputError": "errors",
    "MeshError": "errors",
    "ViewsError": "errors",
    "ConfigError": "errors",
    "StoreError": "errors",
    "SolverError": "errors",
    "RenderError": "errors",
    "Mesh": "mesh",
    "load_mesh": "mesh",
    "validate_mesh": "mesh",
    "Camera": "cameras",
    "default_rig": "rig",
    "RigConfig": "rig",
    "render_gbuffers": "render",
    "GBuffers": "render",
    "correspondence": "correspond",
    "face_visibility": "correspond",
    "load_transforms": "views_io",
    "save_transforms": "views_io",
    "perturb_views": "perturb",
    "common_part": "consensus",
    "consensus_psnr": "consensus",
    "PerturbConfig": "perturb",
    "select_views": "select.sdp",
    "SelectionResult": "select.sdp",
    "SelectConfig": "select.scores",
    "uv_atlas": "bake.atlas",
    "Atlas": "bake.atlas",
    "bake_texture": "bake.bake",
    "average_texture": "bake.bake",
    "BakeResult": "bake.bake",
    "export_glb": "export",
    "export_obj": "export",
    "mvs_labels": "stitch.mvs",
    "label_faces": "stitch.methods",
    "MvsConfig": "stitch.mvs",
    "seam_leveling": "stitch.leveling",
    "masked_psnr": "metrics",
    "masked_ssim": "metrics",
    "seam_error": "metrics",
    "sift_flow": "align.sift_flow",
    "SiftFlowConfig": "align.sift_flow",
    "pair_flow": "align.pairs",
    "overlapping_pairs": "align.pairs",
    "AlignConfig": "align.config",
    "flow_to_rgb": "align.viz",
    "adjust_colors": "align.color",
    "apply_color_controls": "align.color",
    "ColorConfig": "align.color",
    "ColorResult": "align.color",
    "align_views": "align.warp",
    "apply_deformation": "align.warp",
    "WarpConfig": "align.warp",
    "WarpResult": "align.warp",
    "stitch_labels": "stitch.labels",
    "focus_masks": "stitch.labels",
    "StitchConfig": "stitch.labels",
    "trws": "stitch.trws",
    "RuntimeConfig": "align.config",
    "AlternationConfig": "config",
    "GenerateConfig": "generate",
    "generate_views": "generate",
    "load_model": "generate",
    "RunConfig": "config",
    "load_config": "config",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        module = importlib.import_module(f".{_EXPORTS[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module 'consistentex' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
