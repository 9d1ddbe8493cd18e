"""Inspector stand-off and coverage poses: v = c + eta * n, heading -n, tours."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

from inspector_stub.standoff import (
    coverage_positions,
    look_quaternion,
    nominal_pose,
    plan_targets,
    tour_order,
)

finite = st.floats(-50, 50, allow_nan=False)
unit = (
    hnp.arrays(np.float64, 3, elements=st.floats(-1, 1))
    .filter(lambda v: np.linalg.norm(v) > 0.1)
    .map(lambda v: v / np.linalg.norm(v))
)


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.float64, 3, elements=finite), unit, st.floats(0.2, 3.0))
def test_nominal_pose_stands_off_along_normal_and_looks_back(c, n, eta):
    position, q, heading = nominal_pose(c, n, eta)
    np.testing.assert_allclose(position, c + eta * n, atol=1e-12)
    np.testing.assert_allclose(heading, -n, atol=1e-12)
    # The body x axis of the quaternion is the heading; it points from the pose to the centroid.
    x_axis = Rotation.from_quat(q).apply([1.0, 0.0, 0.0])
    np.testing.assert_allclose(x_axis, (c - position) / eta, atol=1e-9)
    assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[3] >= 0


def test_wall_view_keeps_body_z_up():
    q = look_quaternion(np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(Rotation.from_quat(q).apply([0, 0, 1.0]), [0, 0, 1.0], atol=1e-12)
    q = look_quaternion(np.array([0.0, 0.0, 1.0]))  # roof deposit: still a valid rotation
    np.testing.assert_allclose(Rotation.from_quat(q).apply([1.0, 0, 0]), [0, 0, 1.0], atol=1e-12)


def test_coverage_grid_known_answer():
    corners = np.array([[0, 0, 0], [2.0, 0, 0], [2.0, 0, 1.0], [0, 0, 1.0]])
    vp = coverage_positions(corners, np.array([0, -1.0, 0]), eta_m=1.0, footprint_m=0.5)
    assert vp.shape == (8, 3)  # 4 cells along 2 m, 2 along 1 m
    np.testing.assert_allclose(vp[:4, 0], [0.25, 0.75, 1.25, 1.75])
    np.testing.assert_allclose(vp[4:, 0], [1.75, 1.25, 0.75, 0.25])  # boustrophedon
    np.testing.assert_allclose(vp[:, 1], -1.0)
    np.testing.assert_allclose(vp[:4, 2], 0.25)


def test_small_rectangle_gets_one_viewpoint_at_the_nominal_pose():
    corners = np.array([[0, 0, 0], [0.2, 0, 0], [0.2, 0, 0.1], [0, 0, 0.1]])
    vp = coverage_positions(corners, np.array([0, -1.0, 0]), 1.0, 0.5)
    np.testing.assert_allclose(vp, [[0.1, -1.0, 0.05]])


def test_tour_is_no_longer_than_input_order_and_visits_all():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 50, (12, 3))
    order = tour_order(pts, start=np.zeros(3))
    assert sorted(order) == list(range(12))

    def length(idx):
        path = np.vstack([np.zeros(3), pts[idx]])
        return np.linalg.norm(np.diff(path, axis=0), axis=1).sum()

    assert length(order) <= length(list(range(12))) + 1e-9


def test_line_of_targets_is_toured_in_order():
    pts = np.array([[x, 0.0, 0.0] for x in (4, 1, 3, 0, 2)], dtype=float)
    order = tour_order(pts, start=np.array([-1.0, 0, 0]))
    assert pts[order, 0].tolist() == [0, 1, 2, 3, 4]


def test_plan_visits_areas_by_priority():
    centroids = np.array([[0, 0, 1.0], [30, 0, 1.0], [1, 0, 1.0], [31, 0, 1.0]])
    normals = np.tile([0, -1.0, 0], (4, 1))
    corners = np.stack(
        [c + np.array([[-0.5, 0, -0.5], [0.5, 0, -0.5], [0.5, 0, 0.5], [-0.5, 0, 0.5]]) for c in centroids]
    )
    plan = plan_targets(centroids, normals, corners, area_ranks=np.array([1, 0, 1, 0]), eta_m=1.0, footprint_m=0.5)
    assert [t.index for t in plan][:2] in ([1, 3], [3, 1])  # rank-0 area first
    assert [t.order for t in plan] == [0, 1, 2, 3]
    for t in plan:
        np.testing.assert_allclose(t.position, centroids[t.index] + normals[t.index])
