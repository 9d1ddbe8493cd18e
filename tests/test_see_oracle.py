"""Oracle segmenter: levels of Fig. 5a, imperfections present, determinism by seed."""

from __future__ import annotations

import numpy as np
import pytest

from explorer.config import OracleConfig, SeeConfig
from explorer.see.oracle import OracleSegmenter
from explorer.see.segmenter import Segmenter, SegmenterInputError

H, W = 240, 320
PROMPTS = ["white mineral", "iron vein"]


def _scene(seed: int = 0):
    """A dark rock wall with 6 magnesite and 6 iron deposits and one bright bare-rock patch."""
    rng = np.random.default_rng(seed)
    labels = np.zeros((H, W), np.int32)
    classes = {}
    for d in range(1, 13):
        y, x = rng.integers(0, H - 40), rng.integers(0, W - 50)
        labels[y : y + 35, x : x + 45] = d
        classes[d] = "magnesite" if d % 2 else "iron"
    image = np.full((H, W, 3), 70, np.uint8)
    image[np.isin(labels, [d for d, c in classes.items() if c == "magnesite"])] = 235
    image[200:235, 10:120][labels[200:235, 10:120] == 0] = 225
    return image, labels, classes


CLEAN = dict(
    deposit_conf_std=0,
    pixel_noise_rel_std=0,
    blur_sigma_px=0,
    erode_px=0,
    miss_fraction=0,
    miss_deposit_prob=0,
    false_blob_fraction=0,
    flicker_std=0,
)


def _class_mask(labels, classes, cls):
    return np.isin(labels, [d for d, c in classes.items() if c == cls])


def test_levels_match_fig5a_over_many_frames():
    """Deposit cores (away from the blurred, eroded rim) near 0.6, rock far from deposits near 0.02."""
    from scipy.ndimage import binary_dilation, binary_erosion

    image, labels, classes = _scene()
    oracle = OracleSegmenter(classes)
    assert isinstance(oracle, Segmenter) and oracle.name == "oracle"
    rim = oracle.cfg.erode_px + int(np.ceil(2 * oracle.cfg.blur_sigma_px))
    far_rock = (labels == 0) & ~binary_dilation(labels > 0, iterations=15)
    far_rock[195:240, 0:130] = False  # the bright patch is judged separately
    mineral, rock = [], []
    for _ in range(12):
        conf = oracle.segment(image, PROMPTS, labels=labels)
        for p, cls in enumerate(["magnesite", "iron"]):
            core = binary_erosion(_class_mask(labels, classes, cls), iterations=rim)
            mineral.append(np.median(conf[p][core]))
            rock.append(conf[p][far_rock].mean())
    assert np.mean(mineral) == pytest.approx(0.6, abs=0.05)
    assert np.mean(rock) == pytest.approx(0.02, abs=0.005)


def test_soft_edges():
    image, labels, classes = _scene()
    conf = OracleSegmenter(classes).segment(image, PROMPTS, labels=labels, frame_index=0)
    # intermediate values exist between rock and mineral levels, along the deposit rims
    assert ((conf[0] > 0.1) & (conf[0] < 0.4)).sum() > 500
    sharp = OracleSegmenter(classes, oracle=OracleConfig(**CLEAN)).segment(image, PROMPTS, labels=labels)
    assert ((sharp[0] > 0.1) & (sharp[0] < 0.4)).sum() == 0
    assert conf.min() >= 0 and conf.max() <= 1 and conf.dtype == np.float32


def test_missed_parts_and_missed_deposits():
    image, labels, classes = _scene()
    mag = _class_mask(labels, classes, "magnesite")
    holes = OracleConfig(**{**CLEAN, "miss_fraction": 0.3})
    lost = [
        (
            OracleSegmenter(classes, oracle=holes).segment(image, PROMPTS, labels=labels, frame_index=f)[0][mag] < 0.1
        ).mean()
        for f in range(8)
    ]
    assert 0.1 < np.mean(lost) < 0.5
    gone = OracleSegmenter(classes, oracle=OracleConfig(**{**CLEAN, "miss_deposit_prob": 1.0}))
    assert gone.segment(image, PROMPTS, labels=labels).max() == pytest.approx(0.02)


def test_false_blobs_only_on_bright_rock_for_white_mineral():
    image, labels, classes = _scene()
    blobs = OracleConfig(**{**CLEAN, "false_blob_fraction": 0.3})
    conf = OracleSegmenter(classes, oracle=blobs).segment(image, PROMPTS, labels=labels)
    patch = (slice(205, 230), slice(15, 115))
    bright = conf[0][patch]
    assert 0.1 < np.isclose(bright, 0.45).mean() < 0.6
    assert conf[1][patch].max() == pytest.approx(0.02)  # the iron prompt does not fire on white rock
    dark_rock = (labels == 0) & (image[..., 0] < 100)
    assert conf[0][dark_rock].max() == pytest.approx(0.02)


