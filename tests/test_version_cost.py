"""The per-version encode's shortcuts (issue 25, the scale bench's CPU per version) change no
byte: a tile's digest skips the sort for points that come sorted, and an encode without
attribute sorts its codes without the inverse and reads the octree depth off the largest code.
Known answers pin the blobs and digests as the code before the shortcuts made them; the
properties compare each shortcut with the computation it replaces; and a sequence of versions
over a growing, revisited map compares the handover table's incremental digests and chunks with
a whole-map encode from scratch."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from explorer.config import load_config
from explorer.handover import map_codec as mc
from explorer.handover.bundle import store_map_tiles
from explorer.handover.chunk_store import ChunkStore
from explorer.handover.tile_table import TileTable, points_digest, rows_sorted
from explorer.handover.tiles import encode_tile, key_to_str
from explorer.voxel_map import TiledVoxelMap


def reference_digest(xyz: np.ndarray) -> str:
    """The digest as it was: the rows always sorted by np.lexsort."""
    xyz = np.ascontiguousarray(np.asarray(xyz, np.float32).reshape(-1, 3))
    rows = xyz[np.lexsort((xyz[:, 2], xyz[:, 1], xyz[:, 0]))] if len(xyz) > 1 else xyz
    return hashlib.sha256(rows.tobytes()).hexdigest()


def known_cases():
    rng = np.random.default_rng(2512)
    yield "empty", np.zeros((0, 3), np.float32), None
    yield "one", np.array([[1.0, 2.0, 3.0]], np.float32), None
    pts = rng.uniform(0, 8, (3000, 3)).astype(np.float32)
    yield "cube", pts, None
    yield "cube_dup_shuffled", np.concatenate([pts, pts[::-1]]), None
    yield "cube_attr", pts, rng.integers(0, 255, len(pts)).astype(np.uint8)
    k = np.arange(40)
    g = np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3)
    yield "grid_sorted", ((g + 0.5) * 0.05 + np.array([16.0, -8.0, 0.0])).astype(np.float32), None


# sha256 prefixes of (blob, points digest) as the code before the shortcuts made them
KNOWN = {
    "empty": ("6f03219967a0f78a", "e3b0c44298fc1c14"),
    "one": ("67821c4837bb3b6c", "8e628779e6a74ee0"),
    "cube": ("9407c96c7457eb9a", "1852d1471902d67f"),
    "cube_dup_shuffled": ("9407c96c7457eb9a", "8cef0bea060d281d"),
    "cube_attr": ("d8ad896e6426ea94", "1852d1471902d67f"),
    "grid_sorted": ("914dfaf351525906", "6212248330a4113c"),
}


def test_blobs_and_digests_are_the_known_answers():
    grid = None
    for name, pts, attr in known_cases():
        blob = mc.encode(pts, 0.01, attribute=attr)
        assert (hashlib.sha256(blob).hexdigest()[:16], points_digest(pts)[:16]) == KNOWN[name], name
        grid = pts if name == "grid_sorted" else grid
    assert hashlib.sha256(encode_tile((2, -1, 0), grid, 8.0, 0.005)).hexdigest()[:16] == "cdb00a92a616957e"


@pytest.mark.parametrize("seed", range(6))
def test_digest_equals_the_sorted_digest_whatever_the_order(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 4000))
    # few distinct values per axis: many ties in x and in (x, y), where the order is decided later
    pts = rng.integers(-3, 4, (n, 3)).astype(np.float32) * np.float32(0.05)
    ordered = pts[np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0]))]
    assert rows_sorted(ordered)
    if len(np.unique(pts, axis=0)) > 1:
        assert not rows_sorted(ordered[::-1])
    for variant in (pts, ordered, ordered[::-1], np.concatenate([ordered, ordered])):
        assert points_digest(variant) == reference_digest(variant)


def test_digest_of_signed_zeros_and_nan_rows_equals_the_sorted_digest():
    zeros = np.array([[0.0, 1.0, 2.0], [-0.0, 1.0, 2.0], [0.0, 1.0, 3.0]], np.float32)
    nan = np.array([[0.0, 1.0, 2.0], [np.nan, 1.0, 2.0], [1.0, 1.0, 2.0]], np.float32)
    for rows in (zeros, zeros[[1, 0, 2]], nan, nan[::-1]):
        assert points_digest(rows) == reference_digest(rows)
    assert not rows_sorted(nan)


@pytest.mark.parametrize("seed", range(5))
def test_quantise_without_inverse_and_the_depth_from_the_largest_code(seed):
    rng = np.random.default_rng(100 + seed)
    pts = rng.uniform(-5, 20, (int(rng.integers(1, 5000)), 3)) * rng.uniform(0.01, 3.0)
    codes, inverse, step, origin = mc.quantise(pts, 0.004)
    plain, none, step2, origin2 = mc.quantise(pts, 0.004, with_inverse=False)
    assert none is None and step2 == step and np.array_equal(origin2, origin)
    assert np.array_equal(plain, codes)
    assert np.array_equal(codes[inverse], mc.morton_encode(np.floor((pts - origin) / step + 0.5).astype(np.int64)))
    depth = max(1, int(mc.morton_decode(codes).max()).bit_length())
    assert mc.read_header(mc.encode(pts, 0.004)).depth == depth
    back, _ = mc.decode(mc.encode(pts, 0.004))
    assert len(back) == len(codes)


def test_incremental_table_over_versions_equals_the_whole_map_from_scratch(tmp_path):
    """Twelve versions of a map that grows along a drift and then re-observes its first part:
    after each, every held tile's digest is the sorted digest of its points and every chunk is
    the one a whole-map encode from scratch makes; a version encodes exactly the changed tiles,
    and `points_encoded` counts their points."""
    config = load_config(None, [f'nodes.state_dir="{tmp_path / "state"}"']).handover
    world = TiledVoxelMap(0.05, config.tile_size_m)
    table = TileTable(config, ChunkStore(tmp_path / "chunks"), tmp_path / "tiles.json")
    rng = np.random.default_rng(7)
    published: dict = {}
    for version in range(12):
        x0 = 6.0 * version if version < 8 else 6.0 * (version - 8)  # versions 8-11 revisit the start
        scan = np.column_stack(
            [rng.uniform(x0, x0 + 10, 20000), rng.choice([-2.0, 2.0], 20000), rng.uniform(0, 3, 20000)]
        )
        scan[:, 1] += rng.normal(0, 0.03, len(scan))
        world.add(scan)
        changed = world.changed_since(published)
        encoded, points = table.tiles_encoded, table.points_encoded
        for tile in changed:
            xyz = world.tile_points(tile)
            assert rows_sorted(xyz)  # as the map node sends them: the digest's shortcut is taken
            assert table.apply(key_to_str(tile), world.revisions[tile], 0, xyz)
            assert table.tiles[key_to_str(tile)].digest == reference_digest(xyz)
        assert table.tiles_encoded - encoded == len(changed)
        assert table.points_encoded - points == sum(len(world.tile_keys(t)) for t in changed)
        published = dict(world.revisions)
        whole = store_map_tiles(world.points(), config, ChunkStore(tmp_path / f"whole{version}"))
        held = [table.tiles[key_to_str(t)].ref for t in world.tiles()]
        assert [(r.tile_key, r.content_hash, r.n_points) for r in held] == [
            (r.tile_key, r.content_hash, r.n_points) for r in whole
        ]


def test_message_keys_tell_signed_zeros_nan_and_dtypes_apart():
    """A memo hit must return the message a fresh build would: values that compare equal but
    encode differently (-0.0 and 0.0, float32 and float64 arrays) get different keys."""
    from explorer.message_memo import MessageMemo, array_key, floats_key
    from explorer.pipeline import _message_key

    assert floats_key(0.0) != floats_key(-0.0) and floats_key(float("nan")) == floats_key(float("nan"))
    assert array_key(np.zeros(3)) != array_key(np.zeros(3, np.float32)) != array_key(np.zeros((1, 3)))
    assert _message_key({"a": 0.0}) != _message_key({"a": -0.0})
    assert _message_key({"a": 1}) != _message_key({"a": 1.0})
    memo, built = MessageMemo(), []
    for key in ("k1", "k1", "k2"):
        memo.get("box", (key,), lambda key=key: built.append(key) or key)
    assert built == ["k1", "k2"] and (memo.hits, memo.misses, len(memo)) == (1, 2, 2)
    memo.get("box", ("k2",), lambda: None)
    memo.prune()
    memo.prune()  # the calls since the first prune used nothing: it forgets everything
    assert len(memo) == 0
