"""Map tile codec: voxel quantisation + octree occupancy coding + LZMA2.

A map tile is a *set of surface samples*, not an ordered list of measurements, so the codec keeps
the set up to a bounded error and nothing else:

1. every point is snapped to the centre of a cubic voxel of edge ``step`` on a grid anchored at
   ``origin`` (the tile corner), ``step = 2 * (max_error - margin)`` where ``margin`` covers the
   float32 rounding of the decoded coordinates, so each coordinate moves by at most ``max_error``;
2. voxels are deduplicated: point order and the number of points inside one voxel are *not*
   preserved (an optional uint8 attribute per voxel is kept, reduced by maximum);
3. the occupied voxels are coded as an octree, breadth first: one occupancy byte per internal node
   (bit ``c`` set when child ``c = x | y << 1 | z << 2`` is occupied), root first; a node that is
   the only child of its parent carries one *isolation* bit, and when its subtree holds a single
   voxel the rest of that voxel's Morton code is written as raw bits instead of one mostly
   incompressible single-child byte per level (direct coding of isolated points, as in MPEG G-PCC);
4. the occupancy bytes, isolation bits and attribute bytes are compressed with raw LZMA2 (each
   stream stored raw instead when that is smaller).

Guarantee (checked by property tests): every decoded point lies within ``max_error`` (L-inf) of some
input point, and every input point has a decoded point within ``max_error``.

Measured against Draco on the very same grid, this is 1-10% smaller on sparse lidar scans and
7-105% smaller on a dense mine surface map; feeding Draco our deduplicated voxels barely changes
that, so the gain is the coding: LZMA's adaptive literal coder learns the skewed occupancy
statistics of surfaces, and isolated voxels cost exactly 3 bits per level (the suffix bits are
incompressible, so that stream is normally stored). Figures: ``docs/handover.md``.

The byte layout is specified in ``docs/handover.md`` so another language can decode it. The decoder
is strict: any inconsistency raises :class:`MapCodecError`, and it never allocates more than a bound
derived from the length of the input it was given and ``max_points``.
"""

from __future__ import annotations

import lzma
import struct
import zlib
from dataclasses import dataclass

import numpy as np

MAGIC = b"XMAP"
VERSION_MAJOR = 1
VERSION_MINOR = 0

# Fixed header, little-endian (byte offsets in docs/handover.md):
# magic, major, minor, flags, max_error, step, origin xyz, depth, 4 stream methods, 3 reserved,
# n_points, 4 raw stream lengths, 4 payload lengths, payload crc32; then the header crc32.
_HEADER = struct.Struct("<4sBBHdd3dB4B3sI4I4II")
HEADER_SIZE = _HEADER.size + 4  # 100 bytes

FLAG_ATTRIBUTE = 0x0001
_KNOWN_FLAGS = FLAG_ATTRIBUTE

METHOD_STORED = 0
METHOD_LZMA2 = 1

# The payload is four streams, in this order.
STREAM_OCCUPANCY = 0  # one byte per internal, non-isolated node, breadth first
STREAM_ISOLATION = 1  # one bit per only-child node: 1 = its subtree is a single voxel
STREAM_SUFFIX = 2  # the remaining Morton bits of each isolated voxel
STREAM_ATTRIBUTE = 3  # one uint8 per voxel, Morton order
STREAM_NAMES = ("occupancy", "isolation", "suffix", "attribute")
_MAX_STREAM = 2**32 - 1

MAX_DEPTH = 21  # 3 * 21 = 63 bits of Morton code fit a uint64
# LZMA2 cannot expand data by more than ~7000x (measured ~6841x on 100 MB of one repeated byte);
# a declared decompressed size above this bound is a lie and is rejected before decompressing.
_LZMA_MAX_RATIO = 8192
_LZMA_SLACK = 4096
# Preset 9 without "extreme": within 0.05% of its size on map streams, 25-35% faster.
_LZMA_PRESET = 9


