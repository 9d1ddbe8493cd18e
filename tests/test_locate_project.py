"""Locate: projection agrees with OpenCV and real calibrations; the augmented cloud carries the
right pixel's semantics; the depth test stops label bleeding at depth discontinuities."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from explorer.camera import CameraModel
from explorer.config import LocateConfig
from explorer.locate import (
    AUGMENTED_CLOUD_DTYPE,
    LidarProjector,
    LocateError,
    augment_cloud,
    pack_rgb,
    unpack_rgb,
)

REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"
_absent = pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real is absent")


def needs_shared(fn):
    return pytest.mark.needs_shared(_absent(fn))


K = np.array([[400.0, 0.0, 159.5], [0.0, 400.0, 119.5], [0.0, 0.0, 1.0]])
# Lidar x forward, y left, z up -> camera optical x right, y down, z forward.
T_CAM_LIDAR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def _cam(model="none", dist=()):
    return CameraModel(320, 240, K, model, np.asarray(dist, dtype=float))


def _inputs(h=240, w=320, p=2):
    conf = np.zeros((p, h, w), np.float32)
    labels = np.zeros((h, w), np.int32)
    inst = np.zeros((h, w), np.int32)
    rgb = np.zeros((h, w, 3), np.uint8)
    return conf, labels, inst, rgb


def test_dtype_and_rgb_packing():
    assert AUGMENTED_CLOUD_DTYPE.names == ("x", "y", "z", "c", "L", "S", "rgb")
    assert AUGMENTED_CLOUD_DTYPE["rgb"] == np.uint32
    rgb = np.array([[255, 0, 0], [1, 2, 3], [0, 0, 255]], np.uint8)
    packed = pack_rgb(rgb)
    assert packed.tolist() == [0xFF0000, 0x010203, 0x0000FF]
    np.testing.assert_array_equal(unpack_rgb(packed), rgb)


def test_each_point_reads_its_own_pixel():
    cam = _cam()
    conf, labels, inst, rgb = _inputs()
    labels[100:140, 150:170] = 2
    inst[100:140, 150:170] = 7
    conf[1, 100:140, 150:170] = 0.8
    conf[0] = 0.1
    rgb[..., 0] = np.arange(320)[None, :] % 256
    rgb[..., 1] = np.arange(240)[:, None]
    # Points straight ahead 5 m away at chosen pixel centres.
    uv = np.array([[160.0, 120.0], [10.0, 20.0], [300.0, 230.0]])
    rays = cam.unproject(uv)
    p_cam = rays / rays[:, 2:3] * 5.0
    p_lidar = (np.linalg.inv(T_CAM_LIDAR) @ np.c_[p_cam, np.ones(3)].T).T[:, :3].astype(np.float32)
    cloud = augment_cloud(p_lidar, T_CAM_LIDAR, cam, conf, labels, inst, rgb, LocateConfig(depth_test=False))
    assert cloud.dtype == AUGMENTED_CLOUD_DTYPE and cloud.size == 3
    np.testing.assert_array_equal(np.stack([cloud["x"], cloud["y"], cloud["z"]], 1), p_lidar)
    assert cloud["L"].tolist() == [2, 0, 0]
    assert cloud["S"].tolist() == [7, 0, 0]
    # Class pixel: its class confidence; background: the largest class confidence there.
    np.testing.assert_allclose(cloud["c"], [0.8, 0.1, 0.1])
    np.testing.assert_array_equal(unpack_rgb(cloud["rgb"])[:, :2], [[160, 120], [10, 20], [300 % 256, 230]])


def test_filters_depth_window_and_image_bounds():
    cam = _cam()
    conf, labels, inst, rgb = _inputs()
    cfg = LocateConfig(min_depth_m=1.0, max_depth_m=10.0, depth_test=False)
    # lidar frame: x forward.
    pts = np.array(
        [
            [5.0, 0.0, 0.0],  # kept
            [-5.0, 0.0, 0.0],  # behind
            [0.5, 0.0, 0.0],  # too near
            [20.0, 0.0, 0.0],  # too far
            [5.0, 10.0, 0.0],  # left of the image
            [5.0, 0.0, -4.0],  # below the image
        ],
        np.float32,
    )
    cloud, index = LidarProjector(cam, T_CAM_LIDAR, cfg).augment(pts, conf, labels, inst, rgb, return_index=True)
    assert index.tolist() == [0]
    assert cloud.size == 1


def test_fold_guard_drops_rays_outside_the_lens_field_of_view():
    # k1 < 0 strong barrel: far off-axis rays fold back into the image without the guard.
    cam = _cam("plumb_bob", [-0.9, 0.0, 0.0, 0.0, 0.0])
    xy = np.array([[1.05, 0.0]])  # 46 degrees off-axis; 1 + k1 r^2 ~ 0 maps it near the centre
    assert 0 <= cam.project(np.array([[1.05, 0.0, 1.0]]))[0][0, 0] < cam.width  # it does fold
    conf, labels, inst, rgb = _inputs()
    p_cam = np.c_[xy * 3.0, [3.0]]
    p_lidar = (np.linalg.inv(T_CAM_LIDAR) @ np.c_[p_cam, [1.0]].T).T[:, :3]
    cloud = augment_cloud(p_lidar, T_CAM_LIDAR, cam, conf, labels, inst, rgb)
    assert cloud.size == 0


def test_depth_test_stops_label_bleeding_behind_a_foreground_edge():
    cam = _cam()
    conf, labels, inst, rgb = _inputs(p=1)
    # A mineral patch on a near pillar at 2 m covers the image's left half in the label map;
    # the wall at 8 m behind it shows through the sparse scan between pillar points.
    labels[:, :160] = 1
    inst[:, :160] = 3
    conf[0, :, :160] = 0.9
    v, u = np.mgrid[0:240:2, 0:160:2]
    near_uv = np.stack([u.ravel(), v.ravel()], 1).astype(float)
    far_uv = near_uv + [1.0, 1.0]  # interleaved with the near points, same region
    near = cam.unproject(near_uv) * 2.0
    far = cam.unproject(far_uv) * 8.0
    near = near / near[:, 2:3] * 2.0
    far = far / far[:, 2:3] * 8.0
    p_cam = np.concatenate([near, far])
    p_lidar = (np.linalg.inv(T_CAM_LIDAR) @ np.c_[p_cam, np.ones(len(p_cam))].T).T[:, :3].astype(np.float32)
    n = len(near)
    off = augment_cloud(p_lidar, T_CAM_LIDAR, cam, conf, labels, inst, rgb, LocateConfig(depth_test=False))
    assert (off["L"][n:] == 1).all()  # bleeding without the test
    on = augment_cloud(
        p_lidar, T_CAM_LIDAR, cam, conf, labels, inst, rgb, LocateConfig(depth_test=True, depth_test_kernel_px=3)
    )
    assert (on["L"][:n] == 1).all() and (on["S"][:n] == 3).all()
    assert (on["L"][n:] == 0).all() and (on["S"][n:] == 0).all() and (on["c"][n:] == 0).all()


def test_bad_inputs_raise():
    cam = _cam()
    conf, labels, inst, rgb = _inputs()
    proj = LidarProjector(cam, T_CAM_LIDAR, LocateConfig())
    with pytest.raises(LocateError, match=r"points must be \(N, 3\)"):
        proj.augment(np.zeros((4, 2)), conf, labels, inst, rgb)
    with pytest.raises(LocateError, match="confidence must be"):
        proj.augment(np.zeros((4, 3)), conf[:, :10], labels, inst, rgb)
    with pytest.raises(LocateError, match="labels must lie in"):
        proj.augment(np.zeros((4, 3)), conf, labels + 3, inst, rgb)
    with pytest.raises(LocateError, match="odd"):
        LidarProjector(cam, T_CAM_LIDAR, LocateConfig(depth_test_kernel_px=4))
    with pytest.raises(LocateError, match="homogeneous"):
        LidarProjector(cam, np.eye(3), LocateConfig())


def test_one_numpy_pass_on_a_131k_scan():
    rng = np.random.default_rng(0)
    pts = rng.uniform([-20, -20, -3], [20, 20, 3], (131072, 3)).astype(np.float32)
    conf, labels, inst, rgb = _inputs()
    cloud = augment_cloud(pts, T_CAM_LIDAR, _cam("plumb_bob", [-0.1, 0.01, 0, 0, 0]), conf, labels, inst, rgb)
    assert 0 < cloud.size < pts.shape[0]


def _pjlab():
    o3d = pytest.importorskip("open3d")
    root = REAL / "pjlab_lidar2camera" / "auto_calib"
    intr = json.loads((root / "center_camera-intrinsic.json").read_text())["center_camera-intrinsic"]["param"]
    extr = json.loads((root / "top_center_lidar-to-center_camera-extrinsic.json").read_text())
    T = np.array(extr["top_center_lidar-to-center_camera-extrinsic"]["param"]["sensor_calib"]["data"], float)
    K_ = np.array(intr["cam_K"]["data"], float)
    dist = np.array(intr["cam_dist"]["data"], float).ravel()
    cam = CameraModel(intr["img_dist_w"], intr["img_dist_h"], K_, "plumb_bob", dist)
    pts = np.asarray(o3d.io.read_point_cloud(str(root / "calib.pcd")).points, dtype=np.float32)
    return cam, T, pts, root


@needs_shared
def test_pjlab_projection_matches_cv2_project_points():
    cam, T, pts, root = _pjlab()
    assert pts.shape == (85546, 3)
    proj = LidarProjector(cam, T, LocateConfig(depth_test=False))
    index, pix, depth = proj.project(pts)
    assert index.size > 5000
    p_cam = pts[index].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    uv, _ = cam.project(p_cam)
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    ref, _ = cv2.projectPoints(pts[index].astype(np.float64), rvec, T[:3, 3], cam.K, cam.distortion)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=0.01)
    np.testing.assert_array_equal(pix, np.rint(ref.reshape(-1, 2)).astype(np.int64))
    # The augmented cloud reads the real image's colour at those pixels.
    img = cv2.cvtColor(cv2.imread(str(root / "calib.png")), cv2.COLOR_BGR2RGB)
    conf = np.zeros((1, cam.height, cam.width), np.float32)
    zeros = np.zeros((cam.height, cam.width), np.int32)
    cloud = proj.augment(pts, conf, zeros, zeros, img)
    np.testing.assert_array_equal(unpack_rgb(cloud["rgb"]), img[pix[:, 1], pix[:, 0]])


def _kitti_calib(path):
    vals = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            key, rest = line.split(":", 1)
            vals[key] = np.array(rest.split(), float)
    P2 = vals["P2"].reshape(3, 4)
    R0 = np.eye(4)
    R0[:3, :3] = vals["R0_rect"].reshape(3, 3)
    Tr = np.eye(4)
    Tr[:3] = vals["Tr_velo_to_cam"].reshape(3, 4)
    return P2, R0, Tr


def _box_corners_rect(h, w, length, x, y, z, ry):
    """KITTI 3D box -> (8, 3) corners in the rectified camera-0 frame (y down, bottom centre)."""
    xs = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * length / 2
    ys = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * h
    zs = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    R = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
    return (R @ np.stack([xs, ys, zs])).T + [x, y, z]


@needs_shared
@pytest.mark.parametrize("frame", ["000000", "000001", "000114"])
def test_kitti_label_boxes_project_onto_their_2d_boxes(frame):
    root = REAL / "kitti" / "training"
    P2, R0, Tr = _kitti_calib(root / "calib" / f"{frame}.txt")
    K2 = P2[:, :3]
    # P2 = K2 [I | t2]: camera 2 sits at a baseline offset from the rectified camera 0.
    T_cam2_rect = np.eye(4)
    T_cam2_rect[:3, 3] = np.linalg.solve(K2, P2[:, 3])
    T_cam2_velo = T_cam2_rect @ R0 @ Tr
    img = cv2.imread(str(root / "image_2" / f"{frame}.png"))
    cam = CameraModel(img.shape[1], img.shape[0], K2)
    proj = LidarProjector(cam, T_cam2_velo, LocateConfig(max_depth_m=100.0, depth_test=False))
    checked = 0
    for line in (root / "label_2" / f"{frame}.txt").read_text().splitlines():
        f = line.split()
        if f[0] != "Car" or float(f[1]) != 0.0 or int(f[2]) != 0:
            continue
        box2d = np.array(f[4:8], float)
        h, w, length, x, y, z, ry = map(float, f[8:15])
        corners_rect = _box_corners_rect(h, w, length, x, y, z, ry)
        corners_velo = (np.linalg.inv(R0 @ Tr) @ np.c_[corners_rect, np.ones(8)].T).T[:, :3]
        p_cam = corners_velo @ T_cam2_velo[:3, :3].T + T_cam2_velo[:3, 3]
        uv, in_front = cam.project(p_cam)
        assert in_front.all()
        mine = np.r_[uv.min(0), uv.max(0)]
        np.testing.assert_allclose(mine, box2d, atol=2.0)
        # The projector keeps all 8 corners (inside the image, in the depth window).
        assert proj.project(corners_velo.astype(np.float32))[0].size == 8
        checked += 1
    if frame == "000000":
        assert checked == 0  # no unoccluded, untruncated car in this frame
    else:
        assert checked >= 1
