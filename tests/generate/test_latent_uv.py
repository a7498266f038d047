"""Latent UV mapping: exact map-back, aggregation against brute force, the UV map against the
renderer's own texture lookup, and the phase-1 noise texture."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from consistentex.errors import InputError
from consistentex.generate.latent_uv import (aggregate_latents, initial_latents, latent_uv_map, map_back,
                                             sync_latents, sync_residual)


@pytest.fixture(scope="module")
def uvmap(small_views):
    mesh, cams, gb, atlas = small_views
    return latent_uv_map(mesh, atlas.uv, atlas.faces, gb, cams, factor=8, texture_scale=1.5, exponent=4.0)


def _rand(uvmap, C=4, seed=1):
    n, h, w = uvmap.latent_shape
    return torch.randn(n, C, h, w, generator=torch.Generator().manual_seed(seed))


def test_constant_texture_maps_back_unchanged(uvmap):
    z = _rand(uvmap)
    tex = torch.full((uvmap.n_texels, 4), 0.375)
    out = map_back(tex, uvmap, z)
    fg = torch.from_numpy(uvmap.foreground)[:, None].expand_as(z)
    assert uvmap.foreground.sum() > 50
    assert torch.equal(out[fg], torch.full_like(out[fg], 0.375))  # every mapped latent pixel, bit for bit
    assert torch.equal(out[~fg], z[~fg])  # background untouched
    # and aggregating a consistent set gives the texture back (weighted mean of equal values)
    agg, wsum = aggregate_latents(out, uvmap)
    hit = wsum > 0
    assert torch.allclose(agg[hit], tex[hit], atol=1e-6, rtol=0)


def test_aggregation_is_the_weighted_mean_brute_force(uvmap):
    z = _rand(uvmap, seed=2)
    agg, wsum = aggregate_latents(z, uvmap)
    flat = z.permute(0, 2, 3, 1).reshape(-1, 4).numpy().astype(np.float64)
    for t in np.unique(uvmap.texel)[::7]:
        sel = uvmap.texel == t
        w = uvmap.weight[sel].astype(np.float64)
        ref = (w[:, None] * flat[uvmap.pixel[sel]]).sum(0) / w.sum()
        np.testing.assert_allclose(agg[t].numpy(), ref, rtol=1e-5, atol=1e-6)
        assert wsum[t].item() == pytest.approx(w.sum(), rel=1e-5)
    assert float(wsum.sum()) == pytest.approx(float(uvmap.weight.astype(np.float64).sum()), rel=1e-5)


def test_views_agree_on_shared_texels_after_sync(uvmap):
    """Bound: after one latent UV mapping step, latent pixels of different views that share a
    texel are equal bit for bit (sync_residual, against the re-aggregated mean, <= 1e-6)."""
    z = _rand(uvmap, seed=3)
    assert sync_residual(z, uvmap) > 0.5
    s = sync_latents(z, uvmap)
    assert sync_residual(s, uvmap) <= 1e-6
    flat = s.permute(0, 2, 3, 1).reshape(-1, 4)
    view = uvmap.pixel // (uvmap.latent_shape[1] * uvmap.latent_shape[2])
    shared = 0
    for t in np.unique(uvmap.texel):
        sel = np.nonzero(uvmap.texel == t)[0]
        if len(np.unique(view[sel])) > 1:
            shared += 1
            v = flat[uvmap.pixel[sel]]
            assert torch.equal(v, v[:1].expand_as(v))
    assert shared > 20 and uvmap.shared_fraction() > 0.2, (shared, uvmap.shared_fraction())


def test_texels_match_the_renderers_texture_lookup(small_views, uvmap):
    """Independent reference: render spot with a texture whose texel blocks encode their index;
    the renderer's own UV interpolation and texture sampling at each latent pixel's block centre
    must land in the map's texel (bilinear blending at block edges spoils a few)."""
    from consistentex.mesh import Mesh
    from consistentex.render import render_gbuffers

    mesh, cams, gb, atlas = small_views
    S, B = uvmap.texture_size, 64
    k = np.arange(S * S).reshape(S, S)
    code = np.stack([k % 256, k // 256, np.zeros_like(k)], -1).astype(np.uint8)
    img = np.repeat(np.repeat(code, B, 0), B, 1)
    coded = Mesh(atlas.vertices, atlas.faces, atlas.uv, (img,), np.zeros(mesh.n_faces, np.int32), mesh.to_unit)
    alb = render_gbuffers(coded, cams, albedo="texture").albedo.astype(np.int64)
    n, h, w = uvmap.latent_shape
    v, rem = np.divmod(uvmap.pixel, h * w)
    y, x = np.divmod(rem, w)
    ref = alb[v, 8 * y + 4, 8 * x + 4]
    ref = ref[:, 0] + 256 * ref[:, 1]
    agree = np.mean(ref == uvmap.texel)
    assert agree > 0.95, agree  # 64 px per texel: bilinear blends within ~1 px of block edges (~3 %)


def test_noise_texture_is_consistent_standard_normal_and_reproducible(uvmap):
    z = initial_latents(uvmap, 4, seed=7, mode="noise_texture")
    assert z.dtype == torch.float32 and tuple(z.shape[2:]) == uvmap.latent_shape[1:]
    assert sync_residual(z, uvmap) <= 1e-6  # a gather from one texture: equal where texels are shared
    assert abs(float(z.mean())) < 0.1 and abs(float(z.std()) - 1) < 0.1
    assert torch.equal(z, initial_latents(uvmap, 4, seed=7, mode="noise_texture"))
    assert not torch.equal(z, initial_latents(uvmap, 4, seed=8, mode="noise_texture"))
    zi = initial_latents(uvmap, 4, seed=7, mode="independent")
    assert sync_residual(zi, uvmap) > 0.5
    assert uvmap.duplicate_fraction() < 0.15


def test_candidate_sets_have_their_own_texture(small_views):
    mesh, cams, gb, atlas = small_views
    from consistentex.render import GBuffers

    gb2 = GBuffers(*(np.concatenate([a, a]) for a in (gb.face_id, gb.bary, gb.depth, gb.normal, gb.mask)))
    groups = np.repeat([0, 1], len(cams))
    m = latent_uv_map(mesh, atlas.uv, atlas.faces, gb2, cams + cams, groups=groups)
    assert m.n_groups == 2
    z = initial_latents(m, 4, seed=0)
    n = len(cams)
    assert sync_residual(z, m) <= 1e-6
    assert not torch.equal(z[:n], z[n:])  # same poses, other set: other noise
    s = sync_latents(torch.randn_like(z), m)
    assert sync_residual(s, m) <= 1e-6


def test_bad_inputs_raise_input_error(small_views, uvmap):
    mesh, cams, gb, atlas = small_views
    with pytest.raises(InputError, match="multiple of the VAE factor"):
        latent_uv_map(mesh, atlas.uv, atlas.faces, gb, cams, factor=7)
    with pytest.raises(InputError, match="cameras for"):
        latent_uv_map(mesh, atlas.uv, atlas.faces, gb, cams[:2])
    with pytest.raises(InputError, match="do not match"):
        map_back(torch.zeros(uvmap.n_texels, 4), uvmap, torch.zeros(1, 4, 3, 3))
    with pytest.raises(InputError, match="phase 1 mode"):
        initial_latents(uvmap, 4, mode="magic")
