"""CLIPSeg through onnxruntime: the three-graph backend and the single-graph reference backend.

Both read a model bundle (see `explorer.see.bundle`) and share the reference preprocessing:
resize to the model input (PIL, the processor's own filter, as the reference CLIPSegProcessor does),
rescale, normalise with the mean/std recorded from the source's processor config, NCHW. Logits
(P, 352, 352) are resized bilinearly back to the image's (H, W) and passed through a sigmoid.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from explorer.config import SeeConfig
from explorer.see.bundle import (
    DECODER,
    IMAGE_ENCODER,
    SINGLE,
    TEXT_ENCODER,
    TOKENIZER,
    BundleError,
    BundleInfo,
    read_bundle,
)
from explorer.see.segmenter import check_inputs
from explorer.see.tokenizer import ClipTokenizer


def preprocess(image: np.ndarray, info: BundleInfo) -> np.ndarray:
    """uint8 (H, W, 3) RGB -> float32 (1, 3, h, w) model input, as CLIPSegProcessor computes it."""
    from PIL import Image

    h, w = info.input_size
    resized = Image.fromarray(image).resize((w, h), resample=Image.Resampling(info.resample))
    x = np.asarray(resized, dtype=np.float32) * np.float32(info.rescale_factor)
    x -= np.asarray(info.image_mean, dtype=np.float32)
    x /= np.asarray(info.image_std, dtype=np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def logits_to_confidence(logits: np.ndarray, height: int, width: int) -> np.ndarray:
    """float32 (P, h, w) logits -> float32 (P, height, width) sigmoid confidences in [0, 1].

    Logits are resized (bilinear, pixel-centre aligned) before the sigmoid, so the map is the
    model's own decision boundary at full resolution rather than a blurred probability.
    """
    logits = np.asarray(logits, dtype=np.float32)
    if logits.ndim == 4 and logits.shape[1] == 1:
        logits = logits[:, 0]
    if logits.ndim != 3:
        raise ValueError(f"logits must be (P, h, w), got {logits.shape}")
    out = np.empty((logits.shape[0], height, width), dtype=np.float32)
    for p in range(logits.shape[0]):
        cv2.resize(logits[p], (width, height), dst=out[p], interpolation=cv2.INTER_LINEAR)
    # in-place sigmoid: at 8 prompts x 1280x720 temporaries would be 30 MB each
    with np.errstate(over="ignore"):
        np.negative(out, out=out)
        np.exp(out, out=out)
        out += 1.0
        np.reciprocal(out, out=out)
    return out


def make_session(
    path: Path, intra_op_threads: int, providers: list[str], allow_spinning: bool = True, flush_denormals: bool = False
):
    """An onnxruntime session on the first available of `providers` (unavailable ones skipped)."""
    import onnxruntime as ort

    available = set(ort.get_available_providers())
    chosen = [p for p in providers if p in available]
    if not chosen:
        raise BundleError(f"none of the providers {providers} is available (have {sorted(available)})")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = intra_op_threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if flush_denormals:
        # Softmax over widely spread attention scores runs ~10x slower on denormal intermediates;
        # off by default because it changes the floating-point mode of the calling thread too.
        opts.add_session_config_entry("session.set_denormal_as_zero", "1")
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
    return ort.InferenceSession(str(path), sess_options=opts, providers=chosen)


class _OnnxBackend:
    need: tuple[str, ...] = ()

    def __init__(
        self,
        model_dir: Path,
        config: SeeConfig | None = None,
        *,
        intra_op_threads: int | None = None,
        providers: list[str] | None = None,
    ):
        config = config or SeeConfig()
        self.model_dir = Path(model_dir)
        self.info = read_bundle(self.model_dir, (*self.need, TOKENIZER))
        self.intra_op_threads = intra_op_threads or config.intra_op_threads
        self.providers = list(providers or config.providers)
        self.allow_spinning = config.allow_spinning
        self.flush_denormals = config.flush_denormals
        self.tokenizer = ClipTokenizer(self.model_dir / TOKENIZER)

    @property
    def description(self) -> str:
        """What made the confidences, as every output names it: backend, weights' source, precision
        (random weights said so: their masks mean nothing)."""
        weights = "" if self.info.weights == "pretrained" else ", RANDOM weights"
        return f"{self.name} ({self.info.source}, {self.info.precision}{weights})"

    def _session(self, name: str):
        return make_session(
            self.model_dir / name, self.intra_op_threads, self.providers, self.allow_spinning, self.flush_denormals
        )


class ClipSegOnnx(_OnnxBackend):
    """Three-graph CLIPSeg: per frame one image encoding and one decode batched over the P prompts.

    Prompt embeddings (float32 (E,), E = projection_dim) are computed on first use and cached for
    the object's life, so a mission's fixed prompt list costs the text encoder once.
    """

    name = "clipseg-onnx"
    need = (IMAGE_ENCODER, TEXT_ENCODER, DECODER)

    def __init__(
        self,
        model_dir: Path,
        config: SeeConfig | None = None,
        *,
        intra_op_threads: int | None = None,
        providers: list[str] | None = None,
    ):
        super().__init__(model_dir, config, intra_op_threads=intra_op_threads, providers=providers)
        self._image = self._session(IMAGE_ENCODER)
        self._text = self._session(TEXT_ENCODER)
        self._decoder = self._session(DECODER)
        self._act_names = [o.name for o in self._image.get_outputs()]
        self._embeddings: dict[str, np.ndarray] = {}

    @property
    def execution_providers(self) -> list[str]:
        return self._image.get_providers()

    def embed_prompts(self, prompts: list[str]) -> np.ndarray:
        """P prompts -> float32 (P, E) conditional embeddings; new prompts encoded in one batch."""
        missing = [p for p in dict.fromkeys(prompts) if p not in self._embeddings]
        if missing:
            ids, mask = self.tokenizer.encode(missing)
            cond = self._text.run(None, {"input_ids": ids, "attention_mask": mask})[0]
            for p, e in zip(missing, cond, strict=True):
                self._embeddings[p] = e
        return np.stack([self._embeddings[p] for p in prompts])

    def encode_image(self, image: np.ndarray) -> list[np.ndarray]:
        """uint8 (H, W, 3) -> the decoder's CLIP activations, float32 (1, 1+N, D) each."""
        return self._image.run(None, {"pixel_values": preprocess(image, self.info)})

    def decode(self, activations: list[np.ndarray], embeddings: np.ndarray) -> np.ndarray:
        """Activations of one image + (P, E) embeddings -> float32 (P, h, w) logits at model resolution."""
        feed = dict(zip(self._act_names, activations, strict=True))
        feed["cond"] = np.ascontiguousarray(embeddings, dtype=np.float32)
        return self._decoder.run(None, feed)[0]

    def segment_logits(self, image: np.ndarray, prompts: list[str]) -> np.ndarray:
        """Like `segment` but returns the raw (P, h, w) logits at model resolution."""
        prompts = check_inputs(image, prompts)
        return self.decode(self.encode_image(image), self.embed_prompts(prompts))

    def segment(self, image: np.ndarray, prompts: list[str]) -> np.ndarray:
        """uint8 (H, W, 3) RGB + P prompts -> float32 (P, H, W) confidences in [0, 1]."""
        logits = self.segment_logits(image, prompts)
        return logits_to_confidence(logits, image.shape[0], image.shape[1])


