"""See: zero-shot segmentation (paper III-A).

`Segmenter` backends: `ClipSegOnnx` (three ONNX graphs, the deployed one), `ClipSegOnnxSingle`
(single-graph reference), `OracleSegmenter` (simulation only). `label_map` / `instance_map` turn
confidences into L and S; `run_see` does the whole stage on one frame (the backend from
`explorer.inputs.make_segmenter`). Exporting is `explorer_tools.clipseg_export` (the `[export]`
extra), outside this package: nothing here imports torch.
"""

from explorer.see.clipseg import ClipSegOnnx, ClipSegOnnxSingle
from explorer.see.labels import instance_map, label_map
from explorer.see.oracle import OracleSegmenter
from explorer.see.segmenter import Segmenter, SegmenterInputError
from explorer.see.stage import SeeResult, run_see

__all__ = [
    "ClipSegOnnx",
    "ClipSegOnnxSingle",
    "OracleSegmenter",
    "SeeResult",
    "Segmenter",
    "SegmenterInputError",
    "instance_map",
    "label_map",
    "run_see",
]
