"""Tiling: fixed global grid, error bound across tiles, byte-identical unchanged tiles."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from explorer.config import HandoverConfig
from explorer.handover import map_codec, tiles


def scatter(seed: int, n: int, span: float = 30.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.uniform(-span, span, size=(n, 3)) * [1.0, 1.0, 0.2]).astype(np.float32)


def linf_gap(a: np.ndarray, b: np.ndarray) -> float:
    return float(cKDTree(b.astype(np.float64)).query(a.astype(np.float64), p=np.inf)[0].max())


@pytest.mark.parametrize("key", [(0, 0, 0), (-3, 12, -1), (2**40, -(2**40), 7)])
def test_key_string_round_trip(key):
    assert tiles.key_from_str(tiles.key_to_str(key)) == key


@pytest.mark.parametrize(
    "text",
    [
        "",
        "1_2",
        "1_2_3_4",
        " 1_2_3",
        "1_2_3\n",
        "+1_2_3",
        "a_b_c",
        "1.0_2_3",
        "9" * 20 + "_0_0",
        "2199023255553_0_0",
        None,
        5,
    ],
)
def test_bad_key_strings_rejected(text):
    with pytest.raises(tiles.TileError):
        tiles.key_from_str(text)  # type: ignore[arg-type]


def test_split_uses_the_global_grid():
    pts = np.array([[0.0, 0, 0], [9.99, 0, 0], [10.0, 0, 0], [-0.01, 0, 0], [25, -25, 3]], np.float32)
    groups = tiles.split_tiles(pts, 10.0)
    assert list(groups) == [(-1, 0, 0), (0, 0, 0), (1, 0, 0), (2, -3, 0)]
    assert groups[(0, 0, 0)].tolist() == [0, 1]
    assert groups[(1, 0, 0)].tolist() == [2]


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    n=st.integers(1, 400),
    tile_size=st.sampled_from([1.0, 2.5, 10.0]),
    max_error=st.sampled_from([0.001, 0.01, 0.05]),
)
def test_reassembled_map_within_max_error_both_ways(seed, n, tile_size, max_error):
    pts = scatter(seed, n, span=8.0)
    blobs = tiles.encode_tiles(pts, tile_size, max_error)
    assert len(blobs) == len(np.unique(np.floor(pts.astype(np.float64) / tile_size), axis=0))
    as_strings = {tiles.key_to_str(k): b for k, b in blobs.items()}
    out, attr = tiles.decode_tiles(as_strings, tile_size)
    assert attr is None
    assert linf_gap(pts, out) <= max_error
    assert linf_gap(out, pts) <= max_error


def test_unchanged_tiles_stay_byte_identical_after_more_exploration():
    cfg = HandoverConfig()
    first = scatter(1, 5000)
    v1 = tiles.encode_tiles(first, cfg.tile_size_m, cfg.map_max_error_m)
    # More exploration: new points only in tiles with i >= 2, and the old points re-ordered.
    rng = np.random.default_rng(2)
    extra = scatter(3, 2000)
    extra = extra[np.floor(extra[:, 0] / cfg.tile_size_m) >= 2]
    second = np.concatenate([first, extra])[rng.permutation(len(first) + len(extra))]
    v2 = tiles.encode_tiles(second, cfg.tile_size_m, cfg.map_max_error_m)
    touched = set(tiles.split_tiles(extra, cfg.tile_size_m))
    assert touched and set(v1) - touched
    for key, blob in v1.items():
        if key in touched:
            assert v2[key] != blob
        else:
            assert v2[key] == blob, f"untouched tile {key} changed"


def test_attribute_survives_tiling():
    pts = scatter(4, 300)
    attr = (np.arange(300) % 5).astype(np.uint8)
    out, got = tiles.decode_tiles(tiles.encode_tiles(pts, 10.0, 0.001, attribute=attr), 10.0)
    # 1 mm voxels on uniform points: no two points share one, so each keeps its own value.
    nearest = cKDTree(pts).query(out)[1]
    assert np.array_equal(got, attr[nearest])


def test_blob_presented_under_the_wrong_key_is_rejected():
    blobs = tiles.encode_tiles(scatter(5, 200), 10.0, 0.01)
    (key_a, blob_a), (key_b, _) = list(blobs.items())[:2]
    with pytest.raises(tiles.TileError, match="origin"):
        tiles.decode_tiles({key_b: blob_a}, 10.0)
    with pytest.raises(tiles.TileError, match="origin"):
        tiles.decode_tile(key_a, blob_a, 5.0)  # another tile size moves the corner


def test_blob_whose_points_leave_the_tile_is_rejected():
    key = (0, 0, 0)
    # A valid blob anchored at the tile corner but reaching 3 m past a 1 m tile.
    blob = map_codec.encode(np.array([[0.1, 0.1, 0.1], [3.0, 0.5, 0.5]], np.float32), 0.01, origin=np.zeros(3))
    with pytest.raises(tiles.TileError, match="outside"):
        tiles.decode_tile(key, blob, 1.0)


def test_codec_errors_pass_through_and_bad_inputs():
    blobs = tiles.encode_tiles(scatter(6, 50), 10.0, 0.01)
    key = next(iter(blobs))
    with pytest.raises(map_codec.MapCodecError):
        tiles.decode_tiles({key: blobs[key][:-3]}, 10.0)
    with pytest.raises(tiles.TileError, match="twice"):
        tiles.decode_tiles({key: blobs[key], tiles.key_to_str(key): blobs[key]}, 10.0)
    with pytest.raises(tiles.TileError, match="NaN"):
        tiles.encode_tiles(np.array([[np.nan, 0, 0]], np.float32), 10.0, 0.01)
    with pytest.raises(tiles.TileError, match="tile_size"):
        tiles.encode_tiles(scatter(6, 5), 0.0, 0.01)
    with pytest.raises(map_codec.MapCodecError, match="limit"):
        tiles.decode_tiles(blobs, 10.0, max_points=10)
    for bad_key in [(1.5, 0, 0), (0, 0), (True, 0, 0), "x", (2**41, 0, 0), None]:
        with pytest.raises(tiles.TileError, match="tile key"):
            tiles.decode_tiles({bad_key: blobs[key]}, 10.0)


def test_empty_map():
    assert tiles.encode_tiles(np.zeros((0, 3), np.float32), 10.0, 0.01) == {}
    out, attr = tiles.decode_tiles({}, 10.0)
    assert out.shape == (0, 3) and attr is None
