"""Track: DBSCAN known answers, pose interpolation, voxel means, IoMV association, transitive
merges, the spatial index against brute force, checkpoint round trip."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from explorer.config import TrackConfig
from explorer.files import write_atomic
from explorer.locate import AUGMENTED_CLOUD_DTYPE
from explorer.track import (
    AabbGrid,
    DepositMap,
    Observation,
    PoseBuffer,
    PoseError,
    TrackError,
    dbscan_labels,
    iomv,
    largest_cluster_mask,
    observations_from_cloud,
    voxel_merge,
)


def _xyz(rows):
    a = np.asarray(rows, float)
    return np.c_[a, np.zeros((len(a), 3 - a.shape[1]))] if a.shape[1] < 3 else a


def test_dbscan_scikit_learn_documentation_example():
    # sklearn.cluster.DBSCAN docstring: eps=3, min_samples=2 -> [0, 0, 0, 1, 1, -1].
    X = _xyz([[1, 2], [2, 2], [2, 3], [8, 7], [8, 8], [25, 80]])
    labels = dbscan_labels(X, eps=3, min_points=2)
    assert (labels[:3] == labels[0]).all() and (labels[3:5] == labels[3]).all()
    assert labels[0] != labels[3] and labels[0] >= 0 and labels[3] >= 0
    assert labels[5] == -1


def test_dbscan_border_points_and_min_points_counts_the_point_itself():
    # On a line: x=1 has 3 neighbours within 1.1 (itself included) -> core; x=0 and x=2 are
    # border points of its cluster; 10 and 10.5 have 2 each -> noise at min_points=3.
    X = _xyz([[0.0], [1.0], [2.0], [10.0], [10.5]])
    labels = dbscan_labels(X, eps=1.1, min_points=3)
    assert labels[0] == labels[1] == labels[2] >= 0
    assert labels[3] == labels[4] == -1
    # At min_points=2 the far pair is its own cluster.
    labels = dbscan_labels(X, eps=1.1, min_points=2)
    assert labels[3] == labels[4] >= 0 and labels[3] != labels[0]


def test_largest_cluster_and_tie_break():
    X = _xyz([[0], [0.1], [0.2], [5], [5.1], [9]])
    assert largest_cluster_mask(X, 0.15, 2).tolist() == [True, True, True, False, False, False]
    # Two clusters of equal size: the one holding the lowest index wins.
    Y = _xyz([[5], [5.1], [0], [0.1]])
    assert largest_cluster_mask(Y, 0.15, 2).tolist() == [True, True, False, False]
    assert not largest_cluster_mask(_xyz([[0], [9]]), 0.1, 2).any()


def test_pose_buffer_interpolates_translation_linearly_and_rotation_by_slerp():
    buf = PoseBuffer()
    T0, T1 = np.eye(4), np.eye(4)
    T1[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    T1[:3, 3] = [2.0, 4.0, 0.0]
    buf.append(1_000, T0)
    buf.append(2_000, T1)
    mid = buf.at(1_250)
    np.testing.assert_allclose(mid[:3, 3], [0.5, 1.0, 0.0])
    np.testing.assert_allclose(Rotation.from_matrix(mid[:3, :3]).as_euler("zyx", degrees=True), [22.5, 0, 0], atol=1e-9)
    np.testing.assert_allclose(buf.at(2_000), T1)
    with pytest.raises(PoseError, match="outside the odometry span"):
        buf.at(2_001)
    with pytest.raises(PoseError, match="does not increase"):
        buf.append(2_000, T1)
    assert np.allclose(PoseBuffer(max_extrapolation_ns=10, _stamps=[5], _poses=[T1]).at(12), T1)


def test_voxel_merge_keeps_exact_means_regardless_of_merge_order():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 0.2, (500, 3)).astype(np.float32)
    conf = rng.uniform(0, 1, 500).astype(np.float32)
    once = voxel_merge(pts, np.ones(500), conf, 0.05)
    a = voxel_merge(pts[:200], np.ones(200), conf[:200], 0.05)
    b = voxel_merge(pts[200:], np.ones(300), conf[200:], 0.05)
    twice = voxel_merge(np.r_[b[0], a[0]], np.r_[b[1], a[1]], np.r_[b[2], a[2]], 0.05)
    for x, y in zip(once, twice, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    assert once[1].sum() == 500 and once[0].shape[0] <= 64
    # Each voxel's point is the mean of the raw points in it.
    key = np.floor(pts / 0.05).astype(int)
    for k in range(0, once[0].shape[0], 7):
        cell = np.floor(once[0][k] / 0.05).astype(int)
        inside = (key == cell).all(1)
        np.testing.assert_allclose(once[0][k], pts[inside].mean(0), rtol=1e-5)
        assert once[1][k] == inside.sum()


def test_iomv_known_values():
    assert iomv([0, 0, 0], [1, 1, 1], [0.5, 0, 0], [1.5, 1, 1]) == pytest.approx(0.5)
    assert iomv([0, 0, 0], [4, 4, 4], [1, 1, 1], [2, 2, 2]) == pytest.approx(1.0)
    assert iomv([0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]) == 0.0
    # Flat patches (zero thickness) only overlap once padded.
    assert iomv([0, 0, 0], [1, 1, 0], [0.5, 0, 0], [1.5, 1, 0]) == 0.0
    assert iomv([0, 0, 0], [1, 1, 0], [0.5, 0, 0], [1.5, 1, 0], min_extent=0.05) == pytest.approx(0.5)


def _patch(x0, x1, y0=0.0, y1=1.0, label=1, n=400, seed=0, sensor=(0.0, -3.0, 0.0), stamp=0):
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.normal(0, 0.005, n)].astype(np.float32)
    return Observation(label, 1, pts, np.full(n, 0.7, np.float32), np.asarray(sensor, float), stamp)


CFG = TrackConfig(rho=0.1, voxel_m=0.05)


def test_association_merges_same_class_overlaps_only():
    m = DepositMap(CFG)
    r = m.integrate([_patch(0, 1), _patch(5, 6)])
    assert r.created == [1, 2] and len(m) == 2
    r = m.integrate([_patch(0.3, 1.3, seed=1, sensor=(0, -5, 0)), _patch(0.2, 1.2, label=2, seed=2)])
    assert r.updated == [1] and r.created == [3]
    assert len(m) == 3
    box = m.boxes[1]
    assert box.n_observations == 2
    np.testing.assert_allclose(box.viewpoint, [0, -4, 0])
    assert box.aabb_min[0] == pytest.approx(0, abs=0.01) and box.aabb_max[0] == pytest.approx(1.3, abs=0.01)
    assert box.weights.sum() == 800  # every raw point counted once
    assert m.frames == 2


def test_observation_bridging_two_boxes_merges_them_into_the_oldest():
    m = DepositMap(CFG)
    m.integrate([_patch(0, 1), _patch(1.5, 2.5)])
    r = m.integrate([_patch(0.5, 2.0, seed=4)])
    assert list(m.boxes) == [1]
    assert r.absorbed == {2: 1}
    assert m.resolve(2) == 1 and m.resolve(1) == 1
    assert m.boxes[1].n_observations == 3


def test_merge_that_grows_a_box_into_a_neighbour_absorbs_it():
    # Padded z thickness is the same for all, so IoMV reduces to areas in x-y.
    cfg = TrackConfig(rho=0.3, voxel_m=0.05, min_box_extent_m=0.05)
    m = DepositMap(cfg)
    m.integrate([_patch(2.0, 3.0, y0=0.0, y1=2.0, n=1600, seed=1), _patch(0.0, 0.5, y0=0.0, y1=2.0, n=800, seed=2)])
    # A: x [0.4, 2.4], y [0, 0.4]: vs box 2 0.04 / 0.8 = 0.05, vs box 1 0.16 / 0.8 = 0.2 -> new box 3.
    r = m.integrate([_patch(0.4, 2.4, y0=0.0, y1=0.4, n=400, seed=3)])
    assert r.created == [3] and len(m) == 3
    # B: x [0.45, 2.25], y [0, 2]: vs box 3 0.72 / 0.8 = 0.9 (merge), vs box 1 0.5 / 2 = 0.25 and
    # vs box 2 0.1 / 1 = 0.1 (no merge). Grown box 3 = x [0.4, 2.4], y [0, 2] then overlaps box 1
    # by 0.8 / 2 = 0.4 > rho (merge, transitively) and box 2 by 0.2 / 1 = 0.2 (no merge).
    r = m.integrate([_patch(0.45, 2.25, y0=0.0, y1=2.0, n=1600, seed=4)])
    assert sorted(m.boxes) == [1, 2]
    assert r.absorbed == {3: 1} and r.updated == [1]
    assert m.resolve(3) == 1
    assert m.boxes[1].n_observations == 3


def test_observations_from_cloud_keeps_largest_cluster_in_world_frame():
    rng = np.random.default_rng(0)
    n = 300
    inst = np.c_[rng.uniform(0, 0.5, n), rng.uniform(0, 0.5, n), np.zeros(n)]
    bleed = np.array([[3.0, 3.0, 0.0], [3.01, 3.0, 0.0], [3.0, 3.01, 0.0]])  # far-behind label bleed
    tiny = rng.uniform(5, 5.05, (5, 3))  # below min_instance_points
    xyz = np.r_[inst, bleed, tiny, [[9.0, 9.0, 9.0]]]
    cloud = np.zeros(len(xyz), AUGMENTED_CLOUD_DTYPE)
    cloud["x"], cloud["y"], cloud["z"] = xyz.T
    cloud["L"] = np.r_[np.full(n + 3, 2), np.full(5, 1), [0]]
    cloud["S"] = np.r_[np.full(n + 3, 4), np.full(5, 9), [0]]
    cloud["c"] = 0.6
    T = np.eye(4)
    T[:3, 3] = [10, 0, 1]
    obs = observations_from_cloud(
        cloud, T, TrackConfig(dbscan_eps_m=0.1, dbscan_min_points=5, min_instance_points=10), 7
    )
    assert len(obs) == 1
    o = obs[0]
    assert (o.label, o.instance, o.stamp_ns) == (2, 4, 7)
    assert o.points.dtype == np.float32 and o.points.shape == (n, 3)
    np.testing.assert_allclose(o.points, inst + [10, 0, 1], atol=1e-5)
    np.testing.assert_allclose(o.sensor_position, [10, 0, 1])
    with pytest.raises(TrackError, match="AUGMENTED_CLOUD_DTYPE"):
        observations_from_cloud(np.zeros(3), T, TrackConfig())


@settings(max_examples=30, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(-20, 20),
            st.floats(-20, 20),
            st.floats(-3, 3),
            st.floats(0.05, 4),
            st.floats(0.05, 4),
            st.floats(0.0, 0.5),
        ),
        min_size=1,
        max_size=40,
    ),
    st.floats(0.3, 5.0),
)
def test_grid_query_equals_brute_force(boxes, cell):
    grid = AabbGrid(cell)
    for i, (x, y, z, dx, dy, dz) in enumerate(boxes):
        grid.insert(i, np.array([x, y, z]), np.array([x + dx, y + dy, z + dz]))
    lo, hi = np.array([-2.0, -2.0, -1.0]), np.array([3.0, 1.0, 1.0])
    brute = {
        i
        for i, (x, y, z, dx, dy, dz) in enumerate(boxes)
        if x <= hi[0] and x + dx >= lo[0] and y <= hi[1] and y + dy >= lo[1] and z <= hi[2] and z + dz >= lo[2]
    }
    assert brute <= grid.query(lo, hi)  # the grid may add near misses, never lose a hit
    for i in range(0, len(boxes), 2):
        grid.remove(i)
    assert not any(i % 2 == 0 for i in grid.query(lo, hi))


def test_checkpoint_round_trip_and_resume_equals_uninterrupted(tmp_path):
    frames = [[_patch(0, 1, seed=s, stamp=s), _patch(4, 5, label=2, seed=s + 50, stamp=s)] for s in range(4)]
    frames += [[_patch(0.5, 2.0, seed=9, stamp=9)]]
    straight = DepositMap(CFG)
    for f in frames:
        straight.integrate(f)
    resumed = DepositMap(CFG)
    for f in frames[:2]:
        resumed.integrate(f)
    path = tmp_path / "map.npz"
    write_atomic(path, resumed.to_bytes())
    assert path.stat().st_size > 0
    resumed = DepositMap.from_bytes(path.read_bytes())
    assert resumed.config == CFG
    for f in frames[2:]:
        resumed.integrate(f)
    a, b = straight.to_arrays(), resumed.to_arrays()
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    again = type(straight).from_bytes(straight.to_bytes())
    assert sorted(again.boxes) == sorted(straight.boxes) and again.frames == 5
    assert again.candidates(1, np.array([0.0, 0, 0]), np.array([1.0, 1, 0])) == {1}
    with pytest.raises(TrackError, match="not a deposit map checkpoint"):
        DepositMap.from_arrays({"points": np.zeros((1, 3))})


def test_memory_stays_bounded_under_repeated_observation():
    m = DepositMap(TrackConfig(voxel_m=0.05, max_sensor_positions=8))
    for s in range(30):
        m.integrate([_patch(0, 1, seed=s, sensor=(s, -3, 0))])
    box = m.boxes[1]
    assert len(m) == 1 and box.n_observations == 30
    assert box.n_points <= 21 * 21 * 2  # voxels of a 1 m x 1 m patch, +-1 layer
    assert box.sensor_positions.shape[0] <= 8
    np.testing.assert_allclose(box.viewpoint, [14.5, -3, 0])


def _vein(start, direction, length, width_dir, width=0.1, n=600, seed=0, label=1, sensor=(0.0, -3.0, 1.0)):
    """Points of a thin strip: start (3,), unit direction (3,) and width direction (3,), metres."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0.0, length, n)[:, None]
    w = rng.uniform(-width / 2, width / 2, n)[:, None]
    pts = np.asarray(start, float) + s * np.asarray(direction, float) + w * np.asarray(width_dir, float)
    pts += rng.normal(0.0, 0.005, pts.shape)
    return Observation(label, 1, pts.astype(np.float32), np.full(n, 0.7, np.float32), np.asarray(sensor, float))