class ClipSegOnnxSingle(_OnnxBackend):
    """The reference usage: one single-graph forward pass per prompt, the image repeated P times.

    Takes the community single-graph export (inputs `input_ids`, `attention_mask`, `pixel_values`,
    output `logits`) placed in a bundle folder as `clipseg.onnx` (or `graph=` another file name),
    or the one `explorer model export --single` writes. Kept as the baseline of bench/see.py.
    """

    name = "clipseg-onnx-single"
    need = ()

    def __init__(
        self,
        model_dir: Path,
        config: SeeConfig | None = None,
        *,
        graph: str = SINGLE,
        intra_op_threads: int | None = None,
        providers: list[str] | None = None,
    ):
        super().__init__(model_dir, config, intra_op_threads=intra_op_threads, providers=providers)
        if not (self.model_dir / graph).is_file():
            raise BundleError(f"{self.model_dir}: missing {graph} (export with --single)")
        self._session_single = self._session(graph)
        names = {i.name for i in self._session_single.get_inputs()}
        if not {"input_ids", "attention_mask", "pixel_values"} <= names:
            raise BundleError(f"{graph}: inputs {sorted(names)}, expected input_ids, attention_mask, pixel_values")

    def segment_logits(self, image: np.ndarray, prompts: list[str]) -> np.ndarray:
        prompts = check_inputs(image, prompts)
        ids, mask = self.tokenizer.encode(prompts)
        pixel = np.repeat(preprocess(image, self.info), len(prompts), axis=0)
        logits = self._session_single.run(
            ["logits"], {"input_ids": ids, "attention_mask": mask, "pixel_values": pixel}
        )[0]
        return logits.reshape(len(prompts), *logits.shape[-2:])

    def segment(self, image: np.ndarray, prompts: list[str]) -> np.ndarray:
        """uint8 (H, W, 3) RGB + P prompts -> float32 (P, H, W) confidences in [0, 1]."""
        logits = self.segment_logits(image, prompts)
        return logits_to_confidence(logits, image.shape[0], image.shape[1])
