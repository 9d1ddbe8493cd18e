"""Evaluation: IoU in the ground-truth plane, one-to-one matching with a gate, per-class
precision / recall, Fig. 5 data and plots."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from explorer.evaluate import (
    Deposit,
    EvaluationError,
    Fig5Data,
    StrictBars,
    SurfaceCells,
    confidence_histogram,
    evaluate,
    format_table,
    iou_in_plane,
    match_deposits,
    normal_error_deg,
    surface_offset,
    truth_normal_under,
    union_iou_in_plane,
)
from explorer.map_stats import CondensationTrace
from explorer.model import plane_basis


def _rect(centre, normal, length=2.0, width=1.0, spin=0.0):
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    e1, e2 = plane_basis(n)
    c, s = np.cos(spin), np.sin(spin)
    e1, e2 = c * e1 + s * e2, -s * e1 + c * e2
    uv = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [length / 2, width / 2]
    return np.asarray(centre, float) + uv[:, :1] * e1 + uv[:, 1:] * e2


def _dep(i, mineral, centre, normal=(0, -1, 0), **kw):
    corners = _rect(centre, normal, **kw)
    return Deposit(i, mineral, corners.mean(0), normal, corners, _area(corners))


def _area(c):
    return float(np.linalg.norm(c[1] - c[0]) * np.linalg.norm(c[3] - c[0]))


@settings(max_examples=40, deadline=None)
@given(
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda v: np.linalg.norm(v) > 0.1),
    st.floats(0.1, 5),
    st.floats(0.1, 5),
    st.floats(0, 3.14),
)
def test_iou_of_identical_is_one_and_reversed_order_too(normal, length, width, spin):
    c = _rect([1, 2, 3], normal, length, width, spin)
    assert iou_in_plane(c, c, normal, c.mean(0)) == pytest.approx(1.0, abs=1e-5)
    assert iou_in_plane(c[::-1], c, normal, c.mean(0)) == pytest.approx(1.0, abs=1e-5)


def test_iou_known_values():
    gt = _rect([0, 0, 0], [0, -1, 0], 2, 2)
    shifted = gt + [1.0, 0, 0]  # half overlap: 2 / (4 + 4 - 2)
    assert iou_in_plane(shifted, gt, [0, -1, 0], [0, 0, 0]) == pytest.approx(2 / 6, abs=1e-6)
    # Off the plane by 0.3 m along the normal: the projection removes the offset, so the in-plane
    # IoU alone cannot see it; the strict score's offset does (test_strict_catches_a_polygon_off_the_wall).
    assert iou_in_plane(gt + [0, 0.3, 0], gt, [0, -1, 0], [0, 0, 0]) == pytest.approx(1.0, abs=1e-6)
    # A quarter-size square inside: 1 / 4.
    assert iou_in_plane(_rect([0.5, 0, 0.5], [0, -1, 0], 1, 1), gt, [0, -1, 0], [0, 0, 0]) == pytest.approx(
        0.25, abs=1e-6
    )
    # Perpendicular to the ground-truth plane: no area in it.
    assert iou_in_plane(_rect([0, 0, 0], [1, 0, 0], 2, 2), gt, [0, -1, 0], [0, 0, 0]) == pytest.approx(0.0, abs=1e-6)


def test_normal_error():
    assert normal_error_deg(np.array([0, 0, 1.0]), np.array([0, 0, 1.0])) == pytest.approx(0.0)
    assert normal_error_deg(np.array([0, 0, 1.0]), np.array([0, 1, 1.0])) == pytest.approx(45.0)
    assert normal_error_deg(np.array([0, 0, 1.0]), np.array([0, 0, -1.0])) == pytest.approx(180.0)


def test_matching_is_one_to_one_same_class_and_gated():
    truth = [
        _dep(10, "iron", [0, 0, 0]),
        _dep(11, "iron", [3, 0, 0]),
        _dep(12, "magnesite", [10, 0, 0], length=4, width=4),
    ]
    pred = [
        _dep(0, "iron", [0.1, 0, 0]),  # -> 10
        _dep(1, "iron", [0.2, 0, 0]),  # duplicate of 10: false positive
        _dep(2, "magnesite", [3, 0, 0]),  # right place, wrong class: false positive, 11 missed
        _dep(3, "magnesite", [11.5, 0, 0.5]),  # 1.58 m away, within half the 5.66 m diagonal -> 12
        _dep(4, "iron", [20, 0, 0]),  # nowhere near anything
    ]
    ms = match_deposits(pred, truth, gate_m=1.0)
    assert [(m.pred_index, m.gt_index) for m in ms] == [(0, 0), (3, 2)]
    r = evaluate(pred, truth, gate_m=1.0)
    assert r["overall"]["true_positives"] == 2
    assert r["overall"]["precision"] == pytest.approx(2 / 5) and r["overall"]["recall"] == pytest.approx(2 / 3)
    iron = r["per_mineral"]["iron"]
    assert (iron["n_pred"], iron["n_truth"], iron["true_positives"]) == (3, 2, 1)
    assert iron["centroid_error_m"]["median"] == pytest.approx(0.1)
    assert r["matches"][1]["truth_id"] == 12
    table = format_table(r)
    assert "iron" in table and "overall" in table and "0.400" in table


def test_hungarian_prefers_the_globally_best_assignment():
    # Greedy nearest would give pred 0 -> gt 1 (0.4 m) and leave gt 0 out of its 1 m gate.
    truth = [_dep(0, "iron", [0, 0, 0], length=0.5, width=0.5), _dep(1, "iron", [1.2, 0, 0], length=0.5, width=0.5)]
    pred = [_dep(0, "iron", [0.8, 0, 0], length=0.5, width=0.5), _dep(1, "iron", [2.1, 0, 0], length=0.5, width=0.5)]
    ms = match_deposits(pred, truth, gate_m=1.0)
    assert [(m.pred_index, m.gt_index) for m in ms] == [(0, 0), (1, 1)]


def test_an_unreachable_truth_does_not_steer_the_matches():
    # gt 0 has two candidates, a near piece (0.4 m) and a far one (1.0 m); gt 1, 8 m away, is
    # within no prediction's gate. The square assignment must still give gt 0 its near piece:
    # when forbidden pairs cost big + distance, the near piece is "cheaper" to send to gt 1
    # (7.6 + 1.0 < 0.4 + 8.8) and the far piece took gt 0 (GM-KUM seed 2, deposit 9).
    truth = [_dep(0, "iron", [0, 0, 0], length=3.0, width=0.4), _dep(1, "iron", [8.0, 0, 0], length=2.0, width=0.1)]
    pred = [_dep(0, "iron", [0.4, 0, 0]), _dep(1, "iron", [-1.0, 0, 0])]
    ms = match_deposits(pred, truth, gate_m=1.0)
    assert [(m.pred_index, m.gt_index) for m in ms] == [(0, 0)]
    assert ms[0].centroid_error_m == pytest.approx(0.4)


def test_ground_truth_from_dict_and_errors():
    d = {
        "id": 7,
        "mineral": "iron",
        "centroid": [0, 0, 0],
        "normal": [0, 0, 2],
        "corners": _rect([0, 0, 0], [0, 0, 1]).tolist(),
    }
    g = Deposit.from_dict(d)
    assert g.area == pytest.approx(2.0) and np.allclose(g.normal, [0, 0, 1])
    with pytest.raises(EvaluationError, match="lacks field 'mineral'"):
        Deposit.from_dict({k: v for k, v in d.items() if k != "mineral"})
    with pytest.raises(EvaluationError, match="corners must be"):
        Deposit(1, "iron", [0, 0, 0], [0, 0, 1], np.zeros((3, 3)), 1.0)
    assert evaluate([], [g])["overall"]["recall"] == 0.0


def test_fig5_data_and_plots(tmp_path):
    pytest.importorskip("matplotlib")
    from explorer.config import ModelConfig
    from explorer.model import fit_polygons
    from explorer.plots import plot_fig5

    rng = np.random.default_rng(0)
    conf = np.r_[rng.uniform(0.4, 0.9, 300), rng.uniform(0, 0.3, 1000)]
    h = confidence_histogram(conf, np.r_[np.ones(300, bool), np.zeros(1000, bool)], tau=0.35, bins=20)
    assert h["mineral"].sum() == 300 and h["rock"].sum() == 1000
    assert h["mineral"][: int(0.4 * 20)].sum() == 0  # none below 0.4
    trace = CondensationTrace()
    for f in range(5):
        trace.append(f, 1000 * (f + 1), min(f + 1, 3), min(f, 3))
    pts = np.c_[rng.uniform(0, 1, (400, 2)), rng.normal(0, 0.003, 400)]
    polys = fit_polygons(pts, np.array([0, 0, 2.0]), ModelConfig(ransac_backend="numpy"))
    data = Fig5Data.from_run(conf, conf > 0.35, 0.35, trace, polys)
    assert data.deposit_points[0] == pytest.approx(400)
    paths = plot_fig5(data, tmp_path / "plots")
    assert [p.name for p in paths] == [
        "confidence_histogram.png",
        "condensation.png",
        "polygon_area.png",
        "inlier_ratio_vs_size.png",
    ]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)


# --- strict scoring -------------------------------------------------------------------------


def _wall(y=0.0, x=(-4, 4), z=(-2, 2), step=0.05):
    """Map points of a wall y = const (the mapped surface), a 5 cm grid like the voxel map."""
    xs, zs = np.meshgrid(np.arange(x[0], x[1] + 1e-9, step), np.arange(z[0], z[1] + 1e-9, step))
    return np.c_[xs.ravel(), np.full(xs.size, y), zs.ravel()]


def _with_normal(d, normal):
    return Deposit(d.deposit_id, d.mineral, d.centroid, normal, d.corners, d.area)


def test_the_issues_fragment_scores_lenient_one_and_strict_zero():
    # A 5 x 0.2 m vein on the wall y = 0 facing -y; the one prediction is a 0.5 x 0.2 m fragment
    # 2.2 m along it from its centre, its normal flipped into the rock.
    vein = _dep(1, "iron", [0, 0, 0], length=5.0, width=0.2)
    fragment = _with_normal(_dep(0, "iron", [2.2, 0, 0], length=0.5, width=0.2), [0, 1, 0])
    r = evaluate([fragment], [vein], surface=_wall())
    o = r["overall"]
    assert o["precision"] == 1.0 and o["recall"] == 1.0  # the lenient score is fooled
    assert r["matches"][0]["normal_error_deg"] == pytest.approx(180.0)
    assert r["matches"][0]["iou"] == pytest.approx(0.1, abs=1e-3)
    assert o["strict_true_positives"] == 0 and o["strict_recall"] == 0.0
    (d,) = r["strict"]
    assert d["failed"] == ["iou", "normal"] and not d["found"]
    assert d["offset_m"] == pytest.approx(0.0, abs=1e-9) and d["offset_reference"] == "map"
    assert o["pieces_per_found_deposit"] == 1.0


def test_strict_catches_a_polygon_off_the_wall():
    gt = _dep(1, "iron", [0, 0, 0], length=2, width=2)
    off = Deposit(0, "iron", gt.centroid + [0, -0.3, 0], gt.normal, gt.corners + [0, -0.3, 0], gt.area)
    for surface, reference in ((_wall(), "map"), (None, "truth")):
        r = evaluate([off], [gt], surface=surface)
        (d,) = r["strict"]
        assert r["matches"][0]["iou"] == pytest.approx(1.0, abs=1e-6)  # lenient: perfect
        assert d["offset_reference"] == reference
        assert d["offset_m"] == pytest.approx(0.3, abs=1e-6) and d["failed"] == ["offset"]
        assert r["overall"]["strict_recall"] == 0.0 and r["overall"]["recall"] == 1.0
    # 0.08 m in front of the wall is within the bar; behind it (into the rock) counts the same.
    for dy, found in ((-0.08, True), (0.08, True), (0.12, False)):
        near = Deposit(0, "iron", gt.centroid + [0, dy, 0], gt.normal, gt.corners + [0, dy, 0], gt.area)
        (d,) = evaluate([near], [gt], surface=_wall())["strict"]
        assert d["offset_m"] == pytest.approx(abs(dy), abs=1e-6) and d["found"] is found


def test_a_drifted_map_is_not_penalised_twice():
    # The whole map is 0.25 m behind the true wall (drift along the normal) and the polygon lies
    # on the map's wall: the offset from the map's surface is 0, the map's own offset is reported.
    gt = _dep(1, "iron", [0, 0, 0], length=2, width=2)
    shifted = Deposit(0, "iron", gt.centroid + [0, 0.25, 0], gt.normal, gt.corners + [0, 0.25, 0], gt.area)
    (d,) = evaluate([shifted], [gt], surface=_wall(y=0.25))["strict"]
    assert d["offset_m"] == pytest.approx(0.0, abs=1e-9) and d["found"]
    # The truth rectangle stands 0.25 m in front of the mapped wall (its normal is -y).
    assert d["map_offset_m"] == pytest.approx(0.25, abs=1e-9)
    # Against the truth plane (no map) the same polygon is 0.25 m off and fails.
    (d,) = evaluate([shifted], [gt])["strict"]
    assert d["offset_m"] == pytest.approx(0.25, abs=1e-9) and d["failed"] == ["offset"]


def test_pieces_together_make_the_iou():
    # A 4 x 0.5 m vein in two halves with a 0.2 m gap: the match alone has IoU 1.8 / 4 = 0.45
    # (below 0.5), the two pieces together 3.6 / 4 = 0.9; the normals are 4 and 14 degrees off,
    # 6.5 area-weighted (3 : 1 areas), so strict holds although one piece alone is 14 off.
    vein = _dep(1, "iron", [0, 0, 0], length=4.0, width=0.5)
    tilt = lambda deg: [np.sin(np.radians(deg)), -np.cos(np.radians(deg)), 0]  # noqa: E731
    a = _with_normal(_dep(0, "iron", [-0.9, 0, 0], length=1.8, width=0.5), tilt(4))
    b = _with_normal(_dep(1, "iron", [1.4, 0, 0], length=0.6, width=0.5), tilt(14))
    c = _dep(2, "iron", [1.0, 0, 0], length=0.2, width=0.5)  # third piece: fills part of the gap side
    r = evaluate([a, b], [vein], surface=_wall())
    (d,) = r["strict"]
    assert sorted(d["pieces"]) == [0, 1] and d["pieces"][0] == r["matches"][0]["pred"]
    assert d["iou"] == pytest.approx((1.8 + 0.6) / 4.0, abs=5e-3)
    assert d["normal_error_deg"] == pytest.approx((1.8 * 4 + 0.6 * 14) / 2.4, abs=1e-6)
    assert d["found"] and r["overall"]["pieces_per_found_deposit"] == 2.0
    assert r["overall"]["precision"] == 0.5  # the lenient score counts the second piece against precision
    # Overlapping pieces are not counted twice in the union.
    assert union_iou_in_plane([a.corners, a.corners, c.corners], vein.corners, vein.normal, vein.centroid) == (
        pytest.approx(2.0 / 4.0, abs=5e-3)
    )


def test_a_piece_goes_to_the_nearest_deposit_of_its_mineral_within_its_gate():
    truth = [_dep(1, "iron", [0, 0, 0]), _dep(2, "iron", [3, 0, 0]), _dep(3, "magnesite", [0.3, 0, 0])]
    pred = [
        _dep(0, "iron", [0.1, 0, 0]),  # matches 1
        _dep(1, "iron", [3.1, 0, 0]),  # matches 2
        _dep(2, "iron", [2.2, 0, 0]),  # unmatched, nearer 2 (0.8 m, in its gate) than 1 (2.2 m, outside)
        _dep(3, "iron", [0.4, 0, 0]),  # unmatched, 0.4 m from 1, not magnesite 3's
        _dep(4, "iron", [9, 0, 0]),  # in no gate: no deposit's piece
    ]
    r = evaluate(pred, truth, surface=_wall(x=(-4, 12)))
    pieces = {d["truth_id"]: sorted(d["pieces"]) for d in r["strict"]}
    assert pieces == {1: [0, 3], 2: [1, 2], 3: []}
    assert r["strict"][2]["failed"] == ["none found"]
    assert r["per_mineral"]["magnesite"]["strict_recall"] == 0.0


def test_surface_offset_needs_a_surface_under_the_polygon():
    wall = _wall()
    tree = cKDTree(wall)
    gt = _rect([0, 0, 0], [0, -1, 0], 1, 1)
    assert surface_offset(gt, [0, -1, 0], wall, tree) == pytest.approx(0.0)
    assert surface_offset(gt + [0, -0.2, 0], [0, -1, 0], wall, tree) == pytest.approx(0.2)
    # Flipped normal: the height is along the polygon's own normal, so the sign flips.
    assert surface_offset(gt + [0, -0.2, 0], [0, 1, 0], wall, tree) == pytest.approx(-0.2)
    # Past the slab, or beyond the wall's edge: nothing under it, not measured, and strict fails.
    assert surface_offset(gt + [0, -0.6, 0], [0, -1, 0], wall, tree) is None
    assert surface_offset(gt + [6, 0, 0], [0, -1, 0], wall, tree) is None
    far = _dep(0, "iron", [0, -0.6, 0], length=1, width=1)
    (d,) = evaluate([far], [_dep(1, "iron", [0, 0, 0], length=1, width=1)], surface=wall)["strict"]
    assert d["offset_m"] is None and "offset" in d["failed"]
    bars = StrictBars(surface_slab_m=1.0)
    assert surface_offset(gt + [0, -0.6, 0], [0, -1, 0], wall, tree, bars) == pytest.approx(0.6)


def test_the_table_has_the_strict_columns():
    gt = _dep(1, "iron", [0, 0, 0], length=2, width=2)
    table = format_table(evaluate([gt], [gt], surface=_wall()))
    assert "strict R" in table and "pieces" in table and "offset m" in table
    assert "1.000" in table.splitlines()[-2]


def test_the_normal_error_is_against_the_true_surface_the_polygon_covers():
    # A 4 x 0.4 m vein across a bend: its left half faces 20 degrees one way, its right half 20
    # the other, so its mean normal is -y and neither half faces it. A polygon on the left half
    # with the left half's normal is right about what it claims: 0 degrees against the surface
    # under it (20 against the mean, kept as whole_normal_error_deg); the IoU (0.5) says it is half.
    tilt = lambda deg: np.array([np.sin(np.radians(deg)), -np.cos(np.radians(deg)), 0.0])  # noqa: E731
    xs = np.arange(-1.95, 2.0, 0.1)
    xyz = np.array([[x, 0.0, z] for x in xs for z in (-0.15, -0.05, 0.05, 0.15)])
    normal = np.array([tilt(20 if p[0] < 0 else -20) for p in xyz])
    vein = _dep(1, "iron", [0, 0, 0], length=4.0, width=0.4)
    vein.cells = SurfaceCells(xyz, normal, np.full(len(xyz), 0.01))
    left = _with_normal(_dep(0, "iron", [-1.0, 0, 0], length=2.0, width=0.4), tilt(20))
    assert np.allclose(truth_normal_under(vein, left.corners, left.normal), tilt(20))
    r = evaluate([left], [vein], surface=_wall())
    (m,) = r["matches"]
    assert m["normal_error_deg"] == pytest.approx(0.0, abs=1e-6)
    assert m["whole_normal_error_deg"] == pytest.approx(20.0, abs=1e-6)
    assert m["iou"] == pytest.approx(0.5, abs=1e-6)
    assert r["strict"][0]["normal_error_deg"] == pytest.approx(0.0, abs=1e-6)
    # Facing the mean instead is 20 degrees off the surface it covers.
    flat = _dep(0, "iron", [-1.0, 0, 0], length=2.0, width=0.4)
    assert evaluate([flat], [vein])["matches"][0]["normal_error_deg"] == pytest.approx(20.0, abs=1e-6)
    # Nothing of the deposit under the polygon, or no cells: the deposit's own normal.
    away = _with_normal(_dep(0, "iron", [0, 0, 1.5], length=1.0, width=0.4), tilt(20))
    assert np.allclose(truth_normal_under(vein, away.corners, away.normal), vein.normal)
    vein.cells = None
    assert evaluate([left], [vein])["matches"][0]["normal_error_deg"] == pytest.approx(20.0, abs=1e-6)
    # From the ground truth's JSON.
    d = Deposit.from_dict(
        {
            "id": 1,
            "mineral": "iron",
            "centroid": [0, 0, 0],
            "normal": [0, -1, 0],
            "corners": vein.corners.tolist(),
            "surface_cells": {"cell_m": 0.1, "xyz": xyz.tolist(), "normal": normal.tolist(), "area": [0.01] * len(xyz)},
        }
    )
    assert d.cells is not None and d.cells.xyz.shape == (len(xyz), 3)
    with pytest.raises(EvaluationError, match="differ in length"):
        SurfaceCells.from_dict({"xyz": xyz.tolist(), "normal": normal[:3].tolist(), "area": [0.01] * len(xyz)})
