"""Evaluation: IoU in the ground-truth plane, one-to-one matching with a gate, per-class
precision / recall, Fig. 5 data and plots."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from explorer.evaluate import (
    Deposit,
    EvaluationError,
    Fig5Data,
    confidence_histogram,
    evaluate,
    format_table,
    iou_in_plane,
    match_deposits,
    normal_error_deg,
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
    # Off the plane by 0.3 m along the normal: projection removes the offset.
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
