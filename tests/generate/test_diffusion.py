"""The three-phase loop with a tiny random-weight model: phases switch at the configured steps,
phase 2 ties the views together exactly, seeds reproduce bit for bit on the CPU."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")

from consistentex.errors import InputError
from consistentex.generate import GenerateConfig
from consistentex.generate.diffusion import depth_condition, generate_views, phase_of
from consistentex.generate.latent_uv import latent_uv_map, sync_residual


def _run(tiny_model, small_views, seed=0, groups=None, record=True, **cfg):
    mesh, cams, gb, atlas = small_views
    if groups is not None:
        from consistentex.render import GBuffers

        k = int(np.max(groups)) + 1
        gb = GBuffers(*(np.concatenate([a] * k) for a in (gb.face_id, gb.bary, gb.depth, gb.normal, gb.mask)))
        cams = cams * k
    config = GenerateConfig(prompt="a spotted cow", negative_prompt="blurry", **{"steps": 10, **cfg})
    uvmap = latent_uv_map(mesh, atlas.uv, atlas.faces, gb, cams, factor=tiny_model.vae_scale_factor,
                          texture_scale=config.texture_scale, exponent=config.weight_exponent, groups=groups)
    trace = []

    def cb(k, t, phase, z):
        if record:
            trace.append((k, t, phase, sync_residual(z, uvmap)))

    out = generate_views(tiny_model, mesh, cams, gb, config, atlas.uv, atlas.faces, seed=seed, groups=groups,
                         callback=cb)
    return out, trace, config


def test_phases_switch_at_the_configured_steps(tiny_model, small_views):
    out, trace, cfg = _run(tiny_model, small_views, guidance=1.0)
    # DDIM, 10 steps, SD's steps_offset 1: 901, 801, ..., 1
    assert out.timesteps.tolist() == [901, 801, 701, 601, 501, 401, 301, 201, 101, 1]
    assert out.phases.tolist() == [1, 1, 2, 2, 2, 2, 2, 2, 3, 3]
    assert [phase_of(t, cfg) for t in out.timesteps] == out.phases.tolist()
    for k, t, phase, res in trace:
        if phase == 2:
            assert res <= 1e-5, (k, t, res)  # latent UV mapping after every phase-2 step
        else:
            assert res > 1e-3, (k, t, res)  # views on their own: they drift apart
    assert out.images.shape == (8, 128, 128, 3) and out.images.dtype == np.uint8
    assert out.masks.dtype == bool and out.masks.sum() > 0
    rec = out.record()
    assert rec["steps_per_phase"] == {"1": 2, "2": 6, "3": 2} and rec["device"] == "cpu"


def test_other_phase_boundaries(tiny_model, small_views):
    out, trace, _ = _run(tiny_model, small_views, phase2_start=600, phase3_start=400, steps=5, guidance=1.0)
    assert out.timesteps.tolist() == [801, 601, 401, 201, 1]
    assert out.phases.tolist() == [1, 1, 2, 3, 3]  # 601 > 600: still phase 1; 401 >= 400: phase 2
    assert [p for *_, p, r in [(k, t, p, r) for k, t, p, r in trace] if r <= 1e-5] == [2]


def test_seeds_reproduce_bit_for_bit(tiny_model, small_views):
    a, _, _ = _run(tiny_model, small_views, seed=3, steps=2, record=False)  # with guidance (7.5)
    b, _, _ = _run(tiny_model, small_views, seed=3, steps=2, record=False)
    c, _, _ = _run(tiny_model, small_views, seed=4, steps=2, record=False)
    assert np.array_equal(a.images, b.images)
    assert not np.array_equal(a.images, c.images)


def test_batch_size_does_not_change_the_views_much(tiny_model, small_views):
    a, _, _ = _run(tiny_model, small_views, steps=3, batch_size=8, guidance=1.0, record=False)
    b, _, _ = _run(tiny_model, small_views, steps=3, batch_size=3, guidance=1.0, record=False)
    assert np.abs(a.images.astype(int) - b.images.astype(int)).max() <= 2


def test_candidate_sets_differ_and_each_is_tied_together(tiny_model, small_views):
    groups = np.repeat([0, 1], len(small_views[1]))
    out, trace, _ = _run(tiny_model, small_views, groups=groups, steps=5, guidance=1.0)
    n = len(small_views[1])
    assert out.groups.tolist() == groups.tolist()
    assert not np.array_equal(out.images[:n], out.images[n:])
    assert [r <= 1e-5 for _, _, p, r in trace if p == 2] and all(r <= 1e-5 for _, _, p, r in trace if p == 2)


def test_depth_condition_against_hand_values():
    depth = np.array([[[0.0, 2.0], [4.0, 1.0]]], np.float32)
    mask = depth > 0
    d = depth_condition(depth, mask, near=1.0, far=0.25)
    assert d.shape == (1, 2, 2, 3) and d.dtype == np.float32
    # inverse depth 1/2, 1/4, 1: normalised (x - 1/4) / (3/4) -> 1/3, 0, 1 -> 0.25 + 0.75 x
    np.testing.assert_allclose(d[0, ..., 0], [[0.0, 0.5], [0.25, 1.0]], atol=1e-5)
    assert np.all(d[..., 0] == d[..., 2])


def test_empty_prompt_is_refused(tiny_model, small_views):
    mesh, cams, gb, atlas = small_views
    with pytest.raises(InputError, match="prompt is empty"):
        generate_views(tiny_model, mesh, cams, gb, GenerateConfig(prompt=" "), atlas.uv, atlas.faces)


def test_phase_boundaries_must_be_ordered():
    with pytest.raises(ValueError, match="phase3_start"):
        GenerateConfig(phase2_start=100, phase3_start=200)