def test_parallel_veins_at_45_degrees_stay_apart_only_with_the_proximity_condition():
    # Two parallel 3 m veins dipping at 45 degrees on the wall y = 0, 1 m apart (perpendicular,
    # in the wall). Their AABBs (2.1 x 2.1 m in x-z, shifted 0.71 m in x and in z) overlap by
    # IoMV 1.41^2 / 2.12^2 = 0.44 > rho although no point of one is within 0.9 m of the other.
    d = np.array([1.0, 0.0, 1.0]) / np.sqrt(2)
    across = np.array([-1.0, 0.0, 1.0]) / np.sqrt(2)
    a = _vein([0.0, 0.0, 0.0], d, 3.0, across, seed=1)
    b = _vein(1.0 * across, d, 3.0, across, seed=2)
    lo_a, hi_a = a.points.min(0), a.points.max(0)
    lo_b, hi_b = b.points.min(0), b.points.max(0)
    assert iomv(lo_a, hi_a, lo_b, hi_b, 0.05) > 0.3
    gaps = np.linalg.norm(a.points[:, None, :] - b.points[None, :, :], axis=2)
    assert gaps.min() > 0.85
    paper = DepositMap(TrackConfig(association_max_gap_m=0.0))
    paper.integrate([a])
    paper.integrate([b])
    assert len(paper) == 1  # the failure: one box for two veins
    m = DepositMap(TrackConfig())
    m.integrate([a])
    r = m.integrate([b])
    assert len(m) == 2 and r.created == [2]
    # a second, overlapping view of vein a still lands in its box, and bridging pieces of one
    # vein still merge transitively
    r = m.integrate([_vein(0.5 * d, d, 3.0, across, seed=3)])
    assert r.updated == [1] and len(m) == 2
    assert m.boxes[1].n_observations == 2


