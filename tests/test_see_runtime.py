"""See run-time pieces that need no torch: input checks, bundle validation, logits -> confidences."""

from __future__ import annotations

import numpy as np
import pytest

from explorer.see.bundle import MODEL_JSON, BundleError, BundleInfo, read_bundle
from explorer.see.clipseg import ClipSegOnnx, logits_to_confidence
from explorer.see.segmenter import SegmenterInputError, check_inputs


def test_logits_to_confidence_is_sigmoid_of_resized_logits():
    logits = np.array([[[-3.0, 0.0], [2.0, 50.0]]], dtype=np.float32)
    same = logits_to_confidence(logits, 2, 2)
    np.testing.assert_allclose(same, 1 / (1 + np.exp(-logits)), rtol=1e-6)
    big = logits_to_confidence(np.full((2, 4, 4), -200.0, np.float32), 8, 6)
    assert big.shape == (2, 8, 6) and big.dtype == np.float32 and np.all(big == 0.0)
    # a left-to-right ramp stays a ramp after upsampling, so the sigmoid is taken after resizing
    ramp = np.tile(np.linspace(-4, 4, 8, dtype=np.float32), (8, 1))[None]
    up = logits_to_confidence(ramp, 16, 32)
    assert np.all(np.diff(up[0, 0]) >= 0) and up[0, 0, 0] < 0.05 and up[0, 0, -1] > 0.95
    with pytest.raises(ValueError, match=r"\(P, h, w\)"):
        logits_to_confidence(np.zeros((4, 4), np.float32), 4, 4)


def test_check_inputs():
    img = np.zeros((4, 5, 3), np.uint8)
    assert check_inputs(img, ("a", "b")) == ["a", "b"]
    for bad, match in [
        (np.zeros((4, 5, 3), np.float32), "uint8"),
        (np.zeros((4, 5), np.uint8), r"\(H, W, 3\)"),
        (np.zeros((4, 5, 4), np.uint8), r"\(H, W, 3\)"),
        (np.zeros((0, 5, 3), np.uint8), "empty"),
        ([[0]], "numpy array"),
    ]:
        with pytest.raises(SegmenterInputError, match=match):
            check_inputs(bad, ["rock"])
    with pytest.raises(SegmenterInputError, match="at least one"):
        check_inputs(img, [])
    with pytest.raises(SegmenterInputError, match="non-empty string"):
        check_inputs(img, ["ok", 3])
    assert issubclass(SegmenterInputError, ValueError)


def _info(**kw) -> BundleInfo:
    base = dict(
        source="x",
        weights="random",
        input_size=(352, 352),
        image_mean=(0.5, 0.5, 0.5),
        image_std=(0.5, 0.5, 0.5),
        rescale_factor=1 / 255,
        resample=2,
        extract_layers=[3, 6, 9],
        patch_size=16,
        projection_dim=512,
        opset=17,
        precision="fp32",
        tokenizer_source="t",
    )
    return BundleInfo(**{**base, **kw})


def test_bundle_validation(tmp_path):
    with pytest.raises(BundleError, match="not a folder"):
        read_bundle(tmp_path / "absent", ())
    with pytest.raises(BundleError, match="no model.json"):
        read_bundle(tmp_path, ())
    (tmp_path / MODEL_JSON).write_text(_info().model_dump_json())
    assert read_bundle(tmp_path, ()).extract_layers == [3, 6, 9]
    with pytest.raises(BundleError, match="missing image_encoder.onnx"):
        ClipSegOnnx(tmp_path)
    (tmp_path / MODEL_JSON).write_text(_info(format_version=99).model_dump_json())
    with pytest.raises(BundleError, match="format 99"):
        read_bundle(tmp_path, ())


def test_run_see_with_the_oracle_names_the_backend():
    from explorer.config import SeeConfig
    from explorer.see.oracle import OracleSegmenter
    from explorer.see.stage import run_see

    cfg = SeeConfig(a_min_px=50)
    labels = np.zeros((120, 160), np.int32)
    labels[10:60, 10:70] = 1  # magnesite
    labels[70:110, 90:150] = 2  # iron
    image = np.full((120, 160, 3), 60, np.uint8)
    seg = OracleSegmenter({1: "magnesite", 2: "iron"}, cfg)
    res = run_see(seg, image, cfg, labels=labels)
    assert res.segmenter == "oracle" and res.prompts == ("white mineral", "iron vein")
    assert res.confidence.shape == (2, 120, 160) and res.labels.dtype == np.int32
    # the deposit cores come out as their prompt's class and as one instance each
    assert res.labels[35, 40] == 1 and res.labels[90, 120] == 2 and res.labels[5, 150] == 0
    assert res.instances[35, 40] != res.instances[90, 120] and res.instances[35, 40] > 0
    assert res.pixel_confidence.shape == (120, 160)


def test_the_segmenter_factory_says_what_each_backend_needs():
    from explorer.config import load_config
    from explorer.inputs import InputError, make_segmenter

    with pytest.raises(InputError, match="--model DIR"):
        make_segmenter(load_config(None, ["see.segmenter=clipseg"]), None)
    with pytest.raises(InputError, match="ground_truth.json"):
        make_segmenter(load_config(None, []), None)


def test_sessions_take_cuda_first_when_this_onnxruntime_has_it(monkeypatch, tmp_path):
    """The default provider list puts CUDA first; `make_session` keeps it when the installed
    onnxruntime offers it (onnxruntime-gpu) and drops it, keeping CPU, when it does not."""
    import onnxruntime as ort

    from explorer.config import SeeConfig
    from explorer.see.clipseg import make_session

    made = []

    class FakeSession:
        def __init__(self, path, sess_options, providers):
            made.append((path, sess_options.intra_op_num_threads, providers))

    monkeypatch.setattr(ort, "InferenceSession", FakeSession)
    defaults = SeeConfig().providers
    assert defaults[0] == "CUDAExecutionProvider" and "CPUExecutionProvider" in defaults
    gpu_build = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    monkeypatch.setattr(ort, "get_available_providers", lambda: gpu_build)
    make_session(tmp_path / "g.onnx", 3, defaults)
    assert made[-1] == (
        str(tmp_path / "g.onnx"),
        3,
        ["CUDAExecutionProvider", "CPUExecutionProvider"],
    )
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CPUExecutionProvider"])
    make_session(tmp_path / "g.onnx", 3, defaults)
    assert made[-1][2] == ["CPUExecutionProvider"]
