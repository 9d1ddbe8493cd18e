"""The oracle segmenter: simulator ground truth turned into CLIPSeg-like confidence maps.

Not a model. It stands in for CLIPSeg on simulated recordings where no weights exist, and says so:
`name == "oracle"`, which every output written downstream carries.

Ground truth arrives per frame, because the `Segmenter` interface takes only an image: either
`segment(image, prompts, labels=L)` or `set_ground_truth(L)` before a plain `segment(image,
prompts)` (one use each; a missing label image is an error, never a silent reuse).
"""

from __future__ import annotations

import cv2
import numpy as np

from explorer.config import OracleConfig, SeeConfig
from explorer.see.segmenter import SegmenterInputError, check_inputs


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], scale_px: float) -> np.ndarray:
    """Zero-mean, unit-variance-ish float32 (H, W) noise correlated over about `scale_px` pixels."""
    h, w = shape
    gh, gw = max(2, int(np.ceil(h / scale_px)) + 1), max(2, int(np.ceil(w / scale_px)) + 1)
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)


def _quantile_field(rng: np.random.Generator, shape: tuple[int, int], scale_px: float, fraction: float) -> np.ndarray:
    """Boolean (H, W), True on about `fraction` of the pixels, in blobs of about `scale_px`."""
    if fraction <= 0.0:
        return np.zeros(shape, dtype=bool)
    if fraction >= 1.0:
        return np.ones(shape, dtype=bool)
    field = _smooth_noise(rng, shape, scale_px)
    # the threshold from a subsample: the full-image quantile would cost more than the rest
    return field < np.quantile(field[::4, ::4], fraction)


def _slivers(labels: np.ndarray, width_px: float) -> list[int]:
    """Deposit ids (> 0) whose mask in this int (H, W) label image is nowhere wider than
    `width_px`: the deposit is seen edge-on (or is a far speck), which CLIPSeg misses."""
    ids = [int(d) for d in np.unique(labels) if d > 0]
    if not ids:
        return []
    # distance to the nearest other-label pixel: twice its maximum over a deposit is its width
    inside = cv2.distanceTransform((labels > 0).astype(np.uint8), cv2.DIST_L2, 3)
    widest = np.zeros(int(labels.max()) + 1, np.float32)
    np.maximum.at(widest, labels.ravel(), inside.ravel())
    return [d for d in ids if 2.0 * widest[d] <= width_px]


