"""Map codec: error-bound guarantee (both directions), determinism, and hostile blobs."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from explorer.handover import map_codec as mc


def linf_gaps(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(max over a of L-inf distance to nearest b, max over b of distance to nearest a)."""
    from scipy.spatial import cKDTree

    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    return (
        float(cKDTree(b64).query(a64, p=np.inf)[0].max()),
        float(cKDTree(a64).query(b64, p=np.inf)[0].max()),
    )


def reheader(blob: bytes, **changes) -> bytes:
    """Rewrite header fields and fix both checksums, so only the field under test is wrong.

    Fields: the 24 values of ``map_codec._HEADER`` by name; list-valued ones by index
    (``raw1`` is the isolation stream's raw length, ``method0`` the occupancy method...).
    """
    names = ["magic", "major", "minor", "flags", "max_error", "step", "ox", "oy", "oz", "depth"]
    names += [f"method{i}" for i in range(4)] + ["reserved", "n"]
    names += [f"raw{i}" for i in range(4)] + [f"plen{i}" for i in range(4)] + ["payload_crc"]
    fields = dict(zip(names, mc._HEADER.unpack_from(blob, 0), strict=True))
    fields.update(changes)
    payload = blob[mc.HEADER_SIZE :]
    if "payload_crc" not in changes:
        fields["payload_crc"] = zlib.crc32(payload)
    head = mc._HEADER.pack(*[fields[k] for k in names])
    return head + struct.pack("<I", zlib.crc32(head)) + payload


def cloud(seed: int = 0, n: int = 300) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 3)) * [3.0, 2.0, 0.5] + [10.0, -4.0, 1.0]).astype(np.float32)


# --- guarantee ----------------------------------------------------------------------------------

coords = st.floats(-200.0, 200.0, allow_nan=False, width=32)


@settings(max_examples=150, deadline=None)
@given(
    pts=arrays(np.float32, st.tuples(st.integers(1, 120), st.just(3)), elements=coords),
    max_error=st.sampled_from([0.001, 0.003, 0.01, 0.05, 0.4, 2.0]),
    clustered=st.booleans(),
)
def test_every_point_within_max_error_both_ways(pts, max_error, clustered):
    if clustered:  # many points per voxel, so deduplication is exercised
        pts = (np.round(pts / 50.0) * 50.0 + pts * 1e-4).astype(np.float32)
    blob = mc.encode(pts, max_error)
    out, attr = mc.decode(blob)
    assert attr is None and out.dtype == np.float32 and out.shape[1] == 3
    assert 1 <= len(out) <= len(pts)
    to_out, to_in = linf_gaps(pts, out)
    assert to_out <= max_error, "an input point has no decoded point within max_error"
    assert to_in <= max_error, "a decoded point is farther than max_error from every input point"


@settings(max_examples=60, deadline=None)
@given(
    offset=st.tuples(*[st.floats(-3000.0, 3000.0, allow_nan=False)] * 3),
    seed=st.integers(0, 2**16),
)
def test_guarantee_holds_far_from_the_origin_in_float32(offset, seed):
    # float32 spacing at 3 km is 0.24 mm: the step margin must absorb it at a 1 mm bound.
    pts = (cloud(seed, 80).astype(np.float64) * 0.1 + np.asarray(offset)).astype(np.float32)
    out, _ = mc.decode(mc.encode(pts, 0.001))
    assert max(linf_gaps(pts, out)) <= 0.001


def test_error_bound_too_small_for_float32_is_refused():
    pts = np.array([[1.0e5, 0.0, 0.0]], np.float32)  # float32 spacing there is 7.8 mm
    with pytest.raises(mc.MapCodecError, match="too small"):
        mc.encode(pts, 0.001)


def test_error_is_actually_used():
    # A codec that stored points losslessly would pass the bound trivially; check it quantises.
    pts = cloud(1, 2000)
    out, _ = mc.decode(mc.encode(pts, 0.05))
    assert max(linf_gaps(pts, out)) > 0.02
    assert len(mc.encode(pts, 0.05)) < len(mc.encode(pts, 0.001)) < pts.nbytes


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**16), dup=st.integers(1, 3))
def test_same_point_set_gives_identical_bytes(seed, dup):
    pts = cloud(seed, 200)
    rng = np.random.default_rng(seed + 1)
    shuffled = np.repeat(pts, dup, axis=0)[rng.permutation(len(pts) * dup)]
    origin = np.array([-20.0, -30.0, -10.0])
    assert mc.encode(pts, 0.01, origin=origin) == mc.encode(shuffled, 0.01, origin=origin)


def test_attribute_kept_per_voxel_as_maximum():
    pts = np.array([[0.0, 0, 0], [0.001, 0, 0], [1.0, 1, 1]], np.float32)
    attr = np.array([3, 9, 4], np.uint8)
    out, got = mc.decode(mc.encode(pts, 0.01, attribute=attr))
    assert len(out) == 2
    by_x = dict(zip(np.round(out[:, 0], 2).tolist(), got.tolist(), strict=True))
    assert by_x == {0.0: 9, 1.0: 4}


