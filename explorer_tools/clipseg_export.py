"""Export CLIPSeg (transformers) to the three-graph ONNX bundle (and optionally the single graph).

Needs the `[export]` extra (torch, transformers, onnx); run time does not. Every source goes
through the same code: `load_source` returns (model, image processor, BPE vocabulary) for a hub id,
a local `save_pretrained` folder, the full-size reference configuration with random weights
(`random_init`) or a tiny configuration (`tiny`); `export_model` writes the bundle from those.

Why three graphs: the image encoder is ~all the cost and does not depend on the prompt, the text
encoder depends only on the prompt (computed once per mission), so a frame with P prompts costs
one image encoding plus one decode batched over P, instead of P full forward passes.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

from explorer.see.bundle import (
    DECODER,
    IMAGE_ENCODER,
    MODEL_JSON,
    SINGLE,
    TEXT_ENCODER,
    TOKENIZER,
    BundleInfo,
)
from explorer.see.tokenizer import (
    find_openai_bpe,
    learn_bpe,
    load_bpe,
    vocab_from_merges,
    write_tokenizer_json,
)

DEFAULT_OPSET = 17

# CIDAS/clipseg-rd64-refined's config.json, field for field where it differs from CLIPSegConfig()
# (patch 16 not 32, the "refined" complex transposed convolution, old CLIP token ids).
REFERENCE_CONFIG: dict[str, Any] = {
    "text_config": {"bos_token_id": 0, "eos_token_id": 2, "pad_token_id": 1},
    "vision_config": {"patch_size": 16, "image_size": 224},
    "extract_layers": [3, 6, 9],
    "reduce_dim": 64,
    "projection_dim": 512,
    "use_complex_transposed_convolution": True,
}
# Its preprocessor_config.json (ViTImageProcessor): 352x352 bilinear, 1/255, ImageNet mean/std.
REFERENCE_PREPROCESSOR: dict[str, Any] = {
    "do_resize": True,
    "size": {"height": 352, "width": 352},
    "resample": 2,
    "do_rescale": True,
    "rescale_factor": 1 / 255,
    "do_normalize": True,
    "image_mean": [0.485, 0.456, 0.406],
    "image_std": [0.229, 0.224, 0.225],
}
# Small but structurally identical: same 352 input, 3 extracted layers, complex head, eos pooling.
TINY_CONFIG: dict[str, Any] = {
    "text_config": {
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 2,
        "bos_token_id": 0,
        "eos_token_id": 2,
        "pad_token_id": 1,
    },
    "vision_config": {
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 4,
        "num_attention_heads": 2,
        "patch_size": 16,
        "image_size": 224,
    },
    "extract_layers": [1, 2, 3],
    "reduce_dim": 16,
    "projection_dim": 24,
    "decoder_num_attention_heads": 2,
    "decoder_intermediate_size": 32,
    "use_complex_transposed_convolution": True,
}
# The tiny model's vocabulary is learned here so tests never need a download.
TINY_CORPUS = [
    "white mineral",
    "iron vein",
    "magnesite",
    "iron ore",
    "rock wall",
    "a photo of a white mineral deposit",
    "dark red brown iron vein in the rock",
    "broad irregular white patches of magnesite",
    "mine drift wall",
    "the ore body",
    "quartz",
    "copper",
    "gold",
    "a cat",
    "a dog",
    "water",
    "mud",
    "timber support",
]
TINY_MERGES = 200


class ExportError(ValueError):
    """An export that cannot be done as asked (bad source, missing vocabulary, conflicting flags)."""


def _processor_values(processor) -> dict[str, Any]:
    """Input size, mean/std, rescale and resample as the processor object holds them."""
    size = processor.size
    if isinstance(size, dict):
        if "height" in size and "width" in size:
            hw = (int(size["height"]), int(size["width"]))
        elif "shortest_edge" in size:
            raise ExportError(
                f"processor resizes by shortest_edge={size['shortest_edge']}; CLIPSeg needs a fixed square size"
            )
        else:
            raise ExportError(f"processor size {size} not understood")
    else:
        hw = (int(size.height), int(size.width))
    resample = processor.resample
    return {
        "input_size": hw,
        "image_mean": tuple(float(v) for v in processor.image_mean),
        "image_std": tuple(float(v) for v in processor.image_std),
        "rescale_factor": float(processor.rescale_factor),
        "resample": int(getattr(resample, "value", resample)),
    }


def _pil_processor(values: dict[str, Any]):
    from transformers.models.vit.image_processing_pil_vit import ViTImageProcessorPil

    return ViTImageProcessorPil(**values)


def _tokenizer_vocab(tokenizer) -> tuple[dict[str, int], list[tuple[str, str]]]:
    """(vocab, merges) out of a loaded transformers CLIP tokenizer, via its tokenizers backend."""
    state = json.loads(tokenizer.backend_tokenizer.to_str())
    model = state["model"]
    if model.get("type") != "BPE":
        raise ExportError(f"tokenizer model is {model.get('type')}, expected CLIP BPE")
    merges = [tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in model["merges"]]
    return dict(model["vocab"]), merges


def _fan_in_reinit(model) -> None:
    """Re-draw the decoder's reduce, FiLM and head layers with PyTorch's fan-in default init.

    transformers leaves these at unit-variance normal weights (no 1/sqrt(fan_in)), so a
    random-weight CLIPSeg produces logits in the thousands and attention scores so spread that
    the softmax spends its time on denormals: numerically nothing like the trained model. The
    shapes and the cost stay the same; only the scale becomes that of a trained network.
    """
    from torch import nn

    dec = model.decoder
    heads = [m for m in dec.transposed_convolution.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    for module in [*dec.reduces, dec.film_mul, dec.film_add, *heads]:
        module.reset_parameters()


def load_source(
    source: str | None = None,
    *,
    random_init: bool = False,
    tiny: bool = False,
    bpe_vocab: Path | None = None,
    seed: int = 0,
):
    """-> (CLIPSegForImageSegmentation in eval mode, image processor, vocab, merges, info dict).

    Exactly one of `source` (hub id or `save_pretrained` folder), `random_init`, `tiny`.
    `bpe_vocab` (random/tiny only): a vocab folder, `bpe_simple_vocab_16e6.txt.gz` or open_clip wheel;
    without it `random_init` looks for an installed open_clip and else learns a small vocabulary.
    """
    import torch
    from transformers import CLIPSegConfig, CLIPSegForImageSegmentation

    if sum([source is not None, random_init, tiny]) != 1:
        raise ExportError("give exactly one of --source, --random-init, --tiny")
    if source is not None:
        from transformers import AutoImageProcessor, CLIPTokenizer

        model = CLIPSegForImageSegmentation.from_pretrained(source, attn_implementation="eager")
        try:
            processor = AutoImageProcessor.from_pretrained(source)
        except (ImportError, ValueError):
            # the torchvision-backed processor is unavailable: the PIL one reads the same file
            from transformers.models.vit.image_processing_pil_vit import ViTImageProcessorPil

            processor = ViTImageProcessorPil.from_pretrained(source)
        vocab, merges = _tokenizer_vocab(CLIPTokenizer.from_pretrained(source))
        info = {"source": str(source), "weights": "pretrained", "tokenizer_source": str(source)}
        return model.eval(), processor, vocab, merges, info

    if bpe_vocab is not None:
        vocab, merges = load_bpe(Path(bpe_vocab))
        tok_src = str(bpe_vocab)
    elif random_init and (found := find_openai_bpe()) is not None:
        vocab, merges = load_bpe(found)
        tok_src = str(found)
    else:
        merges = learn_bpe(TINY_CORPUS, TINY_MERGES)
        vocab = vocab_from_merges(merges)
        tok_src = f"learned: {len(merges)} merges on the built-in tiny corpus (not CLIP's vocabulary)"
    cfg = json.loads(json.dumps(TINY_CONFIG if tiny else REFERENCE_CONFIG))
    cfg["text_config"]["vocab_size"] = max(len(vocab), 49408 if random_init else 0)
    torch.manual_seed(seed)
    model = CLIPSegForImageSegmentation(CLIPSegConfig(**cfg, attn_implementation="eager"))
    _fan_in_reinit(model)
    processor = _pil_processor(REFERENCE_PREPROCESSOR)
    info = {
        "source": "tiny-random-init" if tiny else "random-init",
        "weights": "random",
        "tokenizer_source": tok_src,
    }
    return model.eval(), processor, vocab, merges, info


def _wrappers(model):
    from torch import nn

    layers = list(model.config.extract_layers)
    if not 0 <= model.config.conditional_layer < len(layers):
        raise ExportError(
            f"conditional_layer {model.config.conditional_layer} outside the {len(layers)} decoder layers"
        )
    model.requires_grad_(False)

    # each wrapper holds `model` as a submodule so the tracer exports weights as initializers
    class Wrapper(nn.Module):
        def __init__(self):
            super().__init__()
            self.model = model

    class ImageEncoder(Wrapper):
        """pixel_values -> hidden states after each extracted layer; later layers are never run."""

        def forward(self, pixel_values):
            vision = self.model.clip.vision_model
            h = vision.embeddings(pixel_values, interpolate_pos_encoding=True)
            h = vision.pre_layrnorm(h)
            outs = []
            for i, layer in enumerate(vision.encoder.layers[: max(layers) + 1]):
                h = layer(h, None)
                if i in layers:
                    outs.append(h)
            return tuple(outs)

    class TextEncoder(Wrapper):
        def forward(self, input_ids, attention_mask):
            return self.model.clip.get_text_features(input_ids=input_ids, attention_mask=attention_mask).pooler_output

    class Decoder(Wrapper):
        """One image's activations + P prompt embeddings -> P logit maps.

        CLIPSegDecoder.forward, step for step, except that the `reduces` projections run once on
        the single image's (1, N, D) activations and the prompt axis appears by broadcasting at
        the FiLM step: reduce is per token, so this equals reducing P expanded copies, at 1/P of
        the cost and without materialising P copies of (N, D). The parity tests hold it to the
        reference model's logits.
        """

        def forward(self, *args):
            *acts, cond = args
            dec = self.model.decoder
            output = None
            for i, (act, layer, reduce) in enumerate(zip(acts[::-1], dec.layers, dec.reduces, strict=True)):
                reduced = reduce(act)
                output = reduced if output is None else reduced + output
                if i == dec.conditional_layer:
                    output = dec.film_mul(cond) * output.permute(1, 0, 2) + dec.film_add(cond)
                    output = output.permute(1, 0, 2)
                output = layer(output, attention_mask=None)
            output = output[:, 1:, :].transpose(1, 2)
            side = int(math.sqrt(output.shape[2]))
            output = output.reshape(cond.shape[0], output.shape[1], side, side)
            return dec.transposed_convolution(output).squeeze(1)

    class Single(Wrapper):
        def forward(self, input_ids, attention_mask, pixel_values):
            return self.model(input_ids=input_ids, pixel_values=pixel_values, attention_mask=attention_mask).logits

    return ImageEncoder().eval(), TextEncoder().eval(), Decoder().eval(), Single().eval()


def export_model(
    model,
    processor,
    vocab: dict[str, int],
    merges: list[tuple[str, str]],
    info: dict[str, Any],
    out: Path,
    *,
    int8: bool = False,
    single: bool = False,
    opset: int = DEFAULT_OPSET,
) -> BundleInfo:
    """Write the bundle (three graphs, tokenizer.json, model.json; clipseg.onnx with `single`) to `out`."""
    import onnx
    import torch
    import transformers

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pre = _processor_values(processor)
    h, w = pre["input_size"]
    cfg = model.config
    n_layers = len(cfg.extract_layers)
    image_enc, text_enc, decoder, single_graph = _wrappers(model)

    pixel = torch.randn(1, 3, h, w)
    ids = torch.full((2, 77), vocab["<|endoftext|>"], dtype=torch.long)
    ids[:, 0] = vocab["<|startoftext|>"]
    ids[:, 1] = 5
    mask = torch.zeros_like(ids)
    mask[:, :3] = 1
    act_names = [f"act_{i}" for i in range(n_layers)]
    with torch.no_grad():
        acts = image_enc(pixel)
        cond = text_enc(ids, mask)

    work = Path(tempfile.mkdtemp(prefix="clipseg-export-")) if int8 else out
    try:
        # the tracer warns about shape-dependent Python branches; every shape that varies at run
        # time (the prompt axis) is declared dynamic and the parity tests cover P = 1 and 4
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                image_enc,
                (pixel,),
                str(work / IMAGE_ENCODER),
                input_names=["pixel_values"],
                output_names=act_names,
                dynamic_axes=None,
                opset_version=opset,
                dynamo=False,
            )
            torch.onnx.export(
                text_enc,
                (ids, mask),
                str(work / TEXT_ENCODER),
                input_names=["input_ids", "attention_mask"],
                output_names=["cond"],
                dynamic_axes={
                    "input_ids": {0: "prompts"},
                    "attention_mask": {0: "prompts"},
                    "cond": {0: "prompts"},
                },
                opset_version=opset,
                dynamo=False,
            )
            torch.onnx.export(
                decoder,
                (*acts, cond),
                str(work / DECODER),
                input_names=[*act_names, "cond"],
                output_names=["logits"],
                dynamic_axes={"cond": {0: "prompts"}, "logits": {0: "prompts"}},
                opset_version=opset,
                dynamo=False,
            )
            if single:
                torch.onnx.export(
                    single_graph,
                    (ids, mask, pixel.expand(2, -1, -1, -1).contiguous()),
                    str(work / SINGLE),
                    input_names=["input_ids", "attention_mask", "pixel_values"],
                    output_names=["logits"],
                    dynamic_axes={k: {0: "batch"} for k in ("input_ids", "attention_mask", "pixel_values", "logits")},
                    opset_version=opset,
                    dynamo=False,
                )
        graphs = [IMAGE_ENCODER, TEXT_ENCODER, DECODER] + ([SINGLE] if single else [])
        for name in graphs:
            onnx.checker.check_model(str(work / name))
        if int8:
            for name in graphs:
                quantize_graph(work / name, out / name)
    finally:
        if int8:
            shutil.rmtree(work, ignore_errors=True)

    write_tokenizer_json(vocab, merges, out / TOKENIZER)
    bundle = BundleInfo(
        source=info["source"],
        weights=info["weights"],
        tokenizer_source=info["tokenizer_source"],
        extract_layers=list(cfg.extract_layers),
        patch_size=int(cfg.vision_config.patch_size),
        projection_dim=int(cfg.projection_dim),
        opset=opset,
        precision="int8" if int8 else "fp32",
        has_single_graph=single,
        versions={
            "torch": torch.__version__,
            "transformers": transformers.__version__,
            "onnx": onnx.__version__,
        },
        **pre,
    )
    (out / MODEL_JSON).write_text(bundle.model_dump_json(indent=2))
    return bundle


def quantize_graph(src: Path, dst: Path, *, per_channel: bool = False) -> None:
    """onnxruntime dynamic quantisation: int8 weights, activations quantised at run time.

    Only MatMul/Gemm are quantised: that is where the transformer's cost is (QKV, MLP); dynamic
    ConvInteger on CPU is slower than the fp32 Conv it replaces (measured in bench/see.py notes).
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(
        str(src),
        str(dst),
        weight_type=QuantType.QInt8,
        per_channel=per_channel,
        op_types_to_quantize=["MatMul", "Gemm"],
    )


