"""Vertex normals owned by Mesh (one implementation), the shared tolerances module, and the light
config modules (the config classes re-exported under their old names)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import trimesh

from consistentex.mesh import Mesh, vertex_normals


def _brute_force_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Reference: for every vertex, loop over all faces, add the cross product of those using it."""
    out = np.zeros((len(V), 3))
    for v in range(len(V)):
        acc = np.zeros(3)
        for a, b, c in F:
            if v in (a, b, c):
                acc += np.cross(V[b] - V[a], V[c] - V[a])
        n = np.linalg.norm(acc)
        out[v] = acc / n if n > 1e-30 else (0.0, 0.0, 1.0)
    return out


def test_vertex_normals_match_brute_force_and_the_sphere():
    s = trimesh.creation.icosphere(subdivisions=2, radius=2.0)
    V, F = np.asarray(s.vertices), np.asarray(s.faces)
    n = vertex_normals(V, F)
    assert n.dtype == np.float64 and n.shape == V.shape
    assert np.abs(n - _brute_force_normals(V, F)).max() < 1e-12
    radial = V / np.linalg.norm(V, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", n, radial).min() > 0.999  # a sphere's normals are radial


def test_isolated_vertex_gets_plus_z_and_weights_are_areas():
    # two faces at vertex 0: a big one in the xy plane (normal +z), a small one in the xz plane (-y)
    V = np.array([[0, 0, 0], [4, 0, 0], [0, 4, 0], [1, 0, 0], [0, 0, 1], [7, 7, 7]], float)
    F = np.array([[0, 1, 2], [0, 3, 4]])
    n = vertex_normals(V, F)
    expect = np.array([0.0, -1.0, 16.0]) / np.hypot(1.0, 16.0)  # cross lengths 16 and 1
    assert np.allclose(n[0], expect, atol=1e-12)
    assert np.array_equal(n[5], [0.0, 0.0, 1.0])


def test_mesh_method_in_unit_and_input_frames():
    s = trimesh.creation.icosphere(subdivisions=1)
    V = np.asarray(s.vertices) * 3.0
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # a rotation about y
    T = np.eye(4)
    T[:3, :3] = R / 3.0
    T[:3, 3] = (1.0, 2.0, 3.0)
    m = Mesh(V, np.asarray(s.faces), to_unit=T)
    assert np.allclose(m.vertex_normals(unit=False), vertex_normals(V, m.faces))
    assert np.allclose(m.vertex_normals(), vertex_normals(V, m.faces) @ R.T, atol=1e-12)


def test_tolerances_are_the_ones_the_modules_use():
    from consistentex import tolerances as tol
    from consistentex.align import color, config, pairs
    from consistentex.bake import atlas, bake
    from consistentex.correspond import DEPTH_TOLERANCE, visible_in
    from consistentex.select import stage

    assert DEPTH_TOLERANCE is tol.DEPTH_TOLERANCE and pairs.ERODE_PX is tol.ERODE_PX
    assert atlas.UV_TOLERANCE is tol.UV_TOLERANCE and stage.DEPTH_EDGE is tol.DEPTH_EDGE
    # the defaults that ship come from there
    import inspect

    assert inspect.signature(visible_in).parameters["tol"].default == tol.DEPTH_TOLERANCE
    assert inspect.signature(stage.reliable_samples).parameters["depth_edge"].default == tol.DEPTH_EDGE
    assert inspect.signature(pairs.pair_mask).parameters["erode_px"].default == tol.ERODE_PX
    assert inspect.signature(bake.bake_texture).parameters["depth_tol"].default == tol.DEPTH_TOLERANCE
    assert config.AlignConfig().erode_px == color.ColorConfig().erode_px == tol.ERODE_PX


def test_config_classes_keep_their_names_in_the_algorithm_modules():
    from consistentex.align import color, config as ac, sift_flow, warp
    from consistentex.select import config as sc, scores
    from consistentex.stitch import config as stc, labels, mvs

    assert sift_flow.SiftFlowConfig is ac.SiftFlowConfig and color.ColorConfig is ac.ColorConfig
    assert warp.WarpConfig is ac.WarpConfig and scores.SelectConfig is sc.SelectConfig
    assert labels.StitchConfig is stc.StitchConfig and mvs.MvsConfig is stc.MvsConfig
    assert scores.LAM_DEFAULT == sc.SelectConfig().lam == 0.25


def test_importing_the_config_loads_no_heavy_library():
    code = ("import sys, consistentex.config\n"
            "print(sorted(m for m in ('numba', 'scipy', 'cv2', 'torch', 'trimesh', 'zarr', 'cvxpy', 'prefect')"
            " if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
