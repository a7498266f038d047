import json

import numpy as np
import pytest
from PIL import Image

from consistentex.errors import ViewsError
from consistentex.rig import RigConfig, default_rig
from consistentex.views_io import ACCEPTED_KEYS, distort_normalized, load_transforms, save_transforms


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
    (lambda m: [m["frames"][0].pop(k) for k in ("fl_x", "fl_y")], "no focal length: give fl_x / fl_y .* or camera_angle_x"),
    (lambda m: m["frames"][0].update(fl_x="wide"), "intrinsic 'fl_x' is not a number"),
    (lambda m: m["frames"][0].update(camera_angle_x=4.0), "not a field of view in radians"),
    (lambda m: m.update(camera_model="EQUIRECTANGULAR"), "camera_model 'EQUIRECTANGULAR' is not supported"),
    (lambda m: m.update(camera_model="OPENCV_FISHEYE", p1=0.01), "fisheye model has no tangential"),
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


def _as_blender(meta):
    """The instant-ngp / NeRF-synthetic form of the same views: one global camera_angle_x, no
    fl_x, fl_y, cx, cy, w, h (the principal point at the image centre, the size from the image)."""
    fr0 = meta["frames"][0]
    meta["camera_angle_x"] = 2 * np.arctan(0.5 * fr0["w"] / fr0["fl_x"])
    for fr in meta["frames"]:
        for key in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
            fr.pop(key)


def test_camera_angle_x_gives_the_cameras_of_the_fl_x_form(tmp_path, spot):
    path, cams, imgs, _ = _write(tmp_path, spot)
    ref = load_transforms(path, spot)
    meta = json.loads(path.read_text())
    assert all(fr["cx"] == fr["w"] / 2 and fr["fl_x"] == fr["fl_y"] for fr in meta["frames"])  # what the form implies
    _as_blender(meta)
    path.write_text(json.dumps(meta))
    v = load_transforms(path, spot)
    np.testing.assert_array_equal(v.images, imgs)
    for a, b in zip(ref.cameras, v.cameras):
        np.testing.assert_allclose(b.K, a.K, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(b.R, a.R, atol=1e-12)
        np.testing.assert_allclose(b.t, a.t, atol=1e-12)
        assert (b.width, b.height) == (a.width, a.height)
    # camera_angle_y alone: fl_y from the image height, fl_x equal to it
    meta["camera_angle_y"] = meta.pop("camera_angle_x")
    meta["aabb_scale"] = 16  # instant-ngp's scene box: ignored
    path.write_text(json.dumps(meta))
    np.testing.assert_allclose(load_transforms(path, spot).cameras[0].K, ref.cameras[0].K, rtol=1e-12)
    assert "camera_angle_x, camera_angle_y" in ACCEPTED_KEYS


def _opencv_dist(d):
    k1, k2, k3, k4, p1, p2 = d
    return np.array([k1, k2, p1, p2, k3])


@pytest.mark.parametrize("fisheye", [False, True])
def test_lens_model_matches_opencv(fisheye):
    """The forward lens model against OpenCV's own projection of the same points."""
    import cv2

    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.6, 0.6, (200, 2))
    pts = np.concatenate([xy, np.ones((200, 1))], axis=1).reshape(-1, 1, 3)
    K, zero = np.eye(3), np.zeros(3)
    if fisheye:
        d = np.array([0.05, -0.02, 0.01, -0.005, 0.0, 0.0])
        ref, _ = cv2.fisheye.projectPoints(pts, zero, zero, K, d[:4])
    else:
        d = np.array([-0.12, 0.03, 0.004, 0.0, 0.002, -0.001])
        ref, _ = cv2.projectPoints(pts, zero, zero, K, _opencv_dist(d))
    x, y = distort_normalized(xy[:, 0], xy[:, 1], d, fisheye)
    np.testing.assert_allclose(np.stack([x, y], 1), ref.reshape(-1, 2), atol=1e-10)


@pytest.mark.parametrize("model", ["OPENCV", "OPENCV_FISHEYE"])
def test_distorted_views_are_undistorted_on_import(tmp_path, spot, model):
    """A smooth view photographed through a lens (made with OpenCV's inverse of the lens model)
    comes back as the pinhole view: the same image inside the frame, to a grey level or two."""
    import cv2

    size = 96
    cams = default_rig(RigConfig(width=size, height=size))[:1]
    u, v = np.meshgrid(np.arange(size), np.arange(size))
    clean = np.stack([128 + 90 * np.sin(u / 9.0), 128 + 90 * np.cos(v / 11.0), 128 + 60 * np.sin((u + v) / 13.0)],
                     axis=-1).astype(np.uint8)
    path = save_transforms(tmp_path / "transforms.json", spot, cams, clean[None])
    meta = json.loads(path.read_text())
    fr = meta["frames"][0]
    K = np.array([[fr["fl_x"], 0, fr["cx"] - 0.5], [0, fr["fl_y"], fr["cy"] - 0.5], [0, 0, 1]])
    # Where each pixel of the distorted photo comes from in the pinhole view: OpenCV's iterative
    # inverse of the lens model, applied to every distorted pixel.
    pix = np.stack([u, v], -1).reshape(-1, 1, 2).astype(np.float64)
    if model == "OPENCV":
        d = {"k1": -0.08, "k2": 0.02, "p1": 0.002, "p2": -0.001, "k3": 0.0}
        src = cv2.undistortPoints(pix, K, np.array([d["k1"], d["k2"], d["p1"], d["p2"], d["k3"]]), P=K)
    else:
        d = {"k1": 0.03, "k2": -0.01, "k3": 0.0, "k4": 0.0}
        src = cv2.fisheye.undistortPoints(pix, K, np.array([d["k1"], d["k2"], d["k3"], d["k4"]]), P=K)
    src = src.reshape(size, size, 2).astype(np.float32)
    photo = cv2.remap(clean, src[..., 0], src[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    Image.fromarray(photo).save(tmp_path / fr["file_path"])
    fr.update(d)
    meta["camera_model"] = model
    path.write_text(json.dumps(meta))
    v_in = load_transforms(path, spot)
    inner = np.zeros((size, size), bool)
    inner[8:-8, 8:-8] = True
    err = np.abs(v_in.images[0].astype(float) - clean.astype(float))[inner]
    raw = np.abs(photo.astype(float) - clean.astype(float))[inner]
    assert err.mean() < 1.5 and raw.mean() > 4 * err.mean(), (err.mean(), raw.mean())
    assert v_in.masks is not None and v_in.masks[0][inner].all()
    np.testing.assert_allclose(v_in.cameras[0].K, K)