def _lzma_dict_size(n_bytes: int) -> int:
    """Dictionary for an n-byte stream: no match reaches further back than the stream is long, so
    a dictionary of the next power of two (4 KiB .. 16 MiB) loses nothing, and a small one keeps
    the per-tile cost low (a 16 MiB match finder costs ~30 ms to set up, more than a tile's coding).
    Encoder and decoder both derive it from the uncompressed length, so the header need not carry it.
    """
    return min(1 << 24, max(1 << 12, 1 << max(0, (n_bytes - 1).bit_length())))


DEFAULT_MAX_POINTS = 50_000_000


class MapCodecError(ValueError):
    """Bad input to the encoder, or a blob that is not a valid map tile."""


@dataclass(frozen=True)
class MapHeader:
    """Decoded fixed header of a map blob (see ``docs/handover.md`` for the byte layout)."""

    version: tuple[int, int]
    max_error: float
    step: float
    origin: tuple[float, float, float]
    depth: int
    methods: tuple[int, int, int, int]
    n_points: int
    raw_lens: tuple[int, int, int, int]
    payload_lens: tuple[int, int, int, int]
    has_attribute: bool


# --- Morton codes -------------------------------------------------------------------------------

_U = np.uint64


def _spread3(v: np.ndarray) -> np.ndarray:
    """Insert two zero bits between the low 21 bits of each value (uint64 in, uint64 out)."""
    x = v.astype(np.uint64) & _U(0x1FFFFF)
    x = (x | (x << _U(32))) & _U(0x1F00000000FFFF)
    x = (x | (x << _U(16))) & _U(0x1F0000FF0000FF)
    x = (x | (x << _U(8))) & _U(0x100F00F00F00F00F)
    x = (x | (x << _U(4))) & _U(0x10C30C30C30C30C3)
    x = (x | (x << _U(2))) & _U(0x1249249249249249)
    return x


