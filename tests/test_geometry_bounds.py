"""Geometry cost bounded whatever the segmenter says: an over-labelled frame (most points one
instance) gives DBSCAN a number of input points bounded by the instance's surface in voxels,
instances beyond the per-frame cap are counted, RANSAC scores at most `ransac_max_points`
points, and on instances and deposits of the oracle's size nothing changes."""

import numpy as np
import pytest

import explorer.model.plane as plane_module
from explorer.config import ModelConfig, OracleConfig, SeeConfig, TrackConfig
from explorer.locate import AUGMENTED_CLOUD_DTYPE
from explorer.model import fit_plane, fit_polygons
from explorer.see.labels import label_map
from explorer.see.oracle import OracleSegmenter
from explorer.track import (
    DepositMap,
    dbscan_labels,
    largest_cluster_mask,
    largest_cluster_mask_voxels,
    merge_voxels,
    observations_from_cloud,
    observations_with_stats,
    voxel_keys,
    voxel_merge,
    weighted_dbscan_labels,
)


def _cloud(xyz: np.ndarray, label: np.ndarray, instance: np.ndarray, conf: float | np.ndarray = 0.6) -> np.ndarray:
    cloud = np.zeros(len(xyz), AUGMENTED_CLOUD_DTYPE)
    cloud["x"], cloud["y"], cloud["z"] = np.asarray(xyz, np.float32).T
    cloud["L"], cloud["S"], cloud["c"] = label, instance, conf
    return cloud


