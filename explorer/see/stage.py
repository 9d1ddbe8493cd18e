"""The See stage on one frame: segmenter -> confidences -> label map L -> instance map S.

`run_see` applies a segmenter (the one factory: `explorer.inputs.make_segmenter`) and the pure
label / instance functions, and returns a `SeeResult` that names the backend, so an oracle-made
result can never be taken for CLIPSeg's downstream.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from explorer.config import SeeConfig
from explorer.see.labels import instance_map, label_map
from explorer.see.segmenter import Segmenter


@dataclass(frozen=True)
class SeeResult:
    """One frame's See output, all at the image's resolution (H, W), row = image row."""

    confidence: np.ndarray
    """float32 (P, H, W): c_p(u, v) in [0, 1] per prompt."""
    labels: np.ndarray
    """int32 (H, W): L, 0 = background, p = prompt index 1..P (eq. 2)."""
    instances: np.ndarray
    """int32 (H, W): S, 0 = background, unique instance ids 1..K across classes."""
    prompts: tuple[str, ...]
    segmenter: str
    """Name of the backend that produced `confidence` ("clipseg-onnx", "oracle", ...)."""

    @property
    def pixel_confidence(self) -> np.ndarray:
        """float32 (H, W): the confidence of each pixel's most confident prompt (the c of q)."""
        return self.confidence.max(axis=0)


def run_see(segmenter: Segmenter, image: np.ndarray, config: SeeConfig, **segment_kwargs) -> SeeResult:
    """Segment `image` (uint8 (H, W, 3) RGB) for `config.prompts`, then L (tau) and S (a_min_px).

    `segment_kwargs` go to the backend (the oracle's `labels=` ground truth).
    """
    prompts = list(config.prompts)
    conf = segmenter.segment(image, prompts, **segment_kwargs)
    labels = label_map(conf, config.tau)
    instances = instance_map(labels, len(prompts), config.a_min_px)
    return SeeResult(conf, labels, instances, tuple(prompts), segmenter.name)
