"""Stage II as one call: from rendered candidates to the selected views."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..cameras import Camera
from ..correspond import face_visibility, vertex_observations
from ..mesh import Mesh
from ..render import GBuffers
from .scores import SelectConfig, selection_inputs
from .sdp import SelectionResult, select_views


@dataclass(frozen=True, eq=False)
class StageIIResult:
    """Selected views and what the selection saw: ``scores (n,)``, ``consistency (n, n)``."""

    selection: SelectionResult
    scores: np.ndarray
    consistency: np.ndarray
    seconds: dict


def select_candidates(mesh: Mesh, gbuffers: GBuffers, cameras: list[Camera], images: np.ndarray,
                      config: SelectConfig | None = None) -> StageIIResult:
    """Image scores, consistency, coverage and the sequential SDP on candidate ``images``
    ``(n, H, W, 3) uint8 sRGB`` seen through ``gbuffers`` of ``cameras``."""
    cfg = config or SelectConfig()
    t0 = time.perf_counter()
    colors, visible = vertex_observations(mesh, gbuffers, cameras, images)
    fv = face_visibility(mesh, gbuffers, cameras)
    t1 = time.perf_counter()
    s, S, C = selection_inputs(colors, visible, fv.area_px, fv.cos_angle, cfg)
    t2 = time.perf_counter()
    res = select_views(s, S, C, **cfg.sdp_kwargs())
    t3 = time.perf_counter()
    return StageIIResult(res, s, S, {"observations": t1 - t0, "scores": t2 - t1, "sdp": t3 - t2, "total": t3 - t0})
