"""CLIPSeg ONNX bundle: parity with transformers on the same random weights, runtime behaviour, misuse.

The tiny bundle is built once per session from a tiny random-weight CLIPSeg (offline); the
full-size reference configuration is checked in the slow suite.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="export tests need the [export] extra (torch)")
pytest.importorskip("transformers", reason="export tests need the [export] extra (transformers)")

from explorer.config import SeeConfig  # noqa: E402
from explorer.see.bundle import BundleError, BundleInfo  # noqa: E402
from explorer.see.clipseg import ClipSegOnnx, ClipSegOnnxSingle, preprocess  # noqa: E402
from explorer.see.segmenter import Segmenter, SegmenterInputError  # noqa: E402
from explorer_tools.clipseg_export import REFERENCE_PREPROCESSOR, export_model, load_source  # noqa: E402

PROMPTS4 = ["white mineral", "iron vein", "magnesite", "a photo of rock"]


def _image(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A smooth synthetic RGB frame (gradients + blobs), uint8 (h, w, 3)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([xx / w * 200, yy / h * 180, (xx + yy) / (h + w) * 150], axis=-1)
    img += rng.normal(0, 20, (h, w, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


class Reference:
    """transformers' own pipeline on the same weights: CLIPTokenizer + the PIL ViT processor + model."""

    def __init__(self, model, vocab, merges, folder: Path):
        from transformers import CLIPTokenizer
        from transformers.models.vit.image_processing_pil_vit import ViTImageProcessorPil

        folder.mkdir(parents=True, exist_ok=True)
        (folder / "vocab.json").write_text(json.dumps(vocab))
        (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n")
        self.tokenizer = CLIPTokenizer.from_pretrained(str(folder))
        self.processor = ViTImageProcessorPil(**REFERENCE_PREPROCESSOR)
        self.model = model

    def logits(self, image: np.ndarray, prompts: list[str]) -> np.ndarray:
        text = self.tokenizer(prompts, padding="max_length", max_length=77, return_tensors="pt")
        pixel = self.processor([image] * len(prompts), return_tensors="pt")["pixel_values"]
        with torch.no_grad():
            out = self.model(
                input_ids=text["input_ids"],
                attention_mask=text["attention_mask"],
                pixel_values=pixel,
            )
        return out.logits.reshape(len(prompts), *out.logits.shape[-2:]).numpy()


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    model, processor, vocab, merges, info = load_source(tiny=True, seed=0)
    out = tmp_path_factory.mktemp("tiny_bundle")
    export_model(model, processor, vocab, merges, info, out, single=True)
    ref = Reference(model, vocab, merges, tmp_path_factory.mktemp("tiny_vocab"))
    return {
        "dir": out,
        "model": model,
        "processor": processor,
        "vocab": vocab,
        "merges": merges,
        "ref": ref,
    }


def _close(a: np.ndarray, b: np.ndarray, tol: float = 1e-3) -> float:
    """ONNX logits `a` vs reference logits `b`: within `tol` absolute, and within 0.1 % of the
    reference's spread, so the check stays discriminative whatever the random weights' scale."""
    assert a.shape == b.shape, (a.shape, b.shape)
    err = float(np.abs(a - b).max())
    spread = float(b.std())
    assert spread > 0, "reference logits are constant: the check would be vacuous"
    assert err <= tol, f"max |onnx - torch| = {err:.2e} > {tol:.0e} (max |ref| = {np.abs(b).max():.3g})"
    assert err <= 1e-3 * spread, f"max |onnx - torch| = {err:.2e} > 0.1% of the logits' std {spread:.3g}"
    return err


def test_model_json_records_processor_values(tiny):
    info = BundleInfo.model_validate_json((tiny["dir"] / "model.json").read_text())
    assert info.input_size == (352, 352)
    assert info.image_mean == pytest.approx(tuple(tiny["processor"].image_mean))
    assert info.image_std == pytest.approx(tuple(tiny["processor"].image_std))
    assert info.extract_layers == [1, 2, 3]
    assert info.precision == "fp32" and info.weights == "random" and info.has_single_graph


def test_preprocess_matches_reference_processor(tiny):
    seg = ClipSegOnnx(tiny["dir"])
    for h, w in [(480, 640), (200, 150)]:
        img = _image(h, w, seed=h)
        ref = tiny["processor"](img, return_tensors="np")["pixel_values"]
        np.testing.assert_allclose(preprocess(img, seg.info), ref, atol=1e-5)


@pytest.mark.parametrize("prompts", [PROMPTS4[:1], PROMPTS4], ids=["P1", "P4"])
def test_three_graph_parity_tiny(tiny, prompts):
    seg = ClipSegOnnx(tiny["dir"])
    img = _image(480, 640)
    _close(seg.segment_logits(img, prompts), tiny["ref"].logits(img, prompts))


@pytest.mark.parametrize("prompts", [PROMPTS4[:1], PROMPTS4], ids=["P1", "P4"])
def test_single_graph_parity_tiny(tiny, prompts):
    seg = ClipSegOnnxSingle(tiny["dir"])
    img = _image(240, 320, seed=3)
    _close(seg.segment_logits(img, prompts), tiny["ref"].logits(img, prompts))


def _community_layout_graph(model, path: Path) -> None:
    """A single graph laid out like the community export of this model rather than ours: its own
    file name, inputs in another order with batch and sequence axes dynamic, and an extra output
    ahead of `logits` (the conditional embedding), so `logits` must be asked for by name."""

    class Community(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.model = model

        def forward(self, input_ids, pixel_values, attention_mask):
            out = self.model(input_ids=input_ids, pixel_values=pixel_values, attention_mask=attention_mask)
            return out.conditional_embeddings, out.logits

    ids = torch.full((2, 77), 2, dtype=torch.long)
    ids[:, 0] = 0
    mask = torch.ones_like(ids)
    pixel = torch.randn(2, 3, 352, 352)
    axes = {"input_ids": {0: "batch", 1: "sequence"}, "attention_mask": {0: "batch", 1: "sequence"}}
    axes |= {k: {0: "batch"} for k in ("pixel_values", "logits", "conditional_embeddings")}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            Community().eval(),
            (ids, pixel, mask),
            str(path),
            input_names=["input_ids", "pixel_values", "attention_mask"],
            output_names=["conditional_embeddings", "logits"],
            dynamic_axes=axes,
            opset_version=17,
            dynamo=False,
        )


def test_single_backend_takes_a_community_layout_graph(tiny, tmp_path):
    """ClipSegOnnxSingle on a third-party single graph placed in a bundle folder by hand (what
    docs/models.md tells a user to do with the published export): same logits as transformers,
    and quantize_bundle gives it an int8 twin for bench/see.py."""
    import shutil

    from explorer_tools.clipseg_export import quantize_bundle

    folder = tmp_path / "community"
    folder.mkdir()
    for name in ("image_encoder.onnx", "text_encoder.onnx", "decoder.onnx", "tokenizer.json"):
        shutil.copyfile(tiny["dir"] / name, folder / name)
    info = BundleInfo.model_validate_json((tiny["dir"] / "model.json").read_text())
    (folder / "model.json").write_text(info.model_copy(update={"has_single_graph": False}).model_dump_json())
    _community_layout_graph(tiny["model"], folder / "model.onnx")
    with pytest.raises(BundleError, match="missing clipseg.onnx"):
        ClipSegOnnxSingle(folder)
    seg = ClipSegOnnxSingle(folder, graph="model.onnx")
    img = _image(240, 320, seed=5)
    for prompts in (PROMPTS4[:1], PROMPTS4):
        _close(seg.segment_logits(img, prompts), tiny["ref"].logits(img, prompts))
    q = tmp_path / "community-int8"
    quantize_bundle(folder, q)
    a = seg.segment_logits(img, PROMPTS4)
    b = ClipSegOnnxSingle(q, graph="model.onnx").segment_logits(img, PROMPTS4)
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.95


def test_segment_output_contract_and_cache(tiny):
    seg = ClipSegOnnx(tiny["dir"], SeeConfig(intra_op_threads=1))
    assert isinstance(seg, Segmenter) and seg.name == "clipseg-onnx"
    # what every message downstream says made its labels: a random-weight model says so
    assert seg.description == "clipseg-onnx (tiny-random-init, fp32, RANDOM weights)"
    img = _image(123, 257)
    conf = seg.segment(img, PROMPTS4[:2])
    assert conf.shape == (2, 123, 257) and conf.dtype == np.float32
    assert conf.min() >= 0.0 and conf.max() <= 1.0
    assert set(seg._embeddings) == set(PROMPTS4[:2])
    # a prompt's embedding is the same alone or batched with others (cache is per prompt)
    e_batched = seg.embed_prompts(PROMPTS4)
    fresh = ClipSegOnnx(tiny["dir"])
    np.testing.assert_allclose(e_batched[3], fresh.embed_prompts([PROMPTS4[3]])[0], atol=1e-5)
    # order of prompts permutes the maps and nothing else
    rev = seg.segment(img, PROMPTS4[:2][::-1])
    np.testing.assert_allclose(rev[::-1], conf, atol=1e-6)


class _Counting:
    """An onnxruntime session stand-in that counts `run` calls and the batch of each."""

    def __init__(self, session):
        self.session, self.batches = session, []

    def run(self, names, feed):
        self.batches.append({k: v.shape[0] for k, v in feed.items()})
        return self.session.run(names, feed)


def test_one_image_encoding_and_one_batched_decode_per_frame(tiny):
    """Per frame: the image encoder once, the decoder once over all P prompts, the text encoder
    never again for prompts already embedded; thread count from SeeConfig reaches the sessions."""
    seg = ClipSegOnnx(tiny["dir"], SeeConfig(intra_op_threads=1))
    for sess in (seg._image, seg._text, seg._decoder):
        assert sess.get_session_options().intra_op_num_threads == 1
    seg._image, seg._text, seg._decoder = (_Counting(s) for s in (seg._image, seg._text, seg._decoder))
    img = _image(90, 120)
    seg.segment(img, PROMPTS4[:3])
    assert seg._text.batches == [{"input_ids": 3, "attention_mask": 3}]  # one batch of 3 prompts
    for _ in range(2):
        seg.segment(img, PROMPTS4[:3])
    seg.segment(img, PROMPTS4)  # one new prompt: only it goes through the text encoder
    assert seg._text.batches[1:] == [{"input_ids": 1, "attention_mask": 1}]
    assert seg._image.batches == [{"pixel_values": 1}] * 4
    assert [b["cond"] for b in seg._decoder.batches] == [3, 3, 3, 4]
    assert all(b["act_0"] == 1 for b in seg._decoder.batches)  # activations not repeated per prompt


def test_run_time_imports_neither_transformers_nor_torch(tiny):
    """Segmenting with a bundle needs onnxruntime and tokenizers only (checked in a fresh process)."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from explorer.see import ClipSegOnnx, ClipSegOnnxSingle\n"
        f"d = {str(tiny['dir'])!r}\n"
        "img = np.zeros((40, 50, 3), np.uint8)\n"
        "assert ClipSegOnnx(d).segment(img, ['iron vein', 'magnesite']).shape == (2, 40, 50)\n"
        "assert ClipSegOnnxSingle(d).segment(img, ['iron vein']).shape == (1, 40, 50)\n"
        "bad = sorted(m for m in ('torch', 'transformers') if m in sys.modules)\n"
        "assert not bad, bad\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]


def test_int8_bundle_runs_and_tracks_fp32(tiny, tmp_path):
    from explorer_tools.clipseg_export import quantize_bundle

    q = tmp_path / "int8"
    assert quantize_bundle(tiny["dir"], q).precision == "int8"
    assert ClipSegOnnxSingle(q).info.precision == "int8"
    img = _image(240, 320)
    a = ClipSegOnnx(tiny["dir"]).segment_logits(img, PROMPTS4)
    b = ClipSegOnnx(q).segment_logits(img, PROMPTS4)
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.95


def test_misuse_raises_clear_errors(tiny):
    seg = ClipSegOnnx(tiny["dir"])
    img = _image(32, 32)
    with pytest.raises(SegmenterInputError, match="at least one prompt"):
        seg.segment(img, [])
    with pytest.raises(SegmenterInputError, match="uint8"):
        seg.segment(img.astype(np.float32), ["rock"])
    with pytest.raises(SegmenterInputError, match=r"\(H, W, 3\)"):
        seg.segment(img[..., 0], ["rock"])
    with pytest.raises(SegmenterInputError, match="list of strings"):
        seg.segment(img, "rock")
    with pytest.raises(SegmenterInputError, match="non-empty"):
        seg.segment(img, ["rock", " "])
    with pytest.raises(BundleError, match="not a folder"):
        ClipSegOnnx(tiny["dir"] / "nope")
    with pytest.raises(BundleError, match="none of the providers"):
        ClipSegOnnx(tiny["dir"], providers=["NoSuchExecutionProvider"])
    # unavailable providers are skipped, not fatal
    ok = ClipSegOnnx(tiny["dir"], providers=["NoSuchExecutionProvider", "CPUExecutionProvider"])
    assert ok.execution_providers == ["CPUExecutionProvider"]


def test_cli_export_from_local_save_pretrained_folder_is_the_same_path(tiny, tmp_path):
    """`--source FOLDER` (the hub code path, offline) reproduces the tiny bundle exactly."""
    from transformers import CLIPTokenizer
    from typer.testing import CliRunner

    from explorer.cli import app

    src = tmp_path / "hf"
    tiny["model"].save_pretrained(src)
    tiny["processor"].save_pretrained(src)
    CLIPTokenizer.from_pretrained(str(tiny["ref"].tokenizer.name_or_path)).save_pretrained(src)
    out = tmp_path / "bundle"
    result = CliRunner().invoke(app, ["model", "export", "--source", str(src), "--out", str(out)])
    assert result.exit_code == 0, result.output
    info = BundleInfo.model_validate_json((out / "model.json").read_text())
    assert info.source == str(src) and info.weights == "pretrained"
    img = _image(100, 140)
    a = ClipSegOnnx(out).segment_logits(img, PROMPTS4)
    b = ClipSegOnnx(tiny["dir"]).segment_logits(img, PROMPTS4)
    np.testing.assert_allclose(a, b, atol=1e-4)
    ids_a = ClipSegOnnx(out).tokenizer.encode(PROMPTS4)[0]
    np.testing.assert_array_equal(ids_a, ClipSegOnnx(tiny["dir"]).tokenizer.encode(PROMPTS4)[0])


def test_cli_tiny_int8_export(tmp_path):
    from typer.testing import CliRunner

    from explorer.cli import app

    out = tmp_path / "tiny-int8"
    result = CliRunner().invoke(app, ["model", "export", "--tiny", "--int8", "--out", str(out)])
    assert result.exit_code == 0, result.output
    seg = ClipSegOnnx(out)
    assert seg.info.precision == "int8" and seg.info.source == "tiny-random-init"
    conf = seg.segment(_image(60, 80), PROMPTS4[:3])
    assert conf.shape == (3, 60, 80) and np.isfinite(conf).all()


def test_cli_rejects_conflicting_sources(tmp_path):
    from typer.testing import CliRunner

    from explorer.cli import app

    result = CliRunner().invoke(app, ["model", "export", "--tiny", "--random-init", "--out", str(tmp_path / "x")])
    assert result.exit_code != 0
    assert "exactly one" in result.output


@pytest.mark.slow
def test_three_graph_parity_full_size(tmp_path_factory):
    """The full-size reference configuration (CIDAS/clipseg-rd64-refined shapes), random weights."""
    model, processor, vocab, merges, info = load_source(random_init=True, seed=1)
    assert model.config.vision_config.patch_size == 16 and model.config.reduce_dim == 64
    assert model.config.extract_layers == [3, 6, 9] and model.config.use_complex_transposed_convolution
    out = tmp_path_factory.mktemp("full_bundle")
    export_model(model, processor, vocab, merges, info, out)
    ref = Reference(model, vocab, merges, tmp_path_factory.mktemp("full_vocab"))
    seg = ClipSegOnnx(out)
    img = _image(480, 640, seed=7)
    for prompts in (PROMPTS4[:1], PROMPTS4):
        _close(seg.segment_logits(img, prompts), ref.logits(img, prompts))