def test_deposits_across_a_diagonal_drift_stay_apart():
    # A drift along the world diagonal, 3.5 m wide: the AABB of an 8 m vein along one wall is a
    # 5.7 m square reaching 4 m off the vein, over the drift to the other wall, so a patch on the
    # opposite wall overlaps it although the two are 3.5 m apart.
    along = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    left = np.array([-1.0, 1.0, 0.0]) / np.sqrt(2)
    up = np.array([0.0, 0.0, 1.0])
    vein = _vein(1.75 * left + [0.0, 0.0, 1.0], along, 8.0, up, width=0.2, n=2000, seed=4)
    rng = np.random.default_rng(5)
    uv = rng.uniform(-0.3, 0.3, (500, 2))
    centre = -1.75 * left + 4.0 * along + [0.0, 0.0, 1.0]
    patch_pts = (centre + uv[:, :1] * along + uv[:, 1:] * up + rng.normal(0, 0.005, (500, 1)) * left).astype(np.float32)
    patch = Observation(1, 2, patch_pts, np.full(500, 0.7, np.float32), np.zeros(3))
    assert iomv(vein.points.min(0), vein.points.max(0), patch_pts.min(0), patch_pts.max(0), 0.05) > 0.1
    assert np.linalg.norm(vein.points[:, None] - patch_pts[None], axis=2).min() > 3.0
    paper = DepositMap(TrackConfig(association_max_gap_m=0.0))
    paper.integrate([vein, patch])
    assert len(paper) == 1
    m = DepositMap(TrackConfig())
    m.integrate([vein, patch])
    assert len(m) == 2
    # the same, with the map turned back to the world axes: no overlap, two boxes either way
    R = Rotation.from_euler("z", -45, degrees=True).as_matrix().astype(np.float32)
    turned = [Observation(o.label, o.instance, o.points @ R.T, o.confidence, o.sensor_position) for o in (vein, patch)]
    aligned = DepositMap(TrackConfig(association_max_gap_m=0.0))
    aligned.integrate(turned)
    assert len(aligned) == 2


def test_grown_box_absorbs_a_neighbour_only_when_their_points_are_close():
    # Box 1 and box 2 do not pass the gate; an observation bridging them merges all three only
    # where it comes close to both (transitive merge keeps the proximity condition).
    m = DepositMap(CFG)
    m.integrate([_patch(0, 1), _patch(1.5, 2.5)])
    m.integrate([_patch(0.5, 2.0, seed=4)])
    assert list(m.boxes) == [1]


def test_points_within_equals_brute_force():
    from explorer.track.mapper import points_within

    rng = np.random.default_rng(0)
    for k in range(30):
        a = rng.uniform(0, 2, (rng.integers(1, 50), 3))
        b = rng.uniform(0, 2, (rng.integers(1, 50), 3)) + rng.uniform(-1, 1, 3)
        gap = float(rng.uniform(0.01, 0.5))
        brute = bool((np.linalg.norm(a[:, None] - b[None], axis=2) <= gap).any())
        assert points_within(a, b, gap) == brute, k
    assert not points_within(np.zeros((0, 3)), np.zeros((3, 3)), 1.0)
