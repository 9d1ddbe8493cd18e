"""What a driver starts from: the recording a path names and the configured segmenter.

Shared by every driver (`explorer run`, the perceive node, the main job, bench/), so none of
them imports another driver for it. Errors are `InputError` with a message that says what to
pass instead.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from explorer.config import MissionConfig

if TYPE_CHECKING:  # the backends load onnxruntime or OpenCV: only the one asked for is imported
    from explorer.see.segmenter import Segmenter


class InputError(ValueError):
    """Inputs a driver cannot start from (no bag, no ground truth for the oracle, no model)."""


def resolve_input(path: Path) -> tuple[Path, Path | None]:
    """A recording of any format `explorer.datasets.detect` knows (a simulator output folder,
    rosbag2, ROS 1 .bag, KITTI, PJLab) -> (what its adapter opens: the bag folder or file, the
    dataset folder; ground-truth file or None). `explorer.datasets.recording.open_recording`
    opens the first."""
    from explorer.datasets.detect import UnknownInput, detect_input

    try:
        detected = detect_input(path)
    except UnknownInput as exc:
        raise InputError(str(exc)) from None
    return detected.path, detected.truth


def make_segmenter(config: MissionConfig, truth: Path | None) -> Segmenter:
    """The segmenter `config.see.segmenter` names: the oracle needs the recording's ground truth
    (its deposit id -> mineral class table), CLIPSeg a model bundle (`see.model_dir`)."""
    see = config.see
    if see.segmenter == "oracle":
        from explorer.datasets.ground_truth import load_ground_truth
        from explorer.see.oracle import OracleSegmenter

        if truth is None:
            raise InputError(
                "the oracle segmenter needs ground_truth.json beside the bag; for a real bag use --segmenter clipseg --model DIR"
            )
        return OracleSegmenter(load_ground_truth(truth).classes, see)
    from explorer.see.clipseg import ClipSegOnnx

    if see.model_dir is None:
        raise InputError("--segmenter clipseg needs --model DIR (a bundle written by `explorer model export`)")
    return ClipSegOnnx(see.model_dir, see)
