"""Tests of consistentex.procedural: closed meshes, deterministic textures with hard edges."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from consistentex.errors import InputError
from consistentex.procedural import pattern_image, procedural_mesh, procedural_texture_image, solid_texture


@pytest.mark.parametrize("kind,subdivisions,euler", [("blob", 4, 2), ("blob", 5, 2), ("torus", 4, 0)])
def test_mesh_is_closed_manifold_with_outward_normals(kind, subdivisions, euler):
    V, F = procedural_mesh(kind, subdivisions=subdivisions, seed=2)
    assert V.dtype == np.float64 and V.shape[1] == 3
    assert F.dtype == np.int64 and F.shape[1] == 3
    assert 4_000 <= len(F) <= 21_000
    m = trimesh.Trimesh(V, F, process=False)
    assert m.is_watertight and m.is_winding_consistent
    assert m.euler_number == euler
    assert m.volume > 0  # outward normals
    assert np.isclose(np.linalg.norm(V, axis=1).max(), 1.0)
    assert np.all(m.area_faces > 0)


def test_blob_is_not_a_sphere_and_seed_matters():
    V, _ = procedural_mesh("blob", 4, seed=0)
    r = np.linalg.norm(V, axis=1)
    assert r.max() / r.min() > 1.2
    V1, _ = procedural_mesh("blob", 4, seed=1)
    assert not np.allclose(V, V1)
    V0b, _ = procedural_mesh("blob", 4, seed=0)
    assert np.array_equal(V, V0b)
    Vs, _ = procedural_mesh("blob", 4, seed=0, amplitude=0.0)
    assert np.allclose(np.linalg.norm(Vs, axis=1), 1.0)


@pytest.mark.parametrize("kind", ["blob", "torus"])
def test_uv_when_asked(kind):
    V, F, uv = procedural_mesh(kind, 4, with_uv=True)
    assert uv.shape == (len(V), 2) and uv.dtype == np.float64
    assert uv.min() >= 0.0 and uv.max() <= 1.0
    assert uv[:, 0].max() - uv[:, 0].min() > 0.9 and uv[:, 1].max() - uv[:, 1].min() > 0.9


def test_bad_mesh_arguments():
    with pytest.raises(InputError, match="kind must be one of"):
        procedural_mesh("cube")
    with pytest.raises(InputError, match="subdivisions must be an int in"):
        procedural_mesh("blob", subdivisions=9)


def _plane_points(n=192, z=0.3):
    yy, xx = np.mgrid[-0.8:0.8:n * 1j, -0.8:0.8:n * 1j]
    return np.stack([xx, yy, np.full_like(xx, z)], -1).reshape(-1, 3)


def test_solid_texture_deterministic_range_and_seed():
    P = _plane_points()
    a = solid_texture(P, seed=3)
    assert a.shape == (len(P), 3) and a.dtype == np.float32
    assert a.min() >= 0.0 and a.max() <= 1.0
    assert np.array_equal(a, solid_texture(P, seed=3))
    assert not np.array_equal(a, solid_texture(P, seed=4))


def test_solid_texture_has_high_frequency_content():
    n = 192
    img = solid_texture(_plane_points(n), seed=0).reshape(n, n, 3).mean(-1)
    gx, gy = np.abs(np.diff(img, axis=1)), np.abs(np.diff(img, axis=0))
    # hard edges: a good share of neighbouring samples (spacing 1.6/191) jump by > 0.1
    assert np.mean(gx > 0.1) > 0.03 and np.mean(gy > 0.1) > 0.03
    assert (gx**2).mean() + (gy**2).mean() > 1e-3
    # and not noise: most neighbours are nearly equal
    assert np.mean(gx < 0.02) > 0.5
    # colourful: several distinct colours
    rgb = solid_texture(_plane_points(n), seed=0)
    assert len(np.unique(np.round(rgb, 1), axis=0)) > 8


def test_solid_texture_bad_points():
    with pytest.raises(InputError, match=r"points must have shape \(N, 3\), got \(4, 2\)"):
        solid_texture(np.zeros((4, 2)))
    with pytest.raises(InputError, match="points must be floating point"):
        solid_texture(np.zeros((4, 3), dtype=np.int64))


def test_texture_image_has_detail_and_is_deterministic():
    a = procedural_texture_image(256, seed=1)
    assert a.shape == (256, 256, 3) and a.dtype == np.uint8
    assert np.array_equal(a, procedural_texture_image(256, seed=1))
    assert not np.array_equal(a, procedural_texture_image(256, seed=2))
    g = np.abs(np.diff(a.astype(np.float32).mean(-1), axis=1))
    assert np.mean(g > 25) > 0.03
    with pytest.raises(InputError, match="texture size must be an int >= 16"):
        procedural_texture_image(8)


@pytest.mark.parametrize("kind", ["stripes", "checker", "noise", "glyphs"])
def test_pattern_kinds(kind):
    p = pattern_image(40, 60, seed=0, kind=kind)
    assert p.shape == (40, 60, 3) and p.dtype == np.float32
    assert 0.0 <= p.min() and p.max() <= 1.0 and p.std() > 0.02
