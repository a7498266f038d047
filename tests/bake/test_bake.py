"""Baking: UV atlases, texel rasterization, labelled and average bakes against ground truth.

Ground truth: a textured mesh rendered unlit (``gb.albedo``) is its own perfectly consistent set
of views, so baking those views back must reproduce the mesh's texture (existing UVs) or its
renders from viewpoints that took no part in the bake (xatlas UVs).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from consistentex.bake.atlas import rasterize_uv, uv_atlas, uv_overlap
from consistentex.bake.bake import average_texture, bake_texture, displacement_warp, texel_points
from consistentex.correspond import face_visibility, visible_in
from consistentex.errors import InputError
from consistentex.mesh import load_mesh, validate_mesh
from consistentex.render import render_gbuffers
from consistentex.rig import RigConfig, default_rig
from tests.conftest import mesh_path

pytestmark = pytest.mark.gl

VIEW = 256


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    d = a.astype(np.float64)[mask] - b.astype(np.float64)[mask]
    return float(10 * np.log10(255.0**2 / max(np.mean(d**2), 1e-12)))


def best_area_labels(mesh, gb, cams) -> np.ndarray:
    fv = face_visibility(mesh, gb, cams)
    labels = fv.area_px.argmax(1).astype(np.int64)
    labels[fv.area_px.max(1) == 0] = -1
    return labels


def held_out_cameras() -> list:
    """Rings at elevations and azimuths the default rig does not use."""
    cfg = RigConfig(width=VIEW, height=VIEW, elevations_deg=(-10.0, 20.0, 55.0), n_azimuth=5, stagger=False,
                    top=False, bottom=False)
    return default_rig(cfg)


def rerender_psnr(mesh, atlas, texture, cams) -> float:
    baked = validate_mesh(atlas.vertices, atlas.faces, uv=atlas.uv, textures=(texture,),
                          face_material=np.zeros(atlas.n_faces, np.int32), source="baked")
    g0 = render_gbuffers(mesh, cams)
    g1 = render_gbuffers(baked, cams)
    return psnr(g1.albedo, g0.albedo, g0.mask & g1.mask)


@pytest.fixture(scope="module")
def fuze_setup():
    mesh = load_mesh(mesh_path("fuze", "fuze.obj"))
    cams = default_rig(RigConfig(width=VIEW, height=VIEW))
    gb = render_gbuffers(mesh, cams)
    return mesh, cams, gb, best_area_labels(mesh, gb, cams)


@pytest.fixture(scope="module")
def spot_setup(spot):
    cams = default_rig(RigConfig(width=VIEW, height=VIEW))
    gb = render_gbuffers(spot, cams)
    atlas = uv_atlas(spot, size=512)
    return spot, cams, gb, best_area_labels(spot, gb, cams), atlas


# ---------------------------------------------------------------- atlas


def test_rasterize_unit_square_covers_every_texel_once():
    # two triangles tiling [0, 1]^2: every texel centre lies in at least one, and the interior
    # of each in exactly one (the diagonal's centres are shared)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    tri = uv[np.array([[0, 1, 2], [0, 2, 3]])]
    face, bary, rows, cols = rasterize_uv(tri, 16, 16)
    key = np.unique(rows * 16 + cols)
    assert len(key) == 256
    assert np.allclose(bary.sum(1), 1.0) and (bary > -1e-9).all()
    # barycentrics reproduce the texel centre's UV (row 0 is v = 1)
    uvc = np.einsum("nk,nkc->nc", bary, tri[face])
    assert np.allclose(uvc[:, 0], (cols + 0.5) / 16)
    assert np.allclose(uvc[:, 1], 1 - (rows + 0.5) / 16)
    assert uv_overlap(uv, np.array([[0, 1, 2], [0, 2, 3]]), 32) == 0.0
    # the same square twice overlaps everywhere
    assert uv_overlap(uv, np.array([[0, 1, 2], [0, 2, 3], [0, 1, 2], [0, 2, 3]]), 32) > 0.9


def test_atlas_keeps_valid_existing_uvs(fuze_setup):
    mesh = fuze_setup[0]
    a = uv_atlas(mesh, size=512)
    assert a.source == "existing" and a.reason == ""
    assert np.array_equal(a.faces, mesh.faces) and np.array_equal(a.vmap, np.arange(len(mesh.vertices)))
    assert np.allclose(a.uv, mesh.uv)


def test_atlas_reunwraps_invalid_uvs(spot, duck):
    # spot's UVs reach u = -0.05 (they rely on repeat wrap); Duck's are mirrored (overlap)
    for mesh in (spot, duck):
        a = uv_atlas(mesh, size=256)
        assert a.source == "xatlas"
        assert a.faces.shape == mesh.faces.shape
        assert np.array_equal(a.vmap[a.faces], mesh.faces)  # same face order, same corners
        assert np.array_equal(a.vertices, mesh.vertices[a.vmap])
        assert a.uv.min() >= 0 and a.uv.max() <= 1
        assert uv_overlap(a.uv, a.faces, 256) < 0.01
    assert uv_atlas(duck, size=256).overlap > 0.5
    assert "outside [0, 1]" in uv_atlas(spot, size=256).reason
    assert uv_atlas(spot, use_existing_uv=False, size=256).source == "xatlas"


def test_atlas_reunwraps_several_materials():
    truck = load_mesh(mesh_path("milk_truck", "CesiumMilkTruck.glb"))
    a = uv_atlas(truck, size=256)
    assert a.source == "xatlas" and "materials" in a.reason


def test_atlas_rejects_bad_parameters(spot):
    with pytest.raises(InputError, match="size"):
        uv_atlas(spot, size=0)
    with pytest.raises(InputError, match="padding"):
        uv_atlas(spot, padding=-1)


def test_texel_points_lie_on_their_faces(spot_setup):
    mesh, _, _, _, atlas = spot_setup
    tp = texel_points(atlas, 128, mesh.to_unit)
    assert tp.n == len(np.unique(tp.rows * 128 + tp.cols))  # one sample per texel
    tri = mesh.unit_vertices[mesh.faces[tp.face]]
    assert np.allclose(np.einsum("nk,nkc->nc", tp.bary, tri), tp.points)
    assert tp.mask().sum() == tp.n


# ---------------------------------------------------------------- bake


def test_existing_uv_bake_reproduces_ground_truth_texture(fuze_setup):
    mesh, cams, gb, labels = fuze_setup
    T = 512
    atlas = uv_atlas(mesh, size=T)
    assert atlas.source == "existing"
    res = bake_texture(mesh, atlas, cams, gb.albedo, gb, labels, size=T)
    gt = cv2.resize(mesh.textures[0], (T, T), interpolation=cv2.INTER_AREA)
    p = psnr(res.texture, gt, res.coverage_mask)
    assert p > 30.0, p  # measured 37.7 dB (256 px views, 512 texture)
    assert res.n_texels == int(res.coverage_mask.sum()) > 10_000
    assert res.texture.shape == (T, T, 3) and res.texture.dtype == np.uint8
    assert res.label_texel_counts.sum() == res.n_texels - res.n_unseen_texels
    avg = average_texture(mesh, atlas, cams, gb.albedo, gb, size=T)
    assert psnr(avg.texture, gt, avg.coverage_mask) > 30.0  # measured 37.3 dB


def test_xatlas_bake_rerenders_held_out_views(spot_setup):
    mesh, cams, gb, labels, atlas = spot_setup
    res = bake_texture(mesh, atlas, cams, gb.albedo, gb, labels, size=512)
    held = held_out_cameras()
    p = rerender_psnr(mesh, atlas, res.texture, held)
    assert p > 28.0, p  # measured 34.1 dB
    avg = average_texture(mesh, atlas, cams, gb.albedo, gb, size=512)
    assert rerender_psnr(mesh, atlas, avg.texture, held) > 28.0  # measured 33.2 dB


def test_hooks_are_applied(spot_setup):
    mesh, cams, gb, labels, atlas = spot_setup
    calls = []

    def color_fn(v, xy, rgb):
        calls.append(v)
        return np.zeros_like(rgb) + np.float32(0.25)

    def warp_fn(v, xy):
        return xy + 0.0

    res = bake_texture(mesh, atlas, cams, gb.albedo, gb, labels, size=64, color_fn=color_fn, warp_fn=warp_fn)
    assert calls
    assert np.abs(res.texture.astype(int) - 64).max() <= 1  # every texel, padding included


def test_corner_offsets_are_interpolated_and_added(spot_setup):
    mesh, cams, gb, labels, atlas = spot_setup
    grey = lambda v, xy, rgb: np.zeros_like(rgb) + np.float32(0.25)  # noqa: E731
    off = np.zeros((mesh.n_faces, 3, 3), np.float32)
    off[:, 0, 0] = 0.3  # red +0.3 at every face's first corner, 0 at the others
    base = bake_texture(mesh, atlas, cams, gb.albedo, gb, labels, size=128, color_fn=grey)
    res = bake_texture(mesh, atlas, cams, gb.albedo, gb, labels, size=128, color_fn=grey, corner_offsets=off)
    m = res.coverage_mask
    d = (res.texture.astype(float) - base.texture)[m] / 255.0
    assert np.abs(d[:, 1:]).max() <= 1 / 255 + 1e-9  # green and blue untouched
    # the red increase is 0.3 times the first barycentric: between 0 and 0.3, 0.1 on average
    assert d[:, 0].min() >= -1 / 255 and d[:, 0].max() <= 0.3 + 1 / 255
    assert abs(d[:, 0].mean() - 0.1) < 0.02
    with pytest.raises(InputError, match="corner_offsets must have shape"):
        bake_texture(mesh, atlas, cams, gb.albedo, gb, labels, size=64, corner_offsets=off[:5])


def test_gutter_pads_islands(spot_setup):
    mesh, cams, gb, labels, atlas = spot_setup
    T, g = 256, 4
    # constant views: the whole texture (islands, gutters, background) must come out that colour
    views = np.zeros_like(gb.albedo)
    views[gb.mask] = (200, 120, 40)
    res = bake_texture(mesh, atlas, cams, views, gb, labels, size=T, gutter=g)
    assert np.abs(res.texture.astype(int) - (200, 120, 40)).max() <= 1
    # real views: the ring just outside the islands copies the nearest island colours
    res = bake_texture(mesh, atlas, cams, gb.albedo, gb, labels, size=T, gutter=g)
    cov = res.coverage_mask.astype(np.uint8)
    ring = (cv2.dilate(cov, np.ones((3, 3), np.uint8), iterations=2) > 0) & ~res.coverage_mask
    assert ring.sum() > 100
    assert (res.texture[ring].max(1) > 0).all()  # nothing black
    # nearest covered texel of each ring texel (distance transform labels)
    _, lab = cv2.distanceTransformWithLabels(1 - cov, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    src_r, src_c = np.nonzero(cov)
    order = lab[cov > 0]
    lut = np.zeros((lab.max() + 1, 2), int)
    lut[order] = np.stack([src_r, src_c], 1)
    rr, cc = np.nonzero(ring)
    near = res.texture[lut[lab[rr, cc], 0], lut[lab[rr, cc], 1]].astype(int)
    diff = np.abs(res.texture[rr, cc].astype(int) - near).mean()
    assert diff < 20, diff


def test_unseen_face_is_counted_and_filled(spot):
    # a triangle hidden inside spot's body: no camera sees it
    V = spot.unit_vertices
    inner = np.array([[-0.1, -0.05, 0.0], [0.1, -0.05, 0.0], [0.0, 0.1, 0.0]])
    mesh = validate_mesh(np.concatenate([V, inner]), np.concatenate([spot.faces, [[len(V), len(V) + 1, len(V) + 2]]]),
                         source="spot+hidden")
    cams = default_rig(RigConfig(width=128, height=128))
    gb = render_gbuffers(mesh, cams, albedo=lambda p: np.clip(0.5 + 0.4 * p, 0, 1))
    hidden = mesh.n_faces - 1
    assert not (gb.face_id == hidden).any()
    labels = best_area_labels(mesh, gb, cams)
    assert labels[hidden] == -1
    atlas = uv_atlas(mesh, size=256)
    res = bake_texture(mesh, atlas, cams, gb.albedo, gb, labels, size=256)
    tp = texel_points(atlas, 256, mesh.to_unit)
    n_hidden = int((tp.face == hidden).sum())
    assert n_hidden > 0
    # independent count, by the rasterizer's face ids instead of the bake's depth test: a texel is
    # seen when its face owns the pixel it projects to (or one of that pixel's 8 neighbours, for
    # texels on a face's edge) in some view
    seen = np.zeros(tp.n, bool)
    for k, c in enumerate(cams):
        uv, _ = c.project(tp.points)
        x = np.rint(uv[:, 0]).astype(int)
        y = np.rint(uv[:, 1]).astype(int)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                xx, yy = x + dx, y + dy
                inside = (xx >= 0) & (xx < c.width) & (yy >= 0) & (yy < c.height)
                hit = np.zeros(tp.n, bool)
                hit[inside] = gb.face_id[k][yy[inside], xx[inside]] == tp.face[inside]
                seen |= hit
    n_ref = int((~seen).sum())
    assert n_hidden <= res.n_unseen_texels and n_hidden <= n_ref
    assert abs(res.n_unseen_texels - n_ref) <= 0.01 * res.n_texels, (res.n_unseen_texels, n_ref, res.n_texels)
    assert res.n_unseen_texels < 0.2 * res.n_texels
    filled = res.texture[tp.rows[tp.face == hidden], tp.cols[tp.face == hidden]]
    assert filled.min() > 0  # filled from surface neighbours, not left black


def test_bake_rejects_bad_inputs(spot_setup):
    mesh, cams, gb, labels, atlas = spot_setup
    with pytest.raises(InputError, match="labels"):
        bake_texture(mesh, atlas, cams, gb.albedo, gb, labels[:-1], size=64)
    with pytest.raises(InputError, match="labels"):
        bake_texture(mesh, atlas, cams, gb.albedo, gb, np.full_like(labels, len(cams)), size=64)
    with pytest.raises(InputError, match="views"):
        bake_texture(mesh, atlas, cams, gb.albedo.astype(np.float32), gb, labels, size=64)
    with pytest.raises(InputError, match="size"):
        bake_texture(mesh, atlas, cams, gb.albedo, gb, labels, size=3)
    with pytest.raises(InputError, match="gutter"):
        average_texture(mesh, atlas, cams, gb.albedo, gb, size=64, gutter=-2)


def test_anchored_blend_averages_agreeing_views_and_rejects_a_wrong_one(fuze_setup):
    """Fuze's own renders with independent noise in every view, and one view's channels permuted
    wherever it is not the label: against the ground-truth texture, the blend anchored at the labels
    beats the labelled views alone (it averages the noise of the views that agree) and the plain
    average (the wrong pixels disagree with the labelled views and get ~no weight); a tiny sigma is the labelled bake; only ``blend_views`` are blended."""
    mesh, cams, gb, labels = fuze_setup
    T = 512
    atlas = uv_atlas(mesh, size=T)
    gt = cv2.resize(mesh.textures[0], (T, T), interpolation=cv2.INTER_AREA)
    rng = np.random.default_rng(0)
    views = np.clip(gb.albedo.astype(np.float64) + rng.normal(0, 6, gb.albedo.shape), 0, 255).astype(np.uint8)
    # the view with the most foreground is wrong (channels permuted) wherever it is not the label
    wrong = int(gb.mask.reshape(gb.n_views, -1).sum(1).argmax())
    fid = gb.face_id[wrong]
    bad = gb.mask[wrong] & (labels[np.clip(fid, 0, None)] != wrong)
    views[wrong][bad] = views[wrong][bad][:, [2, 0, 1]]
    plain = bake_texture(mesh, atlas, cams, views, gb, labels, size=T)
    blend = bake_texture(mesh, atlas, cams, views, gb, labels, size=T, blend_sigma=0.05)
    avg = average_texture(mesh, atlas, cams, views, gb, size=T)
    m = plain.coverage_mask
    p_plain, p_blend, p_avg = (psnr(r.texture, gt, m) for r in (plain, blend, avg))
    print(f"labels {p_plain:.2f} dB, anchored blend {p_blend:.2f}, average {p_avg:.2f}")
    assert p_blend > p_plain + 1.0 and p_blend > p_avg + 1.0
    tiny = bake_texture(mesh, atlas, cams, views, gb, labels, size=T, blend_sigma=1e-6)
    assert np.abs(tiny.texture.astype(int) - plain.texture.astype(int)).max() <= 1
    only_labelled = bake_texture(mesh, atlas, cams, views, gb, labels, size=T, blend_sigma=0.05,
                                 blend_views=np.array([], dtype=np.int64))
    assert np.abs(only_labelled.texture.astype(int) - plain.texture.astype(int)).max() <= 1
    with pytest.raises(InputError, match="blend_sigma"):
        bake_texture(mesh, atlas, cams, views, gb, labels, size=T, blend_sigma=0.0)
    with pytest.raises(InputError, match="blend_views"):
        bake_texture(mesh, atlas, cams, views, gb, labels, size=T, blend_sigma=0.05, blend_views=np.array([99]))


def test_blend_sigma_follows_the_method_and_zero_turns_it_off():
    """bake.blend_sigma unset: the anchored blend for 'full' (0.1), off (0) for the baselines, so
    'mvs' and 'best-view' stay what their originals are; an explicit value wins either way."""
    from consistentex.config import RunConfig, load_config

    got = {m: RunConfig.model_validate({"method": m}).bake.blend_sigma for m in ("full", "average", "best-view", "mvs")}
    assert got == {"full": 0.1, "average": 0.0, "best-view": 0.0, "mvs": 0.0}
    assert RunConfig.model_validate({}).bake.blend_sigma == 0.1  # full is the default method
    assert load_config(None, ["bake.blend_sigma=0"], method="full").bake.blend_sigma == 0.0
    assert load_config(None, ["bake.blend_sigma=0.05"], method="mvs").bake.blend_sigma == 0.05
    # a written config reads back the same (the filled-in value, not 'unset')
    cfg = RunConfig.model_validate({"method": "mvs"})
    assert RunConfig.model_validate(cfg.model_dump()).bake.blend_sigma == 0.0
    with pytest.raises(Exception, match="blend_sigma"):
        load_config(None, ["bake.blend_sigma=-0.1"], method="full")


def test_displacement_warp_looks_the_field_up_bilinearly():
    H, W = 24, 32
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    field = np.stack([np.sin(xx / 7.0) + 0.1 * yy, np.cos(yy / 5.0) - 0.05 * xx], axis=-1).astype(np.float32)
    warp = displacement_warp({3: field})
    rng = np.random.default_rng(0)
    xy = np.column_stack([rng.uniform(0, W - 1, 400), rng.uniform(0, H - 1, 400)])
    # the textbook bilinear interpolation of the field
    x0, y0 = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    ax, ay = (xy[:, 0] - x0)[:, None], (xy[:, 1] - y0)[:, None]
    ref = ((1 - ay) * ((1 - ax) * field[y0, x0] + ax * field[y0, x1])
           + ay * ((1 - ax) * field[y1, x0] + ax * field[y1, x1]))
    np.testing.assert_allclose(warp(3, xy) - xy, ref, atol=6e-3)  # cv2 quantizes the weights to 1/32 px
    centres = np.column_stack([xx.ravel(), yy.ravel()])
    np.testing.assert_allclose(warp(3, centres) - centres, field.reshape(-1, 2), atol=1e-6)
    assert warp(0, xy) is xy  # a view without a field is not moved
    with pytest.raises(InputError, match="displacement of view 1"):
        displacement_warp({1: np.zeros((4, 4, 3), np.float32)})


def test_sampling_through_the_warp_undoes_a_known_drift_with_one_resampling(spot_setup):
    """Views drifted by known smooth fields, undone exactly: baking the drifted views through the
    inverse displacement must come closer to the bake of the clean views than baking the views
    resampled by that displacement first (two bilinear resamplings)."""
    from consistentex.perturb import PerturbConfig, apply_drift, drift_fields

    mesh, cams, gb, labels, atlas = spot_setup
    H, W = gb.mask.shape[1:]
    drift, _ = drift_fields(gb.mask, PerturbConfig(drift_px=2.5))
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    drifted = np.empty_like(gb.albedo)
    warped = np.empty_like(gb.albedo)
    disp = {}
    for v in range(len(cams)):
        drifted[v] = apply_drift(gb.albedo[v], drift[v], gb.mask[v])
        # drifted(x) = clean(x + drift(x)): clean(p) = drifted(D(p)) where D(p) + drift(D(p)) = p
        d = np.zeros((H, W, 2), np.float32)
        for _ in range(20):
            look = cv2.remap(drift[v], xx + d[..., 0], yy + d[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            d = -look
        disp[v] = d
        warped[v] = cv2.remap(drifted[v], xx + d[..., 0], yy + d[..., 1], cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
    T = 512
    clean = bake_texture(mesh, atlas, cams, gb.albedo, gb, labels, size=T)
    once = bake_texture(mesh, atlas, cams, drifted, gb, labels, size=T, warp_fn=displacement_warp(disp))
    twice = bake_texture(mesh, atlas, cams, warped, gb, labels, size=T)
    raw = bake_texture(mesh, atlas, cams, drifted, gb, labels, size=T)
    # away from the silhouettes (where the two treat the background differently)
    m = cv2.erode(clean.coverage_mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    p_once, p_twice, p_raw = (psnr(r.texture, clean.texture, m) for r in (once, twice, raw))
    assert p_raw < p_twice < p_once, (p_raw, p_twice, p_once)
    assert p_once - p_twice > 1.5, (p_once, p_twice)  # measured 24.25 / 37.56 / 40.51 dB
