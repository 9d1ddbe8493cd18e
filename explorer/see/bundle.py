"""The CLIPSeg model bundle: a folder of ONNX graphs + tokenizer + `model.json`.

Layout (written by `explorer model export`, read by `ClipSegOnnx` / `ClipSegOnnxSingle`)::

    image_encoder.onnx   pixel_values f32 (1,3,H,W) -> act_0..act_{k-1} f32 (1, 1+N, D)
    text_encoder.onnx    input_ids i64 (P,77), attention_mask i64 (P,77) -> cond f32 (P, E)
    decoder.onnx         act_0..act_{k-1} (1, 1+N, D), cond (P, E) -> logits f32 (P, H, W)
    clipseg.onnx         (only with --single) input_ids, attention_mask, pixel_values (P,3,H,W) -> logits
    tokenizer.json       CLIP BPE for the `tokenizers` package
    model.json           BundleInfo below

act_i are the CLIP vision hidden states after layers `extract_layers[i]` (0-based), the ones the
CLIPSeg decoder reads; N = (H/patch)*(W/patch) patch tokens plus the class token.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

IMAGE_ENCODER = "image_encoder.onnx"
TEXT_ENCODER = "text_encoder.onnx"
DECODER = "decoder.onnx"
SINGLE = "clipseg.onnx"
TOKENIZER = "tokenizer.json"
MODEL_JSON = "model.json"
FORMAT_VERSION = 1


class BundleError(ValueError):
    """A model bundle folder that is missing files or does not describe a usable model."""


class BundleInfo(BaseModel):
    """`model.json`: everything run time needs besides the graphs, so no transformers is imported."""

    model_config = ConfigDict(extra="forbid")

    format_version: int = FORMAT_VERSION
    source: str = Field(description="hub id, local folder, 'random-init' or 'tiny-random-init'")
    weights: Literal["pretrained", "random"] = Field(
        description="random = random weights, for tests and benchmarks only"
    )
    input_size: tuple[int, int] = Field(description="model input (height, width), pixels")
    image_mean: tuple[float, float, float] = Field(description="RGB mean, from the source's image processor config")
    image_std: tuple[float, float, float] = Field(description="RGB std, from the source's image processor config")
    rescale_factor: float = Field(description="uint8 -> float scale before normalising (1/255)")
    resample: int = Field(description="PIL resample filter of the processor (2 = bilinear)")
    extract_layers: list[int] = Field(description="0-based CLIP vision layers whose outputs the decoder reads")
    patch_size: int
    projection_dim: int
    context_length: int = 77
    opset: int
    precision: Literal["fp32", "int8"]
    tokenizer_source: str = Field(description="where the BPE vocabulary came from")
    has_single_graph: bool = False
    versions: dict[str, str] = Field(default_factory=dict, description="torch / transformers / onnx used to export")


def read_bundle(model_dir: Path, need: tuple[str, ...]) -> BundleInfo:
    """Validate that `model_dir` holds `model.json` plus the files in `need`; return its info."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise BundleError(f"model bundle {model_dir} is not a folder (export one with `explorer model export`)")
    info_path = model_dir / MODEL_JSON
    if not info_path.is_file():
        raise BundleError(f"{model_dir}: no {MODEL_JSON}; not a model bundle")
    info = BundleInfo.model_validate_json(info_path.read_text())
    if info.format_version != FORMAT_VERSION:
        raise BundleError(f"{model_dir}: bundle format {info.format_version}, this code reads {FORMAT_VERSION}")
    missing = [name for name in need if not (model_dir / name).is_file()]
    if missing:
        raise BundleError(f"{model_dir}: missing {', '.join(missing)}")
    return info
