import json

import numpy as np
import pytest
from PIL import Image

from consistentex.errors import ViewsError
from consistentex.rig import RigConfig, default_rig
from consistentex.views_io import load_transforms, save_transforms


def _write(tmp_path, spot, n=3, size=24):
    cams = default_rig(RigConfig(width=size, height=size))[:n]
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8)
    masks = rng.random((n, size, size)) > 0.5
    path = save_transforms(tmp_path / "transforms.json", spot, cams, imgs, masks)
    return path, cams, imgs, masks


def test_round_trip(tmp_path, spot):
    path, cams, imgs, masks = _write(tmp_path, spot)
    v = load_transforms(path, spot)
    np.testing.assert_array_equal(v.images, imgs)
    np.testing.assert_array_equal(v.masks, masks)
    for a, b in zip(cams, v.cameras):
        np.testing.assert_allclose(b.K, a.K, atol=1e-9)
        np.testing.assert_allclose(b.R, a.R, atol=1e-9)
        np.testing.assert_allclose(b.t, a.t, atol=1e-9)


def test_poses_are_in_mesh_coordinates(tmp_path, spot):
    path, cams, _, _ = _write(tmp_path, spot, n=1)
    meta = json.loads(path.read_text())
    c2w = np.array(meta["frames"][0]["transform_matrix"])
    # The camera centre in the json is the unit-frame centre mapped back to mesh coordinates.
    np.testing.assert_allclose(c2w[:3, 3], spot.from_unit(cams[0].center), atol=1e-9)
    # nerfstudio's cx puts pixel centres at i + 0.5.
    assert meta["frames"][0]["cx"] == pytest.approx(12.0)


def _edit(path, fn):
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize("edit, msg", [
    (lambda m: m["frames"][0].update(file_path="../outside.png"), "leaves the folder"),
    (lambda m: m["frames"][0].update(file_path="images/missing.png"), "not found"),
    (lambda m: m["frames"][0].update(w=99), "disagrees|but w, h say"),
    (lambda m: m["frames"][0].update(transform_matrix=[[float("nan")] * 4] * 4), "non-finite"),
    (lambda m: m["frames"][0].update(transform_matrix=[[0.0] * 4] * 4), "singular"),
    (lambda m: m["frames"][0].pop("fl_x"), "intrinsic 'fl_x'"),
    (lambda m: m.update(frames=[]), "no 'frames'"),
])
def test_refusals(tmp_path, spot, edit, msg):
    path, *_ = _write(tmp_path, spot)
    _edit(path, edit)
    with pytest.raises(ViewsError, match=msg):
        load_transforms(path, spot)


def test_undecodable_and_too_large(tmp_path, spot):
    path, *_ = _write(tmp_path, spot)
    (tmp_path / "images" / "view_000.png").write_bytes(b"garbage")
    with pytest.raises(ViewsError, match="cannot decode"):
        load_transforms(path, spot)
    path, *_ = _write(tmp_path, spot)
    with pytest.raises(ViewsError, match="over the limit"):
        load_transforms(path, spot, max_pixels=100)


def test_mask_path_and_global_intrinsics(tmp_path, spot):
    path, cams, imgs, masks = _write(tmp_path, spot, n=2)
    meta = json.loads(path.read_text())
    for k, fr in enumerate(meta["frames"]):
        Image.fromarray(imgs[k]).save(tmp_path / f"rgb{k}.png")
        Image.fromarray((masks[k] * 255).astype(np.uint8)).save(tmp_path / f"m{k}.png")
        fr["file_path"] = f"rgb{k}.png"
        fr["mask_path"] = f"m{k}.png"
        for key in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
            meta[key] = fr.pop(key)
    path.write_text(json.dumps(meta))
    v = load_transforms(path, spot)
    np.testing.assert_array_equal(v.masks, masks)
    np.testing.assert_allclose(v.cameras[1].K, cams[1].K)
