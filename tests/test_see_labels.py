"""Label map (eq. 2) and instance map: known answers."""

from __future__ import annotations

import numpy as np
import pytest

from explorer.see.labels import instance_map, label_map


def test_label_map_argmax_with_background_channel():
    conf = np.array(
        [
            [[0.9, 0.2, 0.5], [0.35, 0.0, 0.6]],
            [[0.1, 0.3, 0.5], [0.34, 0.7, 0.6]],
        ],
        dtype=np.float32,
    )
    L = label_map(conf, tau=0.35)
    # (0,0) prompt 1; (0,1) nothing above tau; (0,2) tie 0.5/0.5 -> lower prompt;
    # (1,0) c_1 == tau exactly -> background; (1,1) prompt 2; (1,2) tie -> prompt 1
    np.testing.assert_array_equal(L, [[1, 0, 1], [0, 2, 1]])
    assert L.dtype == np.int32


def test_label_map_tau_edges():
    conf = np.full((2, 3, 3), 0.5, dtype=np.float32)
    assert (label_map(conf, 0.5) == 0).all()  # equal to tau is not above it
    assert (label_map(conf, 0.499) == 1).all()
    assert (label_map(np.ones((1, 2, 2), np.float32), 1.0) == 0).all()
    assert (label_map(np.zeros((3, 2, 2), np.float32), 0.0) == 0).all()


def test_label_map_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\(P, H, W\)"):
        label_map(np.zeros((4, 4)), 0.3)
    with pytest.raises(ValueError, match=r"\(P, H, W\)"):
        label_map(np.zeros((0, 4, 4)), 0.3)
    with pytest.raises(ValueError, match="tau"):
        label_map(np.zeros((1, 4, 4)), 1.5)


def test_instances_empty_masks():
    S = instance_map(np.zeros((20, 30), np.int32), num_classes=3, a_min=0)
    assert S.dtype == np.int32 and not S.any()
    assert not instance_map(np.zeros((0, 0), np.int32), 2, 10).any()


def test_instances_a_min_boundary_is_inclusive():
    L = np.zeros((30, 30), np.int32)
    L[2:12, 2:12] = 1  # 100 px
    L[20:29, 20:29] = 1  # 81 px
    S = instance_map(L, 1, a_min=100)
    assert set(np.unique(S)) == {0, 1}
    assert (S == 1).sum() == 100 and (S[20:29, 20:29] == 0).all()
    S = instance_map(L, 1, a_min=81)
    assert (S[2:12, 2:12] == 1).all() and (S[20:29, 20:29] == 2).all()
    assert not instance_map(L, 1, a_min=101).any()


def test_touching_instances_of_different_classes_stay_apart():
    L = np.zeros((10, 20), np.int32)
    L[2:8, 2:10] = 1
    L[2:8, 10:18] = 2  # shares an edge with the class-1 block
    S = instance_map(L, 2, a_min=1)
    np.testing.assert_array_equal(np.unique(S), [0, 1, 2])
    assert (S[2:8, 2:10] == 1).all() and (S[2:8, 10:18] == 2).all()


def test_same_class_diagonal_touch_is_one_instance_and_gap_is_two():
    L = np.zeros((10, 10), np.int32)
    L[1:4, 1:4] = 1
    L[4:7, 4:7] = 1  # touches the first block at one corner: 8-connected outer border
    assert set(np.unique(instance_map(L, 1, 1))) == {0, 1}
    L[4, 4] = 0
    L[4:7, 5:8] = 1
    L[4:7, 4] = 0  # now a one-pixel gap
    assert set(np.unique(instance_map(L, 1, 1))) == {0, 1, 2}


def test_filled_contour_does_not_swallow_a_hole_or_another_class():
    L = np.zeros((20, 20), np.int32)
    L[2:18, 2:18] = 1
    L[6:14, 6:14] = 0  # hole
    L[8:12, 8:12] = 2  # another class inside the hole
    S = instance_map(L, 2, a_min=1)
    assert (S[6:14, 6:14][L[6:14, 6:14] == 0] == 0).all()
    assert (S[8:12, 8:12] == 2).all()
    assert (S[L == 1] == 1).all()


def test_instance_ids_ordered_by_class_then_position():
    L = np.zeros((20, 20), np.int32)
    L[10:15, 1:5] = 1
    L[1:5, 10:15] = 1
    L[1:5, 1:5] = 2
    S = instance_map(L, 2, a_min=1)
    assert S[2, 12] == 1 and S[12, 2] == 2 and S[2, 2] == 3


def test_instances_reject_bad_labels():
    with pytest.raises(ValueError, match="integer"):
        instance_map(np.zeros((4, 4), np.float32), 1, 1)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        instance_map(np.full((4, 4), 2, np.int32), 1, 1)
