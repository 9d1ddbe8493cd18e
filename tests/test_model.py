"""Model: PCL's published plane test, plane recovery under noise, normal orientation, the
minimum-area rectangle covering every point, corner order, splitting of non-planar deposits."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from explorer.config import ModelConfig
from explorer.model import (
    PlaneFitError,
    fit_plane,
    fit_polygons,
    min_area_rectangle,
    model_boxes,
    orient_normal,
    plane_basis,
)

REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"


def _read_ascii_pcd_xyz(path: Path) -> np.ndarray:
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("DATA")) + 1
    return np.array([[float(v) for v in line.split()[:3]] for line in lines[start:] if line.strip()])


@pytest.mark.needs_shared
@pytest.mark.skipif(not (REAL / "pcl").is_dir(), reason="../shared/data/real is absent")
@pytest.mark.parametrize("backend", ["open3d", "numpy"])
def test_pcl_sac_plane_test_published_answer(backend):
    pts = _read_ascii_pcd_xyz(REAL / "pcl" / "sac_plane_test.pcd")
    assert pts.shape == (3283, 3)
    plane = fit_plane(pts, delta=0.03, iterations=1000, backend=backend, seed=0)
    assert plane.inliers.size > 2000
    # PCL's test/sample_consensus/test_sample_consensus_plane_models.cpp: coefficients / d.
    np.testing.assert_allclose(plane.normal / plane.d, [-0.8964, -0.5868, -1.208], atol=0.1)


def _noisy_plane(normal, n=600, noise=0.005, outliers=60, seed=0, offset=2.0):
    rng = np.random.default_rng(seed)
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    e1, e2 = plane_basis(normal)
    uv = rng.uniform(-1, 1, (n, 2))
    pts = offset * normal + uv[:, :1] * e1 + uv[:, 1:] * e2 + rng.normal(0, noise, (n, 1)) * normal
    junk = offset * normal + rng.uniform(-1, 1, (outliers, 3))
    return np.r_[pts, junk], normal


@settings(max_examples=25, deadline=None)
@given(
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda v: np.linalg.norm(v) > 0.2),
    st.integers(0, 10_000),
)
def test_plane_fit_recovers_the_normal_of_a_noisy_plane(normal, seed):
    pts, n_true = _noisy_plane(normal, seed=seed)
    plane = fit_plane(pts, delta=0.02, iterations=200, backend="numpy", seed=seed)
    angle = np.degrees(np.arccos(min(1.0, abs(plane.normal @ n_true))))
    assert angle < 1.0
    assert plane.inliers.size >= 590  # nearly every plane point, few of the 60 outliers


def test_numpy_backend_is_bit_reproducible_and_bad_input_raises():
    pts, _ = _noisy_plane([0.3, 1, 0.2], seed=5)
    a = fit_plane(pts, 0.02, 300, "numpy", seed=3)
    b = fit_plane(pts, 0.02, 300, "numpy", seed=3)
    assert np.array_equal(a.normal, b.normal) and np.array_equal(a.inliers, b.inliers)
    with pytest.raises(PlaneFitError, match="at least 3 points"):
        fit_plane(pts[:2], 0.02)
    with pytest.raises(PlaneFitError, match="unknown RANSAC backend"):
        fit_plane(pts, 0.02, backend="pcl")
    with pytest.raises(PlaneFitError, match="collinear"):
        fit_plane(np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)], 0.02, backend="numpy")


def test_orient_normal_points_to_the_viewpoint():
    n, d = orient_normal(np.array([0, 0, 1.0]), -1.0, viewpoint=np.array([0, 0, -5.0]))
    np.testing.assert_allclose(n, [0, 0, -1])
    assert d == 1.0
    n, d = orient_normal(np.array([0, 0, 1.0]), -1.0, viewpoint=np.array([0, 0, 5.0]))
    np.testing.assert_allclose(n, [0, 0, 1])


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 300), st.integers(0, 10_000), st.floats(0.01, 100.0), st.floats(0.0, 3.2))
def test_min_area_rectangle_covers_every_point_and_is_minimal(n, seed, scale, angle):
    rng = np.random.default_rng(seed)
    xy = rng.normal(size=(n, 2)) * [scale, scale * 0.3]
    c, s = np.cos(angle), np.sin(angle)
    xy = xy @ np.array([[c, -s], [s, c]]).T + rng.uniform(-1000, 1000, 2)
    corners, length, width = min_area_rectangle(xy)
    assert length >= width >= 0
    u = (corners[1] - corners[0]) / max(np.linalg.norm(corners[1] - corners[0]), 1e-300)
    v = np.array([-u[1], u[0]])
    a, b = (xy - corners[0]) @ u, (xy - corners[0]) @ v
    tol = 1e-9 * (1000 + scale)
    assert (a >= -tol).all() and (a <= length + tol).all()
    assert (b >= -tol).all() and (b <= width + tol).all()  # counter-clockwise: inside is +v
    # No rotation of a bounding box does better (brute force over 0.5 degree steps).
    th = np.radians(np.arange(0, 90, 0.5))
    best = min(np.ptp(xy @ [np.cos(t), np.sin(t)]) * np.ptp(xy @ [-np.sin(t), np.cos(t)]) for t in th)
    assert length * width <= best * (1 + 1e-6) + 1e-12


def test_min_area_rectangle_of_a_rotated_rectangle():
    rng = np.random.default_rng(0)
    uv = np.r_[rng.uniform([0, 0], [2, 1], (400, 2)), [[0, 0], [2, 0], [2, 1], [0, 1]]]
    t = np.radians(30)
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    xy = uv @ R.T + [5, -3]
    corners, length, width = min_area_rectangle(xy)
    assert length == pytest.approx(2, abs=1e-6) and width == pytest.approx(1, abs=1e-6)
    expected = np.array([[0, 0], [2, 0], [2, 1], [0, 1]]) @ R.T + [5, -3]
    # Same corner set (the start corner is the rectangle's own (min u, min v)).
    d = np.linalg.norm(corners[:, None] - expected[None], axis=2)
    assert d.min(axis=1).max() < 1e-6


def test_polygon_of_a_wall_patch():
    pts, n_true = _noisy_plane([1.0, 0.2, 0.0], n=2000, outliers=0, seed=1, offset=3.0)
    viewpoint = np.zeros(3)  # the sensor is at the origin, the wall at +3 m along n_true
    cfg = ModelConfig(ransac_backend="numpy")
    polys = fit_polygons(pts, viewpoint, cfg, confidence=np.full(len(pts), 0.6))
    assert len(polys) == 1
    p = polys[0]
    assert np.degrees(np.arccos(p.normal @ -n_true)) < 1.0  # towards the sensor
    assert p.area == pytest.approx(4.0, rel=0.03)
    assert p.inlier_ratio > 0.99 and p.n_points == pytest.approx(2000, abs=20)
    assert p.mean_confidence == pytest.approx(0.6)
    np.testing.assert_allclose(p.centroid, 3.0 * n_true, atol=0.05)
    # Corners on the plane, counter-clockwise seen from the normal side, long side first.
    assert np.abs((p.corners - p.centroid) @ p.normal).max() < 1e-9
    turn = np.cross(p.corners[1] - p.corners[0], p.corners[2] - p.corners[1])
    assert turn @ p.normal > 0
    assert np.linalg.norm(p.corners[1] - p.corners[0]) == pytest.approx(p.length)
    assert np.allclose(np.cross(p.e1, p.e2), p.normal)
    assert fit_polygons(pts[:10], viewpoint, cfg) == []


def test_non_planar_deposit_is_split_into_one_polygon_per_face():
    rng = np.random.default_rng(2)
    # A deposit wrapping a drift corner: 2 m x 2 m on the wall x = 0 and 2 m x 2 m on y = 0.
    a = np.c_[np.zeros(1500), rng.uniform(0, 2, 1500), rng.uniform(0, 2, 1500)]
    b = np.c_[rng.uniform(0, 2, 1500), np.zeros(1500), rng.uniform(0, 2, 1500)]
    pts = np.r_[a, b] + rng.normal(0, 0.004, (3000, 3))
    viewpoint = np.array([3.0, 3.0, 1.0])
    cfg = ModelConfig(ransac_backend="numpy", split_inlier_ratio=0.6, split_min_area_m2=1.0)
    polys = fit_polygons(pts, viewpoint, cfg)
    assert len(polys) == 2
    normals = sorted(np.round(p.normal, 2).tolist() for p in polys)
    np.testing.assert_allclose(normals, [[0, 1, 0], [1, 0, 0]], atol=0.02)
    assert all(p.area == pytest.approx(4.0, rel=0.05) for p in polys)
    assert [p.plane_index for p in polys] == [0, 1]
    # Without the split rule the same deposit is one (poor) polygon.
    single = fit_polygons(pts, viewpoint, cfg.model_copy(update={"max_planes": 1}))
    assert len(single) == 1 and single[0].inlier_ratio < 0.6


@settings(max_examples=25, deadline=None)
@given(
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda v: np.linalg.norm(v) > 0.2),
    st.floats(0.2, 4.0),
    st.floats(0.2, 4.0),
    st.integers(0, 10_000),
)
def test_polygon_covers_every_inlier_in_3d(normal, sx, sy, seed):
    rng = np.random.default_rng(seed)
    n = np.asarray(normal) / np.linalg.norm(normal)
    e1, e2 = plane_basis(n)
    uv = rng.uniform(-1, 1, (300, 2)) * [sx, sy]
    pts = 5 * n + uv[:, :1] * e1 + uv[:, 1:] * e2 + rng.normal(0, 0.004, (300, 1)) * n
    polys = fit_polygons(pts, np.zeros(3), ModelConfig(ransac_backend="numpy", ransac_iterations=100), seed=seed)
    assert len(polys) == 1
    p = polys[0]
    assert np.degrees(np.arccos(np.clip(p.normal @ -n, -1, 1))) < 2.0
    c = p.corners
    u = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
    v = (c[3] - c[0]) / np.linalg.norm(c[3] - c[0])
    assert abs(u @ v) < 1e-9 and abs(u @ p.normal) < 1e-9
    rel = pts - c[0]
    tol = 1e-9
    assert ((rel @ u >= -tol) & (rel @ u <= p.length + tol) & (rel @ v >= -tol) & (rel @ v <= p.width + tol)).all()
    assert p.area <= 4 * sx * sy * (1 + 1e-9)


def _cylinder_wall(radius, z_max, step, rng, noise=0.005):
    """Points of the inside of a vertical cylinder x^2 + y^2 = radius^2 (a curved drift wall)."""
    phi = np.arange(-np.pi / 2, np.pi / 2, step / radius)
    z = np.arange(0.0, z_max, step)
    P, Z = np.meshgrid(phi, z)
    r = radius + rng.normal(0, noise, P.shape)
    return np.c_[(r * np.cos(P)).ravel(), (r * np.sin(P)).ravel(), Z.ravel()]


def test_thin_vein_on_a_curved_wall_takes_the_wall_normal():
    # A horizontal vein 10 cm wide along a cylindrical wall (radius 2 m) over +-40 degrees of
    # arc: its points lie near the horizontal plane z = 1.2, so RANSAC on the strip alone
    # finds that plane (normal vertical, 90 degrees off). The wall under the vein is symmetric
    # about the x axis: its mean normal, towards the sensor at the axis, is exactly -x. The
    # vein's widened footprint (sagitta 0.47 m) is too curved for one plane, so this takes the
    # mean-of-local-planes branch of surface_normal; the flat-wall tests below take the other.
    rng = np.random.default_rng(4)
    radius, half = 2.0, np.radians(40)
    # Sampled evenly over its area, as Track's voxel centroids are.
    phi, z = (g.ravel() for g in np.meshgrid(np.linspace(-half, half, 140), np.linspace(1.15, 1.25, 6)))
    vein = np.c_[radius * np.cos(phi), radius * np.sin(phi), z] + rng.normal(0, 0.004, (phi.size, 3))
    wall = _cylinder_wall(radius, 2.5, 0.05, rng)
    viewpoint = np.array([0.0, 0.0, 1.0])
    cfg = ModelConfig(ransac_backend="numpy")
    alone = fit_polygons(vein, viewpoint, cfg)
    assert np.degrees(np.arccos(abs(alone[0].normal @ [-1.0, 0, 0]))) > 45
    (p,) = fit_polygons(vein, viewpoint, cfg, surface=wall)
    assert np.degrees(np.arccos(p.normal @ [-1.0, 0, 0])) < 1.0
    # The rectangle spans the chord 2 R sin(40 deg) = 2.571 m and is the vein's 10 cm tall
    # once the arc's sagitta, R (1 - cos 40 deg) = 0.468 m, is projected out along x.
    assert p.length == pytest.approx(2 * radius * np.sin(half), abs=0.03)
    assert p.width == pytest.approx(0.1, abs=0.02)
    # Only the arc's far ends bend more than strip_inlier_m (0.3 m) off the plane.
    assert p.inlier_ratio > 0.97 and p.plane_index == 0


def test_surface_normal_is_translation_invariant_and_needs_neighbours():
    from explorer.model.surface import elongation, surface_normal

    rng = np.random.default_rng(5)
    wall = _cylinder_wall(2.0, 2.5, 0.05, rng)
    query = wall[np.abs(wall[:, 2] - 1.2) < 0.05]
    n0 = surface_normal(query, wall, 0.3, np.zeros(3))
    shift = np.array([95.0, -80.0, 12.0])  # mine coordinates reach ~100 m
    n1 = surface_normal(query + shift, wall + shift, 0.3, shift)
    np.testing.assert_allclose(n0, n1, atol=1e-9)
    assert surface_normal(query, wall[:5], 0.3, np.zeros(3)) is None
    assert surface_normal(query, wall + [50.0, 0, 0], 0.3, np.zeros(3)) is None  # nothing within radius
    ratio, axis = elongation(np.c_[rng.uniform(0, 4, 4000), rng.uniform(0, 0.2, 4000), np.zeros(4000)])
    assert ratio == pytest.approx(0.05, rel=0.05) and abs(axis[0]) > 0.999


def test_large_patch_on_a_curved_wall_is_one_polygon_with_the_wall_normal():
    # A 1.6 m x 1.4 m patch on a cylindrical wall of radius 2 m (+-23 degrees of arc, sagitta
    # 0.16 m): no plane explains 60 % of it at 3 cm and it is over 1 m^2, so the inlier rule
    # alone cuts it into bands and layers (GM-KUM seed 1: four polygons each for two patches,
    # the later ones with a few per cent of the points spread over the whole patch). Its
    # flatness is ~0.1, far below a fold's (0.7 for the corner above), so it is one polygon,
    # oriented by the wall: by symmetry exactly -x, towards the sensor on the axis.
    from explorer.model.surface import flatness

    rng = np.random.default_rng(6)
    radius, half = 2.0, 0.8 / 2.0
    phi, z = (g.ravel() for g in np.meshgrid(np.linspace(-half, half, 80), np.linspace(0.5, 1.9, 70)))
    patch = np.c_[radius * np.cos(phi), radius * np.sin(phi), z] + rng.normal(0, 0.004, (phi.size, 3))
    wall = _cylinder_wall(radius, 2.5, 0.05, rng)
    viewpoint = np.array([0.0, 0.0, 1.2])
    cfg = ModelConfig(ransac_backend="numpy")
    assert flatness(patch) < 0.15
    old = fit_polygons(patch, viewpoint, cfg.model_copy(update={"split_min_flatness": 0.0}), surface=wall)
    assert len(old) >= 2 and old[0].inlier_ratio < cfg.split_inlier_ratio
    (p,) = fit_polygons(patch, viewpoint, cfg, surface=wall)
    assert np.degrees(np.arccos(p.normal @ [-1.0, 0, 0])) < 1.0
    assert p.inlier_ratio == 1.0 and p.plane_index == 0
    assert p.length == pytest.approx(2 * radius * np.sin(half), abs=0.03) and p.width == pytest.approx(1.4, abs=0.03)
    # Without the map it is still one polygon (the first RANSAC plane), not four.
    assert len(fit_polygons(patch, viewpoint, cfg)) == 1


@settings(max_examples=25, deadline=None)
@given(
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-0.4, 0.4)).filter(lambda v: np.linalg.norm(v[:2]) > 0.3),
    st.floats(0.0, np.pi),
    st.floats(1.0, 5.0),
    st.floats(0.03, 0.3),
    st.integers(0, 10_000),
)
def test_strip_on_a_flat_wall_has_the_wall_normal(normal, angle, length, width, seed):
    rng = np.random.default_rng(seed)
    n = np.asarray(normal) / np.linalg.norm(normal)
    e1, e2 = plane_basis(n)
    axis = np.cos(angle) * e1 + np.sin(angle) * e2
    across = np.cross(n, axis)
    centre = 3.0 * n
    s = rng.uniform(-0.5, 0.5, (800, 2)) * [length, width]
    strip = centre + s[:, :1] * axis + s[:, 1:] * across + rng.normal(0, 0.005, (800, 1)) * n
    g = np.arange(-1.0, 1.0, 0.05)
    a, b = np.meshgrid(g * (length / 2 + 0.5), g)
    wall = centre + a.reshape(-1, 1) * axis + b.reshape(-1, 1) * across + rng.normal(0, 0.005, (a.size, 1)) * n
    (p,) = fit_polygons(
        strip, np.zeros(3), ModelConfig(ransac_backend="numpy", ransac_iterations=100), seed=seed, surface=wall
    )
    assert np.degrees(np.arccos(np.clip(p.normal @ -n, -1, 1))) < 1.0  # towards the sensor at the origin
    assert p.length == pytest.approx(length, rel=0.05) and p.width <= width * 1.05 + 0.02


def _box(box_id, points, label=2, viewpoint=(0.0, -3.0, 1.0), n_obs=10):
    from types import SimpleNamespace

    p = np.asarray(points, dtype=np.float32)
    return SimpleNamespace(
        box_id=box_id,
        label=label,
        points=p,
        weights=np.ones(len(p), np.float32),
        confidence=np.full(len(p), 0.6, np.float32),
        viewpoint=np.asarray(viewpoint, float),
        n_observations=n_obs,
        aabb_min=p.min(0).astype(float),
        aabb_max=p.max(0).astype(float),
    )


def _strip(x0, x1, z=1.0, width=0.1, rng=None, y=0.0, step=0.02):
    """Voxel-like points of a horizontal vein on the wall y = 0 from x0 to x1."""
    nx, nz = round((x1 - x0) / step), round(width / step)  # counts, not arange: no float end-point ambiguity
    x, zz = (g.ravel() for g in np.meshgrid(x0 + step * np.arange(nx), z - width / 2 + step * np.arange(nz)))
    return np.c_[x, np.full(x.size, y), zz]


def test_collinear_fragments_of_one_vein_make_one_polygon():
    from explorer.model.fragments import collinear_groups

    cfg = ModelConfig(ransac_backend="numpy")
    wall = np.stack([g.ravel() for g in np.meshgrid(np.arange(-1, 6, 0.05), [0.0], np.arange(0, 2.5, 0.05))], axis=1)
    a = _box(1, _strip(0.0, 2.0))  # a vein seen in two pieces with a 0.4 m gap ...
    b = _box(4, _strip(2.4, 3.5, z=1.05))  # ... its far piece 5 cm higher (the vein bends)
    c = _box(2, _strip(0.0, 2.0, z=1.6))  # a parallel vein 0.6 m above: not the same one
    d = _box(3, _strip(2.4, 3.5), label=1)  # another class on the same line
    e = _box(5, _strip(4.15, 4.25, z=1.0, width=0.1))  # a 10 cm blob 0.65 m past b's end, on its line
    groups = collinear_groups([a, c, d, b, e], cfg)
    assert [[x.box_id for x in g] for g in groups] == [[1, 4, 5], [2], [3]]
    polys = model_boxes([a, c, d, b, e], cfg, surface_of=lambda box: wall)
    assert [p.deposit_id for p in polys] == [1, 2, 3]
    assert [p.member_box_ids for p in polys] == [(1, 4, 5), (2,), (3,)]
    merged = polys[0]
    # x from 0 (a) to 4.23 (e's last voxel), z from 0.95 (a's lowest row) to 1.08 (b's highest).
    assert merged.length == pytest.approx(4.23, abs=0.005) and merged.width == pytest.approx(0.13, abs=0.005)
    assert merged.n_points == sum(x.points.shape[0] for x in (a, b, e))
    assert np.degrees(np.arccos(merged.normal @ [0, -1.0, 0])) < 1.0
    # A wider gap, a lateral offset or a crossing strip keeps them apart.
    far = _box(4, _strip(2.9, 3.5))
    assert len(collinear_groups([a, far], cfg)) == 2
    assert len(collinear_groups([a, far], cfg.model_copy(update={"merge_max_gap_m": 1.0}))) == 1
    across = _box(4, np.c_[np.full(400, 2.2), np.zeros(400), np.linspace(0.0, 2.0, 400)])
    assert len(collinear_groups([a, across], cfg)) == 2
    assert len(collinear_groups([a, b], cfg.model_copy(update={"merge_max_gap_m": -1.0}))) == 2


def test_pieces_of_a_wide_vein_join_when_together_they_are_a_strip():
    from explorer.model.fragments import collinear_groups

    cfg = ModelConfig(ransac_backend="numpy")
    wall = np.stack([g.ravel() for g in np.meshgrid(np.arange(-1, 6, 0.05), [0.0], np.arange(0, 2.5, 0.05))], axis=1)
    # A vein 4.3 m long and 0.3 m wide seen as four pieces 0.85 m long, 0.3 m apart (GM-KUM seed
    # 1: one vein, four boxes). Each piece is 0.3 / 0.85 (~0.35) elongated, not a strip, so the
    # strip-and-fragment rule alone leaves four deposits; together they are a 0.07 strip.
    pieces = [
        _box(k + 1, _strip(x, x + 0.85, width=0.3, z=1.0 + 0.02 * k)) for k, x in enumerate((0.0, 1.15, 2.3, 3.45))
    ]
    assert len(collinear_groups(pieces, cfg.model_copy(update={"merge_max_piece_elongation": 0.0}))) == 4
    groups = collinear_groups(pieces, cfg)
    assert [[b.box_id for b in g] for g in groups] == [[1, 2, 3, 4]]
    (p,) = model_boxes(pieces, cfg, surface_of=lambda box: wall)
    assert p.member_box_ids == (1, 2, 3, 4) and p.length == pytest.approx(4.28, abs=0.01)
    assert np.degrees(np.arccos(p.normal @ [0, -1.0, 0])) < 1.0
    # Not joined: two round patches on one line (no axis of their own), two pieces side by side
    # (their union is no strip), a piece across the line, a piece beyond the gap, another class.
    round_a, round_b = _box(1, _strip(0.0, 0.5, width=0.5)), _box(2, _strip(0.8, 1.3, width=0.5))
    assert len(collinear_groups([round_a, round_b], cfg)) == 2
    side = _box(2, _strip(0.0, 0.85, width=0.3, z=1.5))
    assert len(collinear_groups([pieces[0], side], cfg)) == 2
    across = _box(2, np.c_[np.full(200, 1.0), np.zeros(200), np.linspace(0.6, 1.4, 200)] + [[0.0, 0.0, 0.0]])
    assert len(collinear_groups([pieces[0], _box(3, np.r_[across.points, across.points + [0.1, 0, 0]])], cfg)) == 2
    far = _box(2, _strip(1.75, 2.6, width=0.3))
    assert len(collinear_groups([pieces[0], far], cfg)) == 2
    other = _box(2, pieces[1].points, label=1)
    assert len(collinear_groups([pieces[0], other], cfg)) == 2


@settings(max_examples=30, deadline=None)
@given(st.permutations(range(6)), st.integers(0, 10_000))
def test_fragment_groups_do_not_depend_on_box_order(order, seed):
    from explorer.model.fragments import collinear_groups

    rng = np.random.default_rng(seed)
    cfg = ModelConfig()
    starts = np.cumsum(rng.uniform(1.0, 2.2, 6))
    boxes = [
        _box(
            k + 1,
            _strip(s, s + rng.uniform(0.3, 1.5), z=1.0 + rng.uniform(-0.1, 0.1)),
            label=1 + int(rng.integers(0, 2)),
        )
        for k, s in enumerate(starts)
    ]
    key = lambda groups: sorted(sorted(b.box_id for b in g) for g in groups)  # noqa: E731
    assert key(collinear_groups([boxes[i] for i in order], cfg)) == key(collinear_groups(boxes, cfg))


def _bent_patch(seed=0):
    """A 1.5 x 1 m patch on the wall x = 0 whose last 0.5 m (y > 1) curls away from the wall by
    up to 12 cm (far beyond RANSAC's 3 cm): 2,000 points, the sensor at +x."""
    rng = np.random.default_rng(seed)
    y = rng.uniform(0.0, 1.5, 2000)
    z = rng.uniform(0.0, 1.0, 2000)
    x = np.where(y > 1.0, -0.48 * (y - 1.0) ** 2, 0.0) + rng.normal(0, 0.003, 2000)
    return np.c_[x, y, z]


def test_paper_polygon_covers_every_point_of_the_deposit():
    pts = _bent_patch()
    view = np.array([3.0, 0.75, 0.5])
    cfg = ModelConfig(ransac_backend="numpy", polygon_support="inliers")
    (inl,) = fit_polygons(pts, view, cfg)
    (dep,) = fit_polygons(pts, view, cfg.model_copy(update={"polygon_support": "deposit"}))
    # the inliers fit the plane either way
    np.testing.assert_allclose(dep.normal, inl.normal, atol=1e-12)
    assert dep.n_points == inl.n_points and dep.inlier_ratio == inl.inlier_ratio
    assert np.degrees(np.arccos(dep.normal @ [1.0, 0.0, 0.0])) < 1.0
    # inliers only: the curl is cut off; the paper's rectangle spans the whole 1.5 m
    assert inl.length < 1.4 and dep.length == pytest.approx(1.5, abs=0.02)
    assert dep.width == pytest.approx(1.0, abs=0.02)
    # centroid = mean of the projections of every point (eq. 6), on the plane
    d = dep.plane_d
    proj = pts - np.outer(pts @ dep.normal + d, dep.normal)
    np.testing.assert_allclose(dep.centroid, proj.mean(axis=0), atol=1e-9)
    assert abs(dep.centroid @ dep.normal + d) < 1e-9
    assert abs(inl.centroid @ inl.normal + inl.plane_d) < 1e-9
    # every projected point inside the rectangle
    c = dep.corners
    u = (c[1] - c[0]) / dep.length
    v = (c[3] - c[0]) / dep.width
    rel = proj - c[0]
    assert (
        (rel @ u >= -1e-9) & (rel @ u <= dep.length + 1e-9) & (rel @ v >= -1e-9) & (rel @ v <= dep.width + 1e-9)
    ).all()
    # a band about the plane: the rectangle of exactly the points within 5 cm of it
    (band,) = fit_polygons(pts, view, cfg.model_copy(update={"polygon_support": "deposit", "polygon_band_m": 0.05}))
    near = pts[np.abs(pts @ band.normal + band.plane_d) <= 0.05]
    ub = (band.corners[1] - band.corners[0]) / band.length
    assert band.length == pytest.approx(np.ptp(near @ ub), abs=1e-9)
    assert inl.length + 0.05 < band.length < dep.length - 0.05


def test_split_faces_keep_their_own_inliers_with_the_paper_polygon():
    rng = np.random.default_rng(2)
    a = np.c_[np.zeros(1500), rng.uniform(0, 2, 1500), rng.uniform(0, 2, 1500)]
    b = np.c_[rng.uniform(0, 2, 1500), np.zeros(1500), rng.uniform(0, 2, 1500)]
    pts = np.r_[a, b] + rng.normal(0, 0.004, (3000, 3))
    cfg = ModelConfig(ransac_backend="numpy", polygon_support="deposit")
    polys = fit_polygons(pts, np.array([3.0, 3.0, 1.0]), cfg)
    assert len(polys) == 2 and all(p.area == pytest.approx(4.0, rel=0.05) for p in polys)


def _bent_wall(ys: np.ndarray, zs: np.ndarray, bend_y: float, turn_deg: float) -> np.ndarray:
    """Points of the wall x = 2 for y <= bend_y that turns there by turn_deg about z (a flat face
    beyond the bend, towards -x)."""
    t = np.radians(turn_deg)
    y, z = (g.ravel() for g in np.meshgrid(ys, zs))
    x = np.full_like(y, 2.0)
    beyond = y > bend_y
    s = y[beyond] - bend_y
    x[beyond] = 2.0 - s * np.sin(t)
    y[beyond] = bend_y + s * np.cos(t)
    return np.c_[x, y, z]


def test_a_plane_that_is_one_facet_of_a_patch_over_a_bend_is_not_its_normal():
    # A 1.1 x 1.0 m patch across a 45-degree bend of the wall, 73 % of it on the flat side: the
    # first RANSAC plane is that side (77 % of the points, above split_inlier_ratio), 11.5 degrees
    # from the patch's area-weighted normal; the least-squares plane of all its points is 7 degrees
    # from that facet, and the patch is thin (flatness 0.15), not folded. With plane_max_tilt_deg
    # it is oriented by the wall around it (GM-KUM seeds 0 and 1: such patches were 15-20 off).
    rng = np.random.default_rng(7)
    patch = _bent_wall(np.linspace(-0.6, 0.5, 90), np.linspace(0.6, 1.6, 80), 0.2, 45) + rng.normal(0, 0.004, (7200, 3))
    wall = _bent_wall(np.arange(-1.5, 1.5, 0.05), np.arange(0.0, 2.5, 0.05), 0.2, 45) + rng.normal(0, 0.004, (3000, 3))
    viewpoint = np.array([0.0, 0.0, 1.1])
    flat = float((patch[:, 1] <= 0.2).mean())
    t = np.radians(45)
    mean = flat * np.array([-1.0, 0, 0]) + (1 - flat) * np.array([-np.cos(t), -np.sin(t), 0])
    mean /= np.linalg.norm(mean)

    def off(p) -> float:
        return float(np.degrees(np.arccos(np.clip(p.normal @ mean, -1, 1))))

    (facet,) = fit_polygons(patch, viewpoint, ModelConfig(ransac_backend="numpy", plane_max_tilt_deg=0), surface=wall)
    assert facet.inlier_ratio > ModelConfig().split_inlier_ratio and off(facet) > 10
    cfg = ModelConfig(ransac_backend="numpy", plane_max_tilt_deg=5)
    (p,) = fit_polygons(patch, viewpoint, cfg, surface=wall)
    assert off(p) < 5 and p.inlier_ratio == 1.0
    # Without the map there is nothing better: the RANSAC plane stands.
    (alone,) = fit_polygons(patch, viewpoint, cfg)
    assert off(alone) == pytest.approx(off(facet))
    # A flat patch is untouched: its RANSAC plane is its least-squares plane.
    flat_patch = _bent_wall(np.linspace(-0.6, 0.1, 60), np.linspace(0.6, 1.6, 80), 0.2, 45)
    (q,) = fit_polygons(flat_patch + rng.normal(0, 0.004, flat_patch.shape), viewpoint, cfg, surface=wall)
    assert q.normal @ [-1.0, 0, 0] > np.cos(np.radians(0.5))