def quantize_bundle(src: Path, dst: Path, *, per_channel: bool = False) -> BundleInfo:
    """An int8 copy of the fp32 bundle `src` in `dst` (onnxruntime only; no torch needed).

    Every `*.onnx` in `src` is quantised, not only the graphs the exporter names: a single graph
    dropped in by hand (the community export, docs/models.md) gets its int8 twin for bench/see.py.
    """
    from explorer.see.bundle import read_bundle

    src, dst = Path(src), Path(dst)
    info = read_bundle(src, (IMAGE_ENCODER, TEXT_ENCODER, DECODER, TOKENIZER))
    if info.precision != "fp32":
        raise ExportError(f"{src} is already {info.precision}")
    dst.mkdir(parents=True, exist_ok=True)
    graphs = sorted(p.name for p in src.glob("*.onnx") if p.is_file())
    for name in graphs:
        quantize_graph(src / name, dst / name, per_channel=per_channel)
    shutil.copyfile(src / TOKENIZER, dst / TOKENIZER)
    info = info.model_copy(update={"precision": "int8"})
    (dst / MODEL_JSON).write_text(info.model_dump_json(indent=2))
    return info


def export(
    out: Path,
    source: str | None = None,
    *,
    random_init: bool = False,
    tiny: bool = False,
    int8: bool = False,
    single: bool = False,
    bpe_vocab: Path | None = None,
    seed: int = 0,
    opset: int = DEFAULT_OPSET,
) -> BundleInfo:
    """`explorer model export`: load the source, write the bundle to `out`."""
    model, processor, vocab, merges, info = load_source(
        source, random_init=random_init, tiny=tiny, bpe_vocab=bpe_vocab, seed=seed
    )
    return export_model(model, processor, vocab, merges, info, out, int8=int8, single=single, opset=opset)