def test_empty_and_single_point():
    out, attr = mc.decode(mc.encode(np.zeros((0, 3), np.float32), 0.01))
    assert out.shape == (0, 3) and attr is None
    one = np.array([[1.5, -2.0, 3.25]], np.float32)
    out, _ = mc.decode(mc.encode(one, 0.01))
    assert np.abs(out - one).max() <= 0.01


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((4, 2), np.float32), "shape"),
        (np.array([[0, 0, np.nan]], np.float32), "NaN"),
        (np.array([[0, 0, np.inf]], np.float32), "NaN or inf"),
        (np.zeros((3, 3), np.int32), "floating"),
    ],
)
def test_bad_points_rejected(bad, match):
    with pytest.raises(mc.MapCodecError, match=match):
        mc.encode(bad, 0.01)


def test_bad_error_origin_and_attribute_rejected():
    pts = cloud()
    for e in (0.0, -1.0, float("nan")):
        with pytest.raises(mc.MapCodecError, match="max_error"):
            mc.encode(pts, e)
    with pytest.raises(mc.MapCodecError, match="outside the codable grid"):
        mc.encode(pts, 0.01, origin=pts.min(axis=0) + 1.0)
    with pytest.raises(mc.MapCodecError, match="attribute"):
        mc.encode(pts, 0.01, attribute=np.zeros(len(pts), np.int16))


# --- hostile blobs ------------------------------------------------------------------------------


@pytest.fixture(scope="module", params=[40, 400], ids=["stored", "lzma2"])
def small_blob(request) -> bytes:
    n = request.param
    blob = mc.encode(cloud(2, n), 0.01, attribute=(np.arange(n) % 7).astype(np.uint8))
    want = mc.METHOD_STORED if n == 40 else mc.METHOD_LZMA2
    assert mc.read_header(blob).methods[mc.STREAM_OCCUPANCY] == want
    return blob


def test_every_truncation_is_rejected(small_blob):
    for n in range(len(small_blob)):
        with pytest.raises(mc.MapCodecError):
            mc.decode(small_blob[:n])


def test_every_single_bit_flip_is_rejected(small_blob):
    for i in range(len(small_blob)):
        for bit in (0, 3, 7):
            bad = bytearray(small_blob)
            bad[i] ^= 1 << bit
            with pytest.raises(mc.MapCodecError):
                mc.decode(bytes(bad))


def test_trailing_bytes_rejected(small_blob):
    with pytest.raises(mc.MapCodecError, match="trailing"):
        mc.decode(small_blob + b"\0")


def test_wrong_magic_and_future_version(small_blob):
    with pytest.raises(mc.MapCodecError, match="magic"):
        mc.decode(b"PK\x03\x04" + small_blob[4:])
    with pytest.raises(mc.MapCodecError, match="version 99"):
        mc.decode(small_blob[:4] + bytes([99]) + small_blob[5:])
    with pytest.raises(mc.MapCodecError, match="must be bytes"):
        mc.decode("XMAP")  # type: ignore[arg-type]


def test_lying_counts_rejected(small_blob):
    h = mc.read_header(small_blob)
    occ, iso, suf, att = h.raw_lens
    cases = {
        "huge n": dict(n=2**32 - 1),
        "above max_points": dict(n=mc.DEFAULT_MAX_POINTS + 1),
        "n too small": dict(n=h.n_points - 1),
        "n too large": dict(n=h.n_points + 1),
        "occupancy length impossible": dict(raw0=2**32 - 1),
        "occupancy length off by one": dict(raw0=occ + 1),
        "isolation length": dict(raw1=iso + 1),
        "suffix length": dict(raw2=suf + 1),
        "attribute length": dict(raw3=att - 1),
        "payload split": dict(plen0=h.payload_lens[0] - 1, plen1=h.payload_lens[1] + 1),
        "depth": dict(depth=mc.MAX_DEPTH + 1),
        "depth shallower": dict(depth=h.depth - 1),
        "depth deeper": dict(depth=h.depth + 1),
        "flags": dict(flags=0x8000),
        "method": dict(method0=7),
        "stored claimed for lzma": dict(method2=1 - h.methods[2]),
        "step": dict(step=3 * h.max_error),
        "error": dict(max_error=float("nan")),
        "origin": dict(ox=float("inf")),
        "reserved": dict(reserved=b"\0\0\1"),
        "payload crc": dict(payload_crc=0),
        "no attribute flag": dict(flags=0),
    }
    for name, change in cases.items():
        with pytest.raises(mc.MapCodecError):
            mc.decode(reheader(small_blob, **change))
            pytest.fail(f"{name} was accepted")


def test_declared_size_bound_checked_before_decompressing():
    # A consistent header claiming more points than a payload of this length can ever hold.
    blob = mc.encode(cloud(3, 3000), 0.01)
    h = mc.read_header(blob)
    assert h.methods[mc.STREAM_OCCUPANCY] == mc.METHOD_LZMA2
    big = reheader(blob, n=10_000_000, raw0=h.payload_lens[0] * 9000)
    with pytest.raises(mc.MapCodecError, match="impossible"):
        mc.decode(big)


