import numpy as np
import pytest

from consistentex.cameras import (Camera, intrinsics, look_at, opencv_to_opengl_c2w, opengl_c2w_to_opencv,
                                  stack_cameras, unstack_cameras)
from consistentex.errors import InputError
from consistentex.rig import RigConfig, default_rig


def _random_pose(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return R, rng.normal(size=3)


def test_opengl_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        R, t = _random_pose(rng)
        R2, t2 = opengl_c2w_to_opencv(opencv_to_opengl_c2w(R, t))
        np.testing.assert_allclose(R2, R, atol=1e-12)
        np.testing.assert_allclose(t2, t, atol=1e-12)


def test_opengl_axes_meaning():
    # An OpenCV camera at (0, 0, 5) looking at the origin: OpenGL c2w has -z toward the origin and +y up.
    R, t = look_at(np.array([0, 0, 5.0]), np.zeros(3), up=(0, 1, 0))
    c2w = opencv_to_opengl_c2w(R, t)
    np.testing.assert_allclose(c2w[:3, 3], [0, 0, 5], atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 2], [0, 0, 1], atol=1e-12)  # OpenGL looks along -z
    np.testing.assert_allclose(c2w[:3, 1], [0, 1, 0], atol=1e-12)  # up stays up
    cam = Camera(intrinsics(64, 64, 40), R, t, 64, 64)
    # A point above the origin appears above the image centre (smaller row), one to the +x side
    # (seen from +z, +x is to the right) appears to the right.
    uv, z = cam.project(np.array([[0, 0.5, 0], [0.5, 0, 0]]))
    assert uv[0, 1] < 31.5 and uv[1, 0] > 31.5 and np.all(z > 0)


def test_projection_matches_pixel_rays():
    cam = default_rig(RigConfig(width=40, height=30))[3]
    o, d = cam.pixel_rays()
    X = o + 2.5 * d
    uv, z = cam.project(X)
    ys, xs = np.mgrid[0:30, 0:40]
    np.testing.assert_allclose(uv[..., 0], xs, atol=1e-9)
    np.testing.assert_allclose(uv[..., 1], ys, atol=1e-9)
    np.testing.assert_allclose(z, 2.5, atol=1e-12)


def test_rig_frames_bounding_sphere():
    cfg = RigConfig()
    cams = default_rig(cfg)
    assert len(cams) == cfg.n_views() == 26
    # The unit sphere's centre is at the image centre and its points project inside the image.
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(500, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    for c in cams:
        uv, z = c.project(pts)
        assert np.all(z > 0)
        assert uv.min() >= 0 and uv.max() <= 511
        uv0, _ = c.project(np.zeros((1, 3)))
        np.testing.assert_allclose(uv0[0], [255.5, 255.5], atol=1e-6)


def test_stack_round_trip():
    cams = default_rig(RigConfig(width=32, height=32))
    back = unstack_cameras(stack_cameras(cams))
    for a, b in zip(cams, back):
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
        assert Camera.from_dict(a.to_dict()).width == a.width


@pytest.mark.parametrize("bad, msg", [
    (np.full((4, 4), np.nan), "non-finite"),
    (np.zeros((4, 4)), "singular"),
    (np.diag([2.0, 2.0, 2.0, 1.0]), "orthonormal"),
    (np.eye(3)[:2], "4x4"),
])
def test_bad_c2w(bad, msg):
    with pytest.raises(InputError, match=msg):
        opengl_c2w_to_opencv(bad)