def test_deterministic_by_seed_and_frame_flicker():
    image, labels, classes = _scene()
    a = OracleSegmenter(classes).segment(image, PROMPTS, labels=labels)
    b = OracleSegmenter(classes).segment(image, PROMPTS, labels=labels)
    np.testing.assert_array_equal(a, b)
    c = OracleSegmenter(classes, oracle=OracleConfig(seed=1)).segment(image, PROMPTS, labels=labels)
    assert np.abs(a - c).max() > 0.05
    oracle = OracleSegmenter(classes)
    f0 = oracle.segment(image, PROMPTS, labels=labels)
    f1 = oracle.segment(image, PROMPTS, labels=labels)
    assert 0 < np.abs(f0 - f1).mean() < 0.1  # flickers, but stays the same scene
    oracle.reset()
    np.testing.assert_array_equal(oracle.segment(image, PROMPTS, labels=labels), f0)


def test_perfect_oracle_config_gives_clean_masks():
    image, labels, classes = _scene()
    clean = OracleConfig(**CLEAN)
    conf = OracleSegmenter(classes, oracle=clean).segment(image, PROMPTS, labels=labels)
    mag = np.isin(labels, [d for d, c in classes.items() if c == "magnesite"])
    np.testing.assert_allclose(conf[0][mag], 0.6, atol=1e-6)
    np.testing.assert_allclose(conf[0][~mag], 0.02, atol=1e-6)


def test_ground_truth_setter_and_errors():
    image, labels, classes = _scene()
    oracle = OracleSegmenter(classes)
    with pytest.raises(SegmenterInputError, match="ground-truth"):
        oracle.segment(image, PROMPTS)
    oracle.set_ground_truth(labels)
    assert oracle.segment(image, PROMPTS).shape == (2, H, W)
    with pytest.raises(SegmenterInputError, match="ground-truth"):
        oracle.segment(image, PROMPTS)  # the setter is one-shot: no silent reuse of an old frame
    with pytest.raises(SegmenterInputError, match="prompt_classes"):
        oracle.segment(image, ["gold"], labels=labels)
    with pytest.raises(SegmenterInputError, match="labels must be"):
        oracle.segment(image, PROMPTS, labels=labels[:10])
    with pytest.raises(SegmenterInputError, match="at least one prompt"):
        oracle.segment(image, [], labels=labels)
    with pytest.raises(ValueError, match="> 0"):
        OracleSegmenter({0: "iron"})
    custom = OracleSegmenter(classes, SeeConfig(prompt_classes={"gold": "iron"}))
    assert custom.segment(image, ["gold"], labels=labels).shape == (1, H, W)


def test_harsh_profile_is_a_worse_model_and_explicit_fields_win():
    from explorer.config import HARSH_ORACLE

    harsh = OracleConfig(profile="harsh")
    for name, value in HARSH_ORACLE.items():
        assert getattr(harsh, name) == value, name
    assert OracleConfig(profile="harsh", mineral_conf=0.7).mineral_conf == 0.7  # what the user set stays
    assert OracleConfig().mineral_conf == 0.6 and OracleConfig().edge_on_width_px == 0.0

    image, labels, classes = _scene()
    see = SeeConfig()
    on_deposit, on_bright_rock = labels > 0, (labels == 0) & (image[..., 0] > 200)
    means = {}
    for profile in ("default", "harsh"):
        seg = OracleSegmenter(classes, see, OracleConfig(profile=profile, seed=3))
        conf = np.stack([seg.segment(image, PROMPTS, labels=labels, frame_index=k) for k in range(6)])
        best = conf.max(axis=1)  # (frames, H, W): the most confident prompt
        means[profile] = (float(best[:, on_deposit].mean()), float((best[:, on_bright_rock] > see.tau).mean()))
    assert means["harsh"][0] < means["default"][0] - 0.05  # lower confidence on deposits
    assert means["harsh"][1] > means["default"][1]  # more bright rock above tau: false blobs


def test_edge_on_slivers_are_missed():
    image, labels, classes = _scene()
    labels = labels.copy()
    labels[labels == 1] = 0
    labels[10:200, 300:304] = 1  # deposit 1 seen edge-on: a 4 px wide sliver
    seg = OracleSegmenter(classes, SeeConfig(), OracleConfig(**CLEAN, edge_on_width_px=6.0))
    conf = seg.segment(image, PROMPTS, labels=labels, frame_index=0)
    p = PROMPTS.index("white mineral")
    assert conf[p][labels == 1].max() < 0.1  # missed
    assert conf[p][labels == 3].min() > 0.5  # a 35 x 45 px deposit of the same class is not
