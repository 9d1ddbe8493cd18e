"""`explorer.miss_trace`: the segmentation laid over a ground-truth label image (known answers)
and the stage named for every kind of miss, on a hand-built trace with one deposit of each."""

from __future__ import annotations

import numpy as np

from explorer.miss_trace import FrameTruth, MissTrace, explain, format_explanations, frame_truth


def test_frame_truth_counts_pixels_per_deposit_label_and_instance():
    truth = np.zeros((6, 8), np.int32)
    truth[0:3, 0:4] = 3  # 12 px
    truth[4:6, 4:8] = 5  # 8 px
    labels = np.zeros_like(truth)
    labels[0:2, 0:4] = 1  # 8 px of deposit 3 labelled as prompt 1
    labels[0:3, 4] = 1  # and 3 px of rock beside it
    labels[4:6, 4:6] = 2  # 4 px of deposit 5 labelled as prompt 2
    labels[5, 0:3] = 1  # a blob on rock
    instances = np.zeros_like(truth)
    instances[0:2, 0:5] = 1  # deposit 3's 8 px + 2 rock px
    instances[5, 0:3] = 2  # the blob
    ft = frame_truth(truth, labels, instances, n_prompts=2)
    assert ft.deposit_ids.tolist() == [3, 5]
    assert ft.visible_px.tolist() == [12, 8]
    assert ft.labelled_px.tolist() == [[4, 8, 0], [4, 0, 4]]
    assert ft.instance_px.tolist() == [[0, 8, 0], [0, 0, 0]]
    assert ft.instance_ids.tolist() == [1, 2]
    assert ft.instance_deposit.tolist() == [3, 0]  # most of instance 1 is deposit 3; instance 2 is rock
    assert ft.instance_label.tolist() == [1, 1]


def _frame(rows: dict[int, tuple[int, int, int, int]], instances: list[tuple[int, int, int]]) -> FrameTruth:
    """rows: deposit -> (visible, labelled as its own prompt 1, labelled as prompt 2, in instances);
    instances: (S, label, deposit)."""
    ids = sorted(rows)
    labelled = np.array([[rows[d][0] - rows[d][1] - rows[d][2], rows[d][1], rows[d][2]] for d in ids])
    inst = np.array([[0, rows[d][3], 0] for d in ids])
    s, lab, dep = (np.array(c, np.int64) for c in zip(*instances, strict=True))
    return FrameTruth(np.array(ids), labelled.sum(1), labelled, inst, s, lab, dep)


def test_every_kind_of_miss_gets_its_stage():
    trace = MissTrace({d: 1 for d in range(1, 10)}, min_instance_points=10)
    rows = {
        1: (900, 800, 0, 800),  # matched
        2: (500, 0, 50, 0),  # never segmented (labelled as the other mineral)
        3: (400, 150, 0, 0),  # below a_min
        4: (400, 300, 0, 300),  # no LiDAR points
        5: (400, 300, 0, 300),  # dropped by DBSCAN
        6: (400, 300, 0, 300),  # merged into deposit 1's polygon
        7: (400, 300, 0, 300),  # its polygon outside the gate
        8: (900, 800, 0, 800),  # split over two polygons
        9: (400, 300, 0, 300),  # its box too small for a polygon
    }
    # S: 1->d1, 4->d4 (3 points), 5->d5 (50 points), 6->d6, 7->d7, 8 and 9->d8, 10->d9, 11->rock
    instances = [(1, 1, 1), (4, 1, 4), (5, 1, 5), (6, 1, 6), (7, 1, 7), (8, 1, 8), (9, 1, 8), (10, 1, 9), (11, 1, 0)]
    s_column = np.repeat([1, 4, 5, 6, 7, 8, 9, 10, 11], [100, 3, 50, 80, 60, 100, 40, 20, 30])
    observed = [(1, 10, 100), (6, 10, 80), (7, 20, 60), (8, 30, 100), (9, 40, 40), (10, 50, 20), (11, 60, 30)]
    trace.add(_frame(rows, instances), s_column, observed)
    deposit_of_box = {10: 10, 20: 20, 30: 30, 40: 40, 60: 60}  # box 50 has no polygon
    traced = trace.to_dict(lambda b: b, deposit_of_box)
    assert traced["deposits"]["8"]["held_by"] == {"30": 100, "40": 40}
    assert traced["bundle_deposit_sources"]["60"] == {"0": 30}

    pred_ids = ["10.0", "20.0", "30.0", "30.1", "40.0", "60.0"]
    metrics = {"gate_m": 1.0, "matches": [{"pred": 0, "truth_id": 1}, {"pred": 2, "truth_id": 8}]}
    gaps = {("20.0", 7): (3.0, 1.0)}
    out = explain(metrics, list(range(1, 10)), ["iron"] * 9, pred_ids, gaps, traced, a_min_px=200)
    verdicts = {e["truth_id"]: e["verdict"] for e in out["truth"]}
    assert verdicts == {
        1: "matched",
        2: "never segmented",
        3: "below a_min",
        4: "no LiDAR points",
        5: "dropped by DBSCAN",
        6: "merged",
        7: "outside the gate",
        8: "split",
        9: "no polygon",
    }
    reasons = {e["truth_id"]: e["reason"] for e in out["truth"]}
    assert "50 px" in reasons[2] and ">= 200 px" in reasons[3] and "3 scan points" in reasons[4]
    assert "truth 1" in reasons[6] and "3.00 m away, gate 1.00 m" in reasons[7] and "40" in reasons[8]
    fp = {e["pred_id"]: e["verdict"] for e in out["false_positives"]}
    assert fp == {"20.0": "outside the gate", "30.1": "extra part", "40.0": "split piece", "60.0": "false detection"}
    text = format_explanations(out)
    assert text.splitlines()[0] == "per deposit: 1 of 9 matched whole" and "truth 5 (iron): dropped by DBSCAN" in text