def test_max_points_limit(small_blob):
    with pytest.raises(mc.MapCodecError, match="limit"):
        mc.decode(small_blob, max_points=10)


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=300))
def test_random_bytes_never_crash(data):
    for blob in (data, mc.MAGIC + bytes([1, 0]) + data):
        with pytest.raises(mc.MapCodecError):
            mc.decode(blob)


@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_corrupt_lzma_payload_with_matching_crc_is_a_codec_error(data):
    # The CRC is recomputed, so the LZMA2 decoder and the octree checks must catch the damage.
    blob = mc.encode(cloud(4, 500), 0.01, attribute=np.ones(500, np.uint8))
    pos = data.draw(st.integers(mc.HEADER_SIZE, len(blob) - 1))
    bad = bytearray(blob)
    bad[pos] ^= data.draw(st.integers(1, 255))
    try:
        out, attr = mc.decode(reheader(bytes(bad)))
    except mc.MapCodecError:
        return
    assert out.shape == (mc.read_header(blob).n_points, 3) and attr.shape == (len(out),)


def test_isolated_voxels_are_direct_coded_and_round_trip():
    # Sparse points in a big volume: most voxels are alone in their subtree early on.
    rng = np.random.default_rng(9)
    pts = rng.uniform(0, 100, size=(3000, 3)).astype(np.float32)
    blob = mc.encode(pts, 0.001)
    h = mc.read_header(blob)
    assert h.raw_lens[mc.STREAM_SUFFIX] > 0, "the encoder should have chosen direct coding here"
    out, _ = mc.decode(blob)
    assert len(out) == 3000 and max(linf_gaps(pts, out)) <= 0.001
    plain = mc._octree_encode(mc.quantise(pts, 0.001)[0], h.depth, isolate=False)
    assert len(plain[2]) == 0 and not plain[1].any()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**16), n=st.integers(1, 300), spread=st.sampled_from([0.05, 1.0, 50.0]))
def test_octree_streams_round_trip_with_and_without_isolation(seed, n, spread):
    rng = np.random.default_rng(seed)
    pts = (rng.normal(size=(n, 3)) * spread).astype(np.float32)
    codes = mc.quantise(pts, 0.002)[0]
    depth = max(1, int(mc.morton_decode(codes).max()).bit_length())
    for isolate in (True, False):
        occ, iso, suf = mc._octree_encode(codes, depth, isolate)
        pad = lambda b: np.unpackbits(np.packbits(b, bitorder="little"), bitorder="little")  # noqa: E731
        got = mc._octree_decode(occ, pad(iso), pad(suf), depth, len(codes))
        assert np.array_equal(got, codes)


def test_fewer_bytes_than_draco_at_no_larger_error():
    """The bar of BRIEF section 5 on a small rough surface; the full figures are bench/handover.py."""
    draco = pytest.importorskip("DracoPy")
    rng = np.random.default_rng(11)
    s, t = np.meshgrid(np.arange(0, 3.0, 0.012), np.arange(0, np.pi, 0.012), indexing="ij")
    r = 2.0 + 0.05 * np.sin(3 * s + 1) * np.cos(5 * t) + 0.01 * np.sin(17 * s) * np.sin(23 * t)
    r = r + rng.normal(0, 0.002, r.shape)
    pts = np.stack([r * np.cos(t), s, r * np.sin(t)], axis=-1).reshape(-1, 3).astype(np.float32)
    blob = mc.encode(pts, 0.005)
    ours_err = max(linf_gaps(pts, mc.decode_points(blob)))
    assert ours_err <= 0.005
    for bits in range(8, 25):
        packed = draco.encode(pts, quantization_bits=bits, compression_level=10)
        dec = np.asarray(draco.decode(packed).points, dtype=np.float32)
        if max(linf_gaps(pts, dec)) <= ours_err:
            break
    assert len(blob) < len(packed), f"ours {len(blob)} B vs Draco {len(packed)} B at {bits} bits"


GOLDEN = Path(__file__).parent / "data" / "handover"


def test_golden_vector_decodes_to_the_committed_points():
    """A committed v1 blob (all four streams, LZMA2 and stored) and its decoded points: the
    format cannot drift silently, and another language's decoder has something to check against."""
    blob = (GOLDEN / "golden_v1.xmap").read_bytes()
    want = np.loadtxt(GOLDEN / "golden_v1_decoded.csv", delimiter=",", comments="#")
    h = mc.read_header(blob)
    assert h.version == (1, 0) and h.n_points == len(want) and h.has_attribute
    assert set(h.methods) == {mc.METHOD_STORED, mc.METHOD_LZMA2}
    assert h.raw_lens[mc.STREAM_SUFFIX] > 0
    out, attr = mc.decode(blob)
    assert np.array_equal(out, want[:, :3].astype(np.float32))
    assert np.array_equal(attr, want[:, 3].astype(np.uint8))
