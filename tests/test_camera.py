"""Camera models agree with OpenCV's own projection and invert exactly."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from explorer.camera import CameraModel

K = np.array([[900.0, 0.0, 640.0], [0.0, 880.0, 360.0], [0.0, 0.0, 1.0]])
MODELS = {
    "plumb_bob": np.array([-0.28, 0.09, 0.001, -0.0005, -0.012]),
    "rational_polynomial": np.array([-0.2, 0.05, 0.0008, 0.0003, 0.01, 0.02, 0.001, 0.003]),
    "equidistant": np.array([-0.03, 0.01, -0.004, 0.001]),
}


def _points(n=500, seed=0):
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.5, 20.0, n)
    x = rng.uniform(-0.6, 0.6, n) * z
    y = rng.uniform(-0.35, 0.35, n) * z
    return np.stack([x, y, z], axis=1)


@pytest.mark.parametrize("model", sorted(MODELS))
def test_project_matches_opencv(model):
    cam = CameraModel(1280, 720, K, model, MODELS[model])
    pts = _points()
    uv, in_front = cam.project(pts)
    assert in_front.all()
    if model == "equidistant":
        ref, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, MODELS[model])
    else:
        ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, MODELS[model])
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)


@pytest.mark.parametrize("model", sorted(MODELS))
def test_unproject_inverts_project(model):
    cam = CameraModel(1280, 720, K, model, MODELS[model])
    pts = _points(seed=1)
    uv, _ = cam.project(pts)
    rays = cam.unproject(uv)
    expected = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    np.testing.assert_allclose(rays, expected, atol=1e-9)


def test_points_behind_camera_are_masked():
    cam = CameraModel(640, 480, K)
    uv, in_front = cam.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 2.0]]))
    assert in_front.tolist() == [False, True]
    assert np.isnan(uv[0]).all()


def test_bad_model_and_extra_coefficients_raise():
    with pytest.raises(ValueError, match="unsupported distortion model"):
        CameraModel(640, 480, K, "kannala", np.zeros(4))
    with pytest.raises(ValueError, match="non-zero extras"):
        CameraModel(640, 480, K, "equidistant", np.ones(5))


@settings(max_examples=50, deadline=None)
@given(st.floats(-0.4, 0.4), st.floats(-0.3, 0.3), st.floats(0.3, 30.0))
def test_plumb_bob_roundtrip_property(x, y, z):
    cam = CameraModel(1280, 720, K, "plumb_bob", MODELS["plumb_bob"])
    p = np.array([[x * z, y * z, z]])
    uv, _ = cam.project(p)
    ray = cam.unproject(uv)[0]
    np.testing.assert_allclose(ray, p[0] / np.linalg.norm(p[0]), atol=1e-8)
