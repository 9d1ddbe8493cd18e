"""The segmenter interface every See backend implements (CLIPSeg ONNX, single-graph reference, oracle)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


class SegmenterInputError(ValueError):
    """A call to `segment` with an unusable image or prompt list."""


@runtime_checkable
class Segmenter(Protocol):
    """Text-prompted segmentation: one confidence map per prompt, at the image's own resolution."""

    name: str
    """Short backend name written into every output (e.g. "clipseg-onnx", "oracle")."""

    def segment(self, image: np.ndarray, prompts: list[str]) -> np.ndarray:
        """image: uint8 (H, W, 3) RGB; prompts: P >= 1 strings -> float32 (P, H, W) in [0, 1].

        Entry p is c_p(u, v) of the paper (sigmoid of the prompt's logits), row u = image row.
        """
        ...


def check_inputs(image: np.ndarray, prompts: list[str]) -> list[str]:
    """Raise `SegmenterInputError` on misuse; return the prompts as a list of str."""
    if not isinstance(image, np.ndarray):
        raise SegmenterInputError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise SegmenterInputError(f"image must be uint8 RGB, got dtype {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise SegmenterInputError(f"image must be (H, W, 3) RGB, got shape {image.shape}")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise SegmenterInputError(f"image is empty: shape {image.shape}")
    if isinstance(prompts, str):
        raise SegmenterInputError("prompts must be a list of strings, not one string")
    prompts = list(prompts)
    if not prompts:
        raise SegmenterInputError("at least one prompt is needed")
    for p in prompts:
        if not isinstance(p, str) or not p.strip():
            raise SegmenterInputError(f"every prompt must be a non-empty string, got {p!r}")
    return prompts