class OracleSegmenter:
    """Ground-truth label image + deposit classes -> (P, H, W) confidences with model-like errors.

    deposit_classes: deposit id (> 0, as in the label image) -> mineral class ("iron", "magnesite").
    Prompts map to classes through `SeeConfig.prompt_classes`; an unknown prompt is an error.
    """

    name = "oracle"
    description = "oracle (simulator ground truth degraded like CLIPSeg; no learned model)"

    def __init__(
        self,
        deposit_classes: dict[int, str],
        config: SeeConfig | None = None,
        oracle: OracleConfig | None = None,
    ):
        self.see = config or SeeConfig()
        self.cfg = oracle or self.see.oracle
        self.deposit_classes = {int(k): str(v) for k, v in deposit_classes.items()}
        if any(k <= 0 for k in self.deposit_classes):
            raise ValueError("deposit ids must be > 0 (0 is rock)")
        self.frame_index = 0
        self._pending: np.ndarray | None = None

    def reset(self) -> None:
        """Back to frame 0: the next frames repeat the first ones exactly."""
        self.frame_index = 0
        self._pending = None

    def set_ground_truth(self, labels: np.ndarray) -> None:
        """Label image for the next `segment` call: int (H, W) deposit ids, 0 = rock."""
        self._pending = np.asarray(labels)

    def _deposit_level(self, deposit_id: int) -> float:
        # seeded by deposit id, not frame: a deposit keeps its "appearance" across frames
        rng = np.random.default_rng([self.cfg.seed, 1, deposit_id])
        return float(np.clip(rng.normal(self.cfg.mineral_conf, self.cfg.deposit_conf_std), 0.0, 1.0))

    def segment(
        self,
        image: np.ndarray,
        prompts: list[str],
        labels: np.ndarray | None = None,
        frame_index: int | None = None,
    ) -> np.ndarray:
        """uint8 (H, W, 3) RGB + P prompts (+ labels int (H, W)) -> float32 (P, H, W) in [0, 1].

        `frame_index` (default: an internal counter, +1 per call) seeds the frame's random draws.
        """
        prompts = check_inputs(image, prompts)
        if labels is None:
            labels, self._pending = self._pending, None
        if labels is None:
            raise SegmenterInputError(
                "the oracle needs the frame's ground-truth label image (labels= or set_ground_truth)"
            )
        labels = np.asarray(labels)
        if labels.shape != image.shape[:2] or not np.issubdtype(labels.dtype, np.integer):
            raise SegmenterInputError(f"labels must be integer {image.shape[:2]}, got {labels.dtype} {labels.shape}")
        unknown = [p for p in prompts if p not in self.see.prompt_classes]
        if unknown:
            raise SegmenterInputError(f"prompts {unknown} have no class in SeeConfig.prompt_classes")
        if frame_index is None:
            frame_index = self.frame_index
            self.frame_index += 1
        cfg = self.cfg
        rng = np.random.default_rng([cfg.seed, 0, frame_index])
        shape = labels.shape

        # per-pixel detection level: the deposit's own level, 0 where not a deposit of any class
        ids, inverse = np.unique(labels, return_inverse=True)
        levels = np.array([self._deposit_level(int(d)) if d > 0 else 0.0 for d in ids], dtype=np.float32)
        dropped = [int(d) for d in ids if d > 0 and rng.random() < cfg.miss_deposit_prob]
        if cfg.edge_on_width_px > 0:
            dropped += [d for d in _slivers(labels, cfg.edge_on_width_px) if d not in dropped]
        levels[np.isin(ids, dropped)] = 0.0
        level_img = levels[inverse.reshape(shape)]
        klass = np.array([self.deposit_classes.get(int(d), "") for d in ids], dtype=object)
        class_img_idx = inverse.reshape(shape)

        luma = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
        luma = cv2.GaussianBlur(luma, (0, 0), 2.0)
        bright_rock = (luma > cfg.bright_threshold) & (labels == 0)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.erode_px + 1,) * 2) if cfg.erode_px else None

        out = np.empty((len(prompts), *shape), dtype=np.float32)
        for p, prompt in enumerate(prompts):
            cls = self.see.prompt_classes[prompt]
            in_class = (klass == cls)[class_img_idx]
            mask = in_class.astype(np.uint8)
            if kernel is not None:
                mask = cv2.erode(mask, kernel)
            keep = (mask == 1) & ~_quantile_field(rng, shape, cfg.miss_scale_px, cfg.miss_fraction) & (level_img > 0)
            conf = np.full(shape, cfg.rock_conf, dtype=np.float32)
            conf[keep] = level_img[keep]
            if cls in cfg.false_blob_classes and bright_rock.any():
                blobs = bright_rock & _quantile_field(rng, shape, cfg.false_blob_scale_px, cfg.false_blob_fraction)
                np.maximum(conf, np.where(blobs, np.float32(cfg.false_blob_conf), np.float32(0)), out=conf)
            if cfg.over_label_fraction > 0:
                # Drawn only when on, so the default oracle's frames stay what they were.
                over = _quantile_field(rng, shape, cfg.over_label_scale_px, cfg.over_label_fraction)
                np.maximum(conf, np.where(over, np.float32(cfg.over_label_conf), np.float32(0)), out=conf)
            if cfg.blur_sigma_px > 0:
                conf = cv2.GaussianBlur(conf, (0, 0), cfg.blur_sigma_px)
            gain = max(0.0, rng.normal(1.0, cfg.flicker_std))
            conf *= np.float32(gain) * (
                1.0 + np.float32(cfg.pixel_noise_rel_std) * _smooth_noise(rng, shape, cfg.noise_scale_px)
            )
            np.clip(conf, 0.0, 1.0, out=conf)
            out[p] = conf
        return out