def _compact3(x: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_spread3` on bit positions 0, 3, 6, ..."""
    x = x & _U(0x1249249249249249)
    x = (x ^ (x >> _U(2))) & _U(0x10C30C30C30C30C3)
    x = (x ^ (x >> _U(4))) & _U(0x100F00F00F00F00F)
    x = (x ^ (x >> _U(8))) & _U(0x1F0000FF0000FF)
    x = (x ^ (x >> _U(16))) & _U(0x1F00000000FFFF)
    x = (x ^ (x >> _U(32))) & _U(0x1FFFFF)
    return x


def morton_encode(q: np.ndarray) -> np.ndarray:
    """(N,3) non-negative integer voxel indices < 2**21 -> (N,) uint64 Z-order codes (x lowest)."""
    return _spread3(q[:, 0]) | (_spread3(q[:, 1]) << _U(1)) | (_spread3(q[:, 2]) << _U(2))


def morton_decode(codes: np.ndarray) -> np.ndarray:
    """(N,) uint64 Z-order codes -> (N,3) int64 voxel indices."""
    c = codes.astype(np.uint64)
    return np.stack([_compact3(c >> _U(a)) for a in range(3)], axis=1).astype(np.int64)


# --- grid ---------------------------------------------------------------------------------------


def grid_step(max_error: float, max_abs_coordinate: float) -> float:
    """Voxel edge (metres) for a per-coordinate error bound ``max_error`` (metres).

    The decoded coordinates are float32, whose rounding near ``max_abs_coordinate`` costs up to one
    float32 ulp; that ulp (plus float64 slack) is taken off the error budget so the bound holds on
    the float32 output, not only in exact arithmetic.
    """
    if not np.isfinite(max_error) or max_error <= 0:
        raise MapCodecError(f"max_error must be a positive finite number of metres, got {max_error!r}")
    margin = float(np.spacing(np.float32(abs(max_abs_coordinate)) * np.float32(1.0001))) * 1.5 + 1e-12
    if max_error <= 2 * margin:
        raise MapCodecError(
            f"max_error {max_error} m is too small for float32 coordinates of magnitude "
            f"{max_abs_coordinate:.3g} m (float32 resolution there is {margin:.3g} m)"
        )
    return 2.0 * (max_error - margin)


def _check_points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise MapCodecError(f"points must have shape (N, 3), got {pts.shape}")
    if not np.issubdtype(pts.dtype, np.floating):
        raise MapCodecError(f"points must be floating point metres, got dtype {pts.dtype}")
    pts = pts.astype(np.float64)
    if not np.all(np.isfinite(pts)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(pts), axis=1)))
        raise MapCodecError(f"points contain {bad} rows with NaN or inf coordinates")
    return pts


def quantise(
    points: np.ndarray,
    max_error: float,
    origin: np.ndarray | None = None,
    extent_hint: float = 0.0,
    with_inverse: bool = True,
) -> tuple[np.ndarray, np.ndarray | None, float, np.ndarray]:
    """Snap points to the voxel grid.

    Args:
        points: (N,3) float metres.
        max_error: per-coordinate error bound (metres).
        origin: (3,) grid anchor in the points' frame (default: per-axis minimum of the points).
        extent_hint: extra magnitude to budget float32 rounding for (the far tile corner).
        with_inverse: False leaves ``inverse`` out (None): a plain sort of the codes, not an
            argsort, for an encode that keeps no per-point attribute (the same codes).

    Returns:
        (codes, inverse, step, origin): sorted unique (M,) uint64 Morton codes, (N,) int64 index of
        each input point's voxel in ``codes`` (None without ``with_inverse``), the voxel edge and
        the float64 (3,) origin.
    """
    pts = _check_points(points)
    if origin is None:
        origin = pts.min(axis=0) if len(pts) else np.zeros(3)
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(origin)):
        raise MapCodecError(f"origin must be finite, got {origin}")
    max_abs = float(max(np.abs(pts).max(initial=0.0), np.abs(origin).max() + extent_hint))
    step = grid_step(max_error, max_abs)
    q = np.floor((pts - origin) / step + 0.5)
    if len(q) and (q.min() < 0 or q.max() >= 2**MAX_DEPTH):
        n_out = int(np.count_nonzero(np.any((q < 0) | (q >= 2**MAX_DEPTH), axis=1)))
        raise MapCodecError(
            f"{n_out} of {len(pts)} points fall outside the codable grid: voxel indices must be "
            f"within [0, 2**{MAX_DEPTH}) (points below the origin, or an extent above "
            f"{step * 2**MAX_DEPTH:.1f} m)"
        )
    morton = morton_encode(q.astype(np.int64))
    if not with_inverse:
        # a sort and a neighbour mask: np.unique without an inverse takes a slower hash path
        codes = np.sort(morton)
        if codes.size > 1:
            codes = codes[np.r_[True, codes[1:] != codes[:-1]]]
        return codes, None, step, origin
    codes, inverse = np.unique(morton, return_inverse=True)
    return codes, inverse.reshape(-1), step, origin


# --- octree -------------------------------------------------------------------------------------


def _pack_suffixes(values: np.ndarray, width: int) -> np.ndarray:
    """(m,) uint64 values -> (m*width,) uint8 bits, value by value, least significant bit first."""
    shifts = np.arange(width, dtype=np.uint64)
    return ((values[:, None] >> shifts) & _U(1)).astype(np.uint8).reshape(-1)


def _unpack_suffixes(bits: np.ndarray, width: int) -> np.ndarray:
    """Inverse of :func:`_pack_suffixes`: (m*width,) bits -> (m,) uint64."""
    b = bits.reshape(-1, width).astype(np.uint64) << np.arange(width, dtype=np.uint64)
    return np.bitwise_or.reduce(b, axis=1) if width else np.zeros(len(b), np.uint64)


def _octree_encode(codes: np.ndarray, depth: int, isolate: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sorted unique leaf Morton codes -> (occupancy bytes, isolation bits, suffix bits).

    Level by level, the internal nodes still in the tree (not isolated) emit their occupancy byte;
    each of their children that is an only child and not yet a leaf emits an isolation bit, and an
    isolated child's single voxel emits the low ``3 * (depth - level)`` bits of its code. With
    ``isolate=False`` every isolation bit is 0: a plain octree, also a valid stream. Measured, the
    plain octree is never more than 0.4% smaller (KITTI at 5-10 mm) and up to 45% larger (dense
    surfaces at 1 mm), so the encoder always isolates rather than paying a second pass.
    """
    active = codes  # leaves under nodes still in the tree, sorted
    occ_parts, iso_parts, suf_parts = [], [], []
    for level in range(depth):
        if len(active) == 0:  # every remaining voxel was isolated
            break
        below = depth - level - 1  # levels under the children
        prefix = active >> _U(3 * below)
        first = np.flatnonzero(np.r_[True, prefix[1:] != prefix[:-1]])
        children = prefix[first]
        n_leaves = np.diff(np.r_[first, len(active)])
        parent = children >> _U(3)
        starts = parent[1:] != parent[:-1]
        pstart = np.r_[True, starts]
        occ_parts.append(
            np.bitwise_or.reduceat(
                np.left_shift(np.uint8(1), (children & _U(7)).astype(np.uint8)),
                np.flatnonzero(pstart),
            )
        )
        if below == 0:
            break
        only = pstart & np.r_[starts, True]
        isolated = only & (n_leaves == 1) & isolate
        iso_parts.append(isolated[only].astype(np.uint8))
        leaf_idx = first[isolated]
        suf_parts.append(_pack_suffixes(active[leaf_idx] & _U((1 << (3 * below)) - 1), 3 * below))
        active = np.delete(active, leaf_idx)

    def cat(parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts) if parts else np.zeros(0, np.uint8)

    return cat(occ_parts), cat(iso_parts), cat(suf_parts)


_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.int64)
_CHILD_BITS = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1, bitorder="little")


def _octree_decode(
    occ: np.ndarray, iso_bits: np.ndarray, suf_bits: np.ndarray, depth: int, n_points: int
) -> np.ndarray:
    """Inverse of :func:`_octree_encode` -> sorted (N,) uint64 leaf codes; strict on every count.

    ``iso_bits`` and ``suf_bits`` are unpacked bit arrays that may carry up to 7 padding bits.
    """
    if depth == 0:
        if len(occ) or len(iso_bits) or len(suf_bits) or n_points:
            raise MapCodecError("an octree of depth 0 must be empty")
        return np.zeros(0, dtype=np.uint64)
    nodes = np.zeros(1, dtype=np.uint64)
    leaves: list[np.ndarray] = []
    n_leaves = 0
    pos = ipos = spos = 0
    for level in range(depth):
        k = len(nodes)
        if pos + k > len(occ):
            raise MapCodecError(
                f"occupancy stream too short: level {level} needs {k} bytes at offset {pos}, stream has {len(occ)}"
            )
        level_occ = occ[pos : pos + k]
        pos += k
        if np.any(level_occ == 0):
            raise MapCodecError(f"occupancy byte 0 at level {level}: a node with no children")
        counts = _POPCOUNT[level_occ]
        if n_leaves + int(counts.sum()) > n_points:
            raise MapCodecError(f"octree level {level + 1} has more nodes than the {n_points} points declared")
        sel = np.flatnonzero(_CHILD_BITS[level_occ].reshape(-1))
        children = (np.repeat(nodes, 8)[sel] << _U(3)) | (sel % 8).astype(np.uint64)
        below = depth - level - 1
        if below == 0:
            leaves.append(children)
            n_leaves += len(children)
            break
        only = np.repeat(counts == 1, counts)
        n_only = int(only.sum())
        if ipos + n_only > len(iso_bits):
            raise MapCodecError(f"isolation stream too short at level {level + 1}")
        isolated = np.zeros(len(children), bool)
        isolated[only] = iso_bits[ipos : ipos + n_only].astype(bool)
        ipos += n_only
        n_iso = int(isolated.sum())
        width = 3 * below
        if spos + n_iso * width > len(suf_bits):
            raise MapCodecError(f"suffix stream too short at level {level + 1}")
        suffix = _unpack_suffixes(suf_bits[spos : spos + n_iso * width], width)
        spos += n_iso * width
        leaves.append((children[isolated] << _U(width)) | suffix)
        n_leaves += n_iso
        nodes = children[~isolated]
    if pos != len(occ):
        raise MapCodecError(f"occupancy stream has {len(occ) - pos} trailing bytes")
    for name, used, bits in (("isolation", ipos, iso_bits), ("suffix", spos, suf_bits)):
        if len(bits) - used >= 8 or np.any(bits[used:]):
            raise MapCodecError(f"{name} stream has trailing data after bit {used}")
    if n_leaves != n_points:
        raise MapCodecError(f"octree has {n_leaves} leaves but the header declares {n_points} points")
    return np.sort(np.concatenate(leaves))


# --- entropy stage ------------------------------------------------------------------------------


def _compress(data: bytes) -> tuple[int, bytes]:
    if not data:
        return METHOD_STORED, b""
    filters = [{"id": lzma.FILTER_LZMA2, "preset": _LZMA_PRESET, "dict_size": _lzma_dict_size(len(data))}]
    packed = lzma.compress(data, format=lzma.FORMAT_RAW, filters=filters)
    if len(packed) >= len(data):
        return METHOD_STORED, data
    return METHOD_LZMA2, packed


def _decompress(method: int, payload: bytes, expected_len: int, what: str) -> bytes:
    if method == METHOD_STORED:
        if len(payload) != expected_len:
            raise MapCodecError(f"{what}: stored payload is {len(payload)} bytes, header says {expected_len}")
        return payload
    if expected_len > _LZMA_MAX_RATIO * len(payload) + _LZMA_SLACK:
        raise MapCodecError(
            f"{what}: declared size {expected_len} is impossible for a {len(payload)}-byte LZMA2 payload"
        )
    filters = [{"id": lzma.FILTER_LZMA2, "dict_size": _lzma_dict_size(expected_len)}]
    dec = lzma.LZMADecompressor(format=lzma.FORMAT_RAW, filters=filters)
    try:
        out = dec.decompress(payload, max_length=expected_len)
        # One more call with room for a byte tells a stream that goes on from one that ends here.
        extra = b"" if dec.eof else dec.decompress(b"", max_length=1)
    except lzma.LZMAError as exc:
        raise MapCodecError(f"{what}: corrupt LZMA2 payload ({exc})") from exc
    if len(out) != expected_len or extra:
        raise MapCodecError(f"{what}: LZMA2 payload does not decode to the declared {expected_len} bytes")
    if not dec.eof:
        raise MapCodecError(f"{what}: LZMA2 payload is truncated (no end marker)")
    if dec.unused_data:
        raise MapCodecError(f"{what}: {len(dec.unused_data)} bytes after the LZMA2 end marker")
    return out


# --- public API ---------------------------------------------------------------------------------


def encode(
    points: np.ndarray,
    max_error: float,
    origin: np.ndarray | None = None,
    attribute: np.ndarray | None = None,
    extent_hint: float = 0.0,
) -> bytes:
    """Encode a point set into a self-describing map blob.

    Args:
        points: (N,3) float32/float64 metres, world frame (any frame; the blob does not record it).
        max_error: per-coordinate (L-inf) error bound in metres, > 0.
        origin: (3,) float grid anchor in metres (a tile corner); default the per-axis minimum.
            Every point must satisfy ``point >= origin - max_error`` per axis.
        attribute: optional (N,) uint8 per point (label, confidence); kept per voxel as the maximum
            over the points that fall into it.
        extent_hint: metres beyond ``origin`` the grid may reach (a tile edge); only widens the
            float32 rounding budget so that tiles of one grid share one step.

    Returns:
        The blob. Deterministic: the same point *set* (any order, any duplicates within a voxel)
        with the same arguments gives the same bytes.
    """
    codes, inverse, step, origin64 = quantise(
        points, max_error, origin, extent_hint, with_inverse=attribute is not None
    )
    n = len(codes)
    if n > _MAX_STREAM // (3 * MAX_DEPTH):
        raise MapCodecError(f"{n} voxels is too many for one blob; cut the map into tiles")
    flags = 0
    attr_bytes = b""
    if attribute is not None:
        attr = np.asarray(attribute)
        if attr.dtype != np.uint8 or attr.shape != (len(inverse),):
            raise MapCodecError(f"attribute must be uint8 of shape ({len(inverse)},), got {attr.dtype} {attr.shape}")
        per_voxel = np.zeros(n, dtype=np.uint8)
        np.maximum.at(per_voxel, inverse, attr)
        attr_bytes = per_voxel.tobytes()
        flags |= FLAG_ATTRIBUTE
    # The largest voxel index's bit length: the top set bit of the largest code (codes are
    # sorted) is bit 3 * (b - 1) + axis of the index with the most bits, b.
    depth = max(1, (int(codes[-1]).bit_length() + 2) // 3) if n else 0
    occ, iso, suf = _octree_encode(codes, depth) if n else (np.zeros(0, np.uint8),) * 3
    raw = [
        occ.tobytes(),
        np.packbits(iso, bitorder="little").tobytes(),
        np.packbits(suf, bitorder="little").tobytes(),
        attr_bytes,
    ]
    coded = [_compress(r) for r in raw[:3]]
    coded.append(_compress(attr_bytes))
    payload = b"".join(c[1] for c in coded)
    head = _HEADER.pack(
        MAGIC,
        VERSION_MAJOR,
        VERSION_MINOR,
        flags,
        float(max_error),
        step,
        *map(float, origin64),
        depth,
        *(c[0] for c in coded),
        b"\0\0\0",
        n,
        *(len(r) for r in raw),
        *(len(c[1]) for c in coded),
        zlib.crc32(payload),
    )
    return head + struct.pack("<I", zlib.crc32(head)) + payload


def read_header(blob: bytes) -> MapHeader:
    """Parse and validate the fixed 100-byte header of a map blob (not the payload)."""
    if not isinstance(blob, bytes | bytearray | memoryview):
        raise MapCodecError(f"map blob must be bytes, got {type(blob).__name__}")
    blob = bytes(blob)
    if len(blob) < 4 and MAGIC.startswith(blob):
        raise MapCodecError(f"map blob truncated: {len(blob)} bytes, header needs {HEADER_SIZE}")
    if blob[:4] != MAGIC:
        raise MapCodecError(f"not a map blob: magic {blob[:4]!r} is not {MAGIC!r}")
    if len(blob) < 6:
        raise MapCodecError(f"map blob truncated: {len(blob)} bytes, header needs {HEADER_SIZE}")
    if blob[4] != VERSION_MAJOR:
        raise MapCodecError(
            f"map blob version {blob[4]}.{blob[5]} is not supported (this decoder reads {VERSION_MAJOR}.x)"
        )
    if len(blob) < HEADER_SIZE:
        raise MapCodecError(f"map blob truncated: {len(blob)} bytes, header needs {HEADER_SIZE}")
    (head_crc,) = struct.unpack_from("<I", blob, _HEADER.size)
    if zlib.crc32(blob[: _HEADER.size]) != head_crc:
        raise MapCodecError("map blob header checksum mismatch (corrupt header)")
    f = _HEADER.unpack_from(blob, 0)
    major, minor, flags, max_error, step = f[1:6]
    origin, depth, methods, reserved, n = f[6:9], f[9], f[10:14], f[14], f[15]
    raw_lens, payload_lens = f[16:20], f[20:24]
    if flags & ~_KNOWN_FLAGS:
        raise MapCodecError(f"map blob has unknown flags 0x{flags:04x}")
    if reserved != b"\0\0\0":
        raise MapCodecError("map blob reserved bytes are not zero")
    for name, m in zip(STREAM_NAMES, methods, strict=True):
        if m not in (METHOD_STORED, METHOD_LZMA2):
            raise MapCodecError(f"map blob {name} stream uses unknown method {m}")
    if not (np.isfinite(max_error) and max_error > 0 and np.isfinite(step)):
        raise MapCodecError(f"map blob has an invalid grid: max_error={max_error}, step={step}")
    if not 0 < step <= 2 * max_error:
        raise MapCodecError(f"map blob step {step} m cannot meet max_error {max_error} m")
    if not all(np.isfinite(v) for v in origin):
        raise MapCodecError("map blob origin is not finite")
    if depth > MAX_DEPTH or (depth == 0) != (n == 0):
        raise MapCodecError(f"map blob octree depth {depth} is inconsistent with {n} points")
    return MapHeader(
        version=(major, minor),
        max_error=max_error,
        step=step,
        origin=tuple(origin),
        depth=depth,
        methods=tuple(methods),
        n_points=n,
        raw_lens=tuple(raw_lens),
        payload_lens=tuple(payload_lens),
        has_attribute=bool(flags & FLAG_ATTRIBUTE),
    )


def decode(blob: bytes, max_points: int = DEFAULT_MAX_POINTS) -> tuple[np.ndarray, np.ndarray | None]:
    """Decode a map blob.

    Args:
        blob: bytes from :func:`encode`.
        max_points: refuse blobs that declare more points (bounds memory on hostile input).

    Returns:
        (points, attribute): (N,3) float32 metres at the voxel centres, in Morton order of the
        voxels, in the frame the encoder was given; (N,) uint8 attribute or None.

    Raises:
        MapCodecError: wrong magic, unsupported version, truncation, checksum mismatch, counts
            that contradict the payload or exceed ``max_points``.
    """
    h = read_header(blob)
    blob = bytes(blob)
    n, depth = h.n_points, h.depth
    if n > max_points:
        raise MapCodecError(f"map blob declares {n} points, above the limit of {max_points}")
    # An octree has at most one internal node per leaf and level, one isolation bit per node and
    # at most 3*depth suffix bits per leaf: anything above is a lie, refused before decompressing.
    limits = (
        n * depth,
        (n * depth + 7) // 8,
        (3 * n * depth + 7) // 8,
        n if h.has_attribute else 0,
    )
    for name, got, lim in zip(STREAM_NAMES, h.raw_lens, limits, strict=True):
        if got > lim:
            raise MapCodecError(
                f"map blob declares a {got}-byte {name} stream, impossible for {n} points at depth {depth}"
            )
    if h.has_attribute and h.raw_lens[STREAM_ATTRIBUTE] != n:
        raise MapCodecError(f"attribute stream has {h.raw_lens[STREAM_ATTRIBUTE]} bytes for {n} points")
    payload = blob[HEADER_SIZE:]
    want = sum(h.payload_lens)
    if len(payload) != want:
        raise MapCodecError(
            f"map blob payload is {len(payload)} bytes, header declares {want} "
            f"({'truncated' if len(payload) < want else 'trailing data'})"
        )
    (payload_crc,) = struct.unpack_from("<I", blob, _HEADER.size - 4)
    if zlib.crc32(payload) != payload_crc:
        raise MapCodecError("map blob payload checksum mismatch (corrupt payload)")
    streams = []
    offset = 0
    for name, method, raw_len, plen in zip(STREAM_NAMES, h.methods, h.raw_lens, h.payload_lens, strict=True):
        streams.append(_decompress(method, payload[offset : offset + plen], raw_len, name))
        offset += plen
    occ = np.frombuffer(streams[STREAM_OCCUPANCY], dtype=np.uint8)
    iso = np.unpackbits(np.frombuffer(streams[STREAM_ISOLATION], np.uint8), bitorder="little")
    suf = np.unpackbits(np.frombuffer(streams[STREAM_SUFFIX], np.uint8), bitorder="little")
    codes = _octree_decode(occ, iso, suf, depth, n)
    attribute = np.frombuffer(streams[STREAM_ATTRIBUTE], np.uint8).copy() if h.has_attribute else None
    q = morton_decode(codes)
    points = (np.asarray(h.origin) + q.astype(np.float64) * h.step).astype(np.float32)
    if not np.all(np.isfinite(points)):
        # an origin or step that the CRC does not catch (a forged header) but float32 cannot hold
        raise MapCodecError(f"map blob decodes to non-finite points (origin {h.origin}, step {h.step:g})")
    return points, attribute


def decode_points(blob: bytes, max_points: int = DEFAULT_MAX_POINTS) -> np.ndarray:
    """:func:`decode` without the attribute: (N,3) float32 metres."""
    return decode(blob, max_points)[0]