def _wall(n: int, rng: np.random.Generator, length: float = 10.0, height: float = 4.0) -> np.ndarray:
    """n points on the wall y = 2 (x in [0, length], z in [0, height]), 1 cm range noise."""
    return np.c_[rng.uniform(0, length, n), 2.0 + rng.normal(0, 0.01, n), rng.uniform(0, height, n)]


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Two label vectors define the same clusters (and the same noise), whatever their numbering."""
    if not np.array_equal(a < 0, b < 0):
        return False
    pairs = set(zip(a[a >= 0].tolist(), b[b >= 0].tolist(), strict=True))
    return len(pairs) == len({p for p, _ in pairs}) == len({q for _, q in pairs})


def test_weighted_dbscan_with_unit_weights_is_dbscan():
    # scikit-learn's documentation example (eps 3, min_samples 2) and random blobs with noise.
    X = np.array([[1, 2, 0], [2, 2, 0], [2, 3, 0], [8, 7, 0], [8, 8, 0], [25, 80, 0]], float)
    assert weighted_dbscan_labels(X, np.ones(6), 3, 2).tolist() == [0, 0, 0, 1, 1, -1]
    for seed in range(3):
        r = np.random.default_rng(seed)
        Y = np.r_[r.normal(0, 0.3, (300, 3)), r.normal(3, 0.3, (200, 3)), r.uniform(-5, 5, (60, 3))]
        a, b = dbscan_labels(Y, 0.25, 10), weighted_dbscan_labels(Y, np.ones(len(Y)), 0.25, 10)
        # Border points reachable from two clusters may go either way; core points may not.
        core = np.array([np.count_nonzero(np.linalg.norm(Y - y, axis=1) <= 0.25) >= 10 for y in Y])
        assert _same_partition(a[core], b[core]) and np.array_equal(a < 0, b < 0)
    # Weights count as points: one heavy point is core alone, a light one is noise.
    Z = np.array([[0.0, 0, 0], [0.1, 0, 0], [5.0, 0, 0]])
    assert weighted_dbscan_labels(Z, np.array([9.0, 1.0, 3.0]), 0.15, 10).tolist() == [0, 0, -1]


def test_over_labelled_frame_gives_dbscan_a_bounded_number_of_points():
    rng = np.random.default_rng(1)
    n_wall = 60_000
    wall = _wall(n_wall, rng)  # one instance spanning a whole 10 m x 4 m drift wall
    bleed = rng.normal([5.0, 9.0, 1.0], 0.02, (40, 3))  # label bleeding onto the far wall
    xyz = np.r_[wall, bleed]
    cloud = _cloud(xyz, np.ones(len(xyz), np.int32), np.ones(len(xyz), np.int32))
    cfg = TrackConfig()
    obs, stats = observations_with_stats(cloud, np.eye(4), cfg)
    # Voxels of cluster_voxel_m on the wall: 100 x 40 of them, +1 row each way for the noise.
    bound = (10.0 / cfg.cluster_voxel_m + 1) * (4.0 / cfg.cluster_voxel_m + 1) * 2
    assert stats.instances == stats.instances_downsampled == 1
    assert stats.points_downsampled == len(xyz)
    assert stats.dbscan_points <= bound < len(xyz) / 7
    # The bleed is rejected and every raw wall point goes on, with its own position.
    assert len(obs) == 1 and obs[0].points.shape == (n_wall, 3)
    np.testing.assert_allclose(np.sort(obs[0].points[:, 0]), np.sort(wall[:, 0]).astype(np.float32))
    # The old code path (raw DBSCAN) keeps the very same points.
    exact = largest_cluster_mask(xyz, cfg.dbscan_eps_m, cfg.dbscan_min_points)
    voxel, n_centroids = largest_cluster_mask_voxels(xyz, cfg.dbscan_eps_m, cfg.dbscan_min_points, cfg.cluster_voxel_m)
    assert np.array_equal(exact, voxel) and n_centroids == stats.dbscan_points


def test_instances_beyond_the_cap_are_counted_not_lost_silently():
    rng = np.random.default_rng(2)
    sizes = [20 + 3 * k for k in range(10)]  # instance k has 20 + 3k points
    xyz = np.concatenate([rng.normal([2.0 * k, 3.0, 1.0], 0.03, (s, 3)) for k, s in enumerate(sizes)])
    inst = np.concatenate([np.full(s, k + 1) for k, s in enumerate(sizes)])
    cloud = _cloud(xyz, np.ones(len(xyz), np.int32), inst)
    cfg = TrackConfig(max_instances_per_frame=6)
    obs, stats = observations_with_stats(cloud, np.eye(4), cfg)
    assert [o.instance for o in obs] == [5, 6, 7, 8, 9, 10]  # the six largest, in instance order
    assert (stats.instances, stats.instances_capped, stats.points_capped) == (10, 4, sum(sizes[:4]))
    assert stats.dbscan_points == sum(sizes[4:])
    # No cap: all ten.
    assert len(observations_from_cloud(cloud, np.eye(4), TrackConfig(max_instances_per_frame=0))) == 10
    # The map counts what its frames capped, and keeps the counts in its checkpoint.
    m = DepositMap(cfg)
    result = m.add_cloud(cloud, np.eye(4))
    assert result.clustering == stats and m.cluster_stats == stats
    m.add_cloud(cloud, np.eye(4))
    assert m.cluster_stats.instances_capped == 8


def test_cluster_stats_survive_a_checkpoint():
    rng = np.random.default_rng(3)
    xyz = _wall(6000, rng, 3.0, 2.0)
    m = DepositMap(TrackConfig())
    m.add_cloud(_cloud(xyz, np.ones(len(xyz), np.int32), np.ones(len(xyz), np.int32)), np.eye(4))
    assert DepositMap.from_bytes(m.to_bytes()).cluster_stats == m.cluster_stats
    assert m.cluster_stats.points_downsampled == 6000


def test_oracle_sized_instances_keep_the_exact_path():
    # A 1 m x 0.8 m wall patch of 2,500 points (below cluster_downsample_above_points) and its
    # label bleed: the same observation whether the bounds are on or off.
    rng = np.random.default_rng(4)
    patch = np.c_[rng.uniform(0, 1.0, 2500), 2.0 + rng.normal(0, 0.01, 2500), rng.uniform(1.0, 1.8, 2500)]
    xyz = np.r_[patch, rng.normal([0.5, 6.0, 1.4], 0.02, (12, 3))]
    conf = rng.uniform(0.4, 0.8, len(xyz)).astype(np.float32)
    cloud = _cloud(xyz, np.full(len(xyz), 2, np.int32), np.full(len(xyz), 3, np.int32), conf)
    T = np.eye(4)
    T[:3, 3] = [4.0, 0.0, 0.5]
    on, stats = observations_with_stats(cloud, T, TrackConfig())
    off = observations_from_cloud(cloud, T, TrackConfig(cluster_voxel_m=0, max_instances_per_frame=0))
    assert stats.instances_downsampled == 0 and stats.dbscan_points == len(xyz)
    assert len(on) == len(off) == 1 and on[0].points.shape == (2500, 3)
    np.testing.assert_array_equal(on[0].points, off[0].points)
    np.testing.assert_array_equal(on[0].confidence, off[0].confidence)
    np.testing.assert_allclose(on[0].points, patch + T[:3, 3], atol=1e-5)


@pytest.mark.parametrize("backend", ["numpy", "open3d"])
def test_ransac_scores_at_most_max_points_and_refits_on_all(backend, monkeypatch):
    rng = np.random.default_rng(5)
    n_plane, n_out = 60_000, 20_000
    normal = np.array([0.2, -0.9, 0.3])
    normal /= np.linalg.norm(normal)
    e1 = np.cross(normal, [0, 0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    uv = rng.uniform(-5, 5, (n_plane, 2))
    on_plane = uv[:, :1] * e1 + uv[:, 1:] * e2 + rng.normal(0, 0.005, (n_plane, 1)) * normal + [1.0, 2.0, 0.5]
    pts = np.r_[on_plane, rng.uniform(-5, 5, (n_out, 3)) + [1.0, 2.0, 0.5]]
    seen = []
    name = "_ransac_numpy" if backend == "numpy" else "_ransac_open3d"
    original = getattr(plane_module, name)
    monkeypatch.setattr(plane_module, name, lambda p, *a: seen.append(p.shape[0]) or original(p, *a))
    bounded = fit_plane(pts, 0.03, 300, backend, seed=1, max_points=5000)
    full = fit_plane(pts, 0.03, 300, backend, seed=1)
    assert seen == [5000, len(pts)]
    assert abs(bounded.normal @ normal) > 1 - 1e-5 and abs(full.normal @ normal) > 1 - 1e-5
    # The refit on all points: the final inliers are every point within delta of the plane.
    truth = np.flatnonzero(np.abs((pts - [1.0, 2.0, 0.5]) @ normal) <= 0.03)
    assert abs(bounded.inliers.size - truth.size) <= 0.001 * truth.size
    assert abs(bounded.inliers.size - full.inliers.size) <= 0.001 * truth.size


def test_model_of_a_huge_deposit_scores_bounded_samples_in_every_split(monkeypatch):
    # Two faces of a drift corner, 40k points each: the split's every RANSAC scores <= max_points.
    rng = np.random.default_rng(6)
    a = np.c_[rng.uniform(0, 4, 40_000), np.zeros(40_000), rng.uniform(0, 3, 40_000)]
    b = np.c_[np.zeros(40_000), rng.uniform(0, 4, 40_000), rng.uniform(0, 3, 40_000)]
    pts = np.r_[a, b] + rng.normal(0, 0.005, (80_000, 3))
    seen = []
    original = plane_module._ransac_numpy
    monkeypatch.setattr(plane_module, "_ransac_numpy", lambda p, *a: seen.append(p.shape[0]) or original(p, *a))
    cfg = ModelConfig(ransac_backend="numpy", ransac_max_points=8000, ransac_iterations=200)
    polys = fit_polygons(pts, np.array([2.0, 2.0, 1.5]), cfg)
    assert len(seen) >= 2 and max(seen) == 8000
    assert len(polys) == 2 and sorted(p.n_points for p in polys) == pytest.approx([40_000, 40_000], rel=0.01)
    normals = sorted(tuple(np.round(np.abs(p.normal), 3)) for p in polys)
    assert normals == [(0.0, 1.0, 0.0), (1.0, 0.0, 0.0)]


def test_over_labelling_oracle_labels_most_of_the_image():
    h, w = 240, 320
    image = np.full((h, w, 3), 90, np.uint8)
    labels = np.zeros((h, w), np.int32)
    labels[100:140, 100:180] = 1
    see = SeeConfig()
    plain = OracleSegmenter({1: "iron"}, see).segment(image, see.prompts, labels=labels, frame_index=0)
    over_see = SeeConfig(oracle=OracleConfig(over_label_fraction=0.6))
    over = OracleSegmenter({1: "iron"}, over_see).segment(image, see.prompts, labels=labels, frame_index=0)
    assert (label_map(plain, see.tau) > 0).mean() < 0.05
    assert (label_map(over, see.tau) > 0).mean() > 0.6


def test_merging_voxel_sets_in_turn_equals_rebinning_their_union():
    # The incremental merge (binary search + insertion) gives bit for bit what voxel_merge of
    # the concatenation gives: a box that grows by merges is the box re-binned.
    rng = np.random.default_rng(7)
    voxel = 0.02
    base = voxel_merge(
        rng.uniform(-1, 1, (20_000, 3)).astype(np.float32), np.ones(20_000), rng.uniform(0, 1, 20_000), voxel
    )
    for k in range(3):
        n = 3000 * (k + 1)
        add = voxel_merge(
            rng.uniform(-1.2, 0.2, (n, 3)).astype(np.float32) * [1, 1, 0.1], np.ones(n), rng.uniform(0, 1, n), voxel
        )
        keys, pts, w, c = merge_voxels(voxel_keys(base[0], voxel), *base, *add, voxel)
        union = voxel_merge(np.r_[base[0], add[0]], np.r_[base[1], add[1]], np.r_[base[2], add[2]], voxel)
        for got, want in zip((pts, w, c), union, strict=True):
            np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(keys, voxel_keys(pts, voxel))
        assert np.all(np.diff(keys) > 0)
        base = (pts, w, c)
