"""Label and instance maps from per-prompt confidences (paper III-A, eq. 2). Pure numpy/OpenCV."""

from __future__ import annotations

import cv2
import numpy as np


def label_map(confidence: np.ndarray, tau: float) -> np.ndarray:
    """Thresholded argmax with a constant background channel.

    confidence: float (P, H, W), c_p(u, v) in [0, 1]. Returns L int32 (H, W): argmax over
    [tau, c_1, ..., c_P], i.e. 0 (background) unless some c_p > tau, else the 1-based index of the
    most confident prompt. Ties resolve to the lower channel: c_p == tau is background, and equal
    prompts give the lower prompt index.
    """
    conf = np.asarray(confidence)
    if conf.ndim != 3 or conf.shape[0] < 1:
        raise ValueError(f"confidence must be (P, H, W) with P >= 1, got shape {conf.shape}")
    if not 0.0 <= tau <= 1.0:
        raise ValueError(f"tau must be in [0, 1], got {tau}")
    best = np.argmax(conf, axis=0)
    best_val = np.take_along_axis(conf, best[None], axis=0)[0]
    return np.where(best_val > tau, best + 1, 0).astype(np.int32)


def instance_map(labels: np.ndarray, num_classes: int, a_min: int) -> np.ndarray:
    """Instances: per class, external contours of its mask, small ones dropped, one id each.

    labels: int (H, W) label map L, 0 = background, 1..num_classes. For each class (ascending),
    `cv2.findContours(RETR_EXTERNAL)` on the binary mask (8-connected outer borders); each contour
    is filled and intersected with the class mask (so a hole or another class inside it keeps its
    own label); the instance's area is that pixel count, and instances with area < a_min are
    dropped. Survivors get ids 1, 2, ... in class order, then by their top-left-most pixel
    (row, then column). Returns S int32 (H, W), 0 = background or dropped.
    """
    lab = np.asarray(labels)
    if lab.ndim != 2:
        raise ValueError(f"labels must be (H, W), got shape {lab.shape}")
    if not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels must be integer, got {lab.dtype}")
    if num_classes < 0 or a_min < 0:
        raise ValueError(f"num_classes and a_min must be >= 0, got {num_classes}, {a_min}")
    if lab.size and (lab.min() < 0 or lab.max() > num_classes):
        raise ValueError(f"labels must be in [0, {num_classes}], got [{lab.min()}, {lab.max()}]")
    out = np.zeros(lab.shape, dtype=np.int32)
    next_id = 1
    for cls in range(1, num_classes + 1):
        mask = (lab == cls).astype(np.uint8)
        if not mask.any():
            continue
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        # findContours' order is an implementation detail; sort so ids are reproducible
        contours = sorted(
            contours,
            key=lambda c: (
                int(c[:, 0, 1].min()),
                int(c[c[:, 0, 1] == c[:, 0, 1].min(), 0, 0].min()),
            ),
        )
        for contour in contours:
            # work in the contour's bounding box: a frame can hold hundreds of small blobs
            x, y, w, h = cv2.boundingRect(contour)
            canvas = np.zeros((h, w), dtype=np.uint8)
            cv2.drawContours(canvas, [contour], -1, 1, thickness=cv2.FILLED, offset=(-x, -y))
            sub = out[y : y + h, x : x + w]
            inside = (canvas == 1) & (mask[y : y + h, x : x + w] == 1) & (sub == 0)
            if int(inside.sum()) < a_min:
                continue
            sub[inside] = next_id
            next_id += 1
    return out
