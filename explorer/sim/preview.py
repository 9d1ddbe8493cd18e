"""preview.png: a contact sheet of camera frames with the ground-truth overlay, beside a top
view of the mine with its route and deposits. For a person to look at; drawn with OpenCV."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

CLASS_BGR = {"iron": (40, 60, 230), "magnesite": (230, 200, 40)}


def _colour(i: int) -> tuple[int, int, int]:
    rng = np.random.default_rng(i)
    return tuple(int(x) for x in rng.integers(60, 255, size=3))


class ContactSheet:
    """Keeps, per time slot, the frame showing the most deposit pixels."""

    def __init__(self, n_slots: int, n_frames: int):
        self.n_slots = n_slots
        self.n_frames = max(n_frames, 1)
        self.best: dict[int, tuple[int, int, int, np.ndarray, np.ndarray]] = {}

    def offer(self, k: int, stamp_ns: int, image: np.ndarray, labels: np.ndarray) -> None:
        pos = k * self.n_slots / self.n_frames
        slot = min(int(pos), self.n_slots - 1)
        if not 0.25 <= pos - slot <= 0.75:  # central half of each slot only: no neighbouring frames
            return
        score = int((labels > 0).sum())
        if slot not in self.best or score > self.best[slot][0]:
            self.best[slot] = (score, k, stamp_ns, image.copy(), labels.copy())


def _overlay(image: np.ndarray, labels: np.ndarray, classes: dict[str, str], k: int) -> np.ndarray:
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    out = bgr.copy()
    for i in np.unique(labels[labels > 0]):
        mask = (labels == i).astype(np.uint8)
        colour = CLASS_BGR.get(classes.get(str(int(i)), ""), (255, 255, 255))
        out[mask > 0] = (0.55 * out[mask > 0] + 0.45 * np.array(colour)).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, colour, 1)
        ys, xs = np.nonzero(mask)
        cv2.putText(
            out,
            str(int(i)),
            (int(xs.mean()), int(ys.mean())),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    cv2.putText(out, f"frame {k}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return np.hstack([bgr, out])


def _top_view(world, traj, gt: dict, height_px: int) -> np.ndarray:
    xy = world.tri_centroids[:, :2]
    lo, hi = xy.min(axis=0) - 2, xy.max(axis=0) + 2
    scale = height_px / max(hi[1] - lo[1], (hi[0] - lo[0]) * 0.75, 1e-6)
    w = int((hi[0] - lo[0]) * scale) + 1
    h = int((hi[1] - lo[1]) * scale) + 1

    def px(p: np.ndarray) -> np.ndarray:
        q = (p[..., :2] - lo) * scale
        return np.stack([q[..., 0], h - 1 - q[..., 1]], axis=-1).astype(np.int32)

    img = np.zeros((h, w, 3), dtype=np.uint8)
    roof = world.tri_normals[:, 2] > -0.3  # floors and walls, not the roof, show the plan
    c = px(world.tri_centroids[roof])
    ok = (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)
    np.add.at(img, (c[ok, 1], c[ok, 0]), 1)
    img = (np.clip(img.astype(np.float32) * 40, 0, 110)).astype(np.uint8)
    cv2.polylines(img, [px(world.route.xyz)], False, (90, 90, 90), 1, cv2.LINE_AA)
    s_lo, s_hi = gt["route"]["driven_m"]
    ts = np.linspace(0, traj.config.duration_s, 200)
    cv2.polylines(img, [px(traj.poses(ts)[:, :3, 3])], False, (0, 220, 0), 2, cv2.LINE_AA)
    for d in gt["deposits"]:
        p = px(np.asarray(d["centroid"]))
        cv2.circle(img, tuple(int(v) for v in p), 4, CLASS_BGR[d["mineral"]], -1, cv2.LINE_AA)
        cv2.putText(
            img,
            str(d["id"]),
            (int(p[0]) + 5, int(p[1]) - 4),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    cv2.putText(
        img,
        f"{gt['world']} seed {gt['seed']}: {len(gt['deposits'])} deposits (red iron, cyan magnesite), green = driven",
        (6, 16),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )
    return img


def write_preview(path: Path, sheet: ContactSheet, world, traj, gt: dict) -> None:
    tiles = [_overlay(img, lab, gt["classes"], k) for _, k, _, img, lab in (sheet.best[s] for s in sorted(sheet.best))]
    if tiles:
        tw = max(t.shape[1] for t in tiles)
        half = [cv2.resize(t, (tw // 2, t.shape[0] * (tw // 2) // t.shape[1])) for t in tiles]
        rows = [
            np.hstack(half[i : i + 2]) if i + 1 < len(half) else np.hstack([half[i], np.zeros_like(half[i])])
            for i in range(0, len(half), 2)
        ]
        sheet_img = np.vstack(rows)
    else:
        sheet_img = np.zeros((240, 640, 3), dtype=np.uint8)
    top = _top_view(world, traj, gt, sheet_img.shape[0])
    if top.shape[1] > 2 * sheet_img.shape[1]:
        f = 2 * sheet_img.shape[1] / top.shape[1]
        top = cv2.resize(top, (int(top.shape[1] * f), int(top.shape[0] * f)))
    hgt = max(top.shape[0], sheet_img.shape[0])
    pad = lambda a: np.vstack([a, np.zeros((hgt - a.shape[0], a.shape[1], 3), dtype=np.uint8)])  # noqa: E731
    cv2.imwrite(str(path), np.hstack([pad(sheet_img), pad(top)]))
