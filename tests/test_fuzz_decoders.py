"""Property-based fuzzing of every decoder at the edge, beyond tests/test_schema.py (random
bytes and bit flips of one odometry blob) and tests/test_map_codec.py (truncations and bit flips
of one blob): for *every* message kind, truncated, oversized, retyped fields, foreign
identifiers and future major versions; hostile array maps; chunks whose hash lies; map codec
blobs mutated with their CRCs recomputed (so the mutation reaches the stream decoders); tiles
under random keys; and live ROS 2 messages that are valid CDR but nonsense. The only thing a
decoder may do with bad input is raise its own typed error (a ValueError); what it accepts must
re-encode to the same bytes, with an envelope field kept exactly as sent."""

from __future__ import annotations

import hashlib
import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from test_schema import MESSAGES

from explorer.datasets.ros_live import LiveRosFrames
from explorer.handover import map_codec
from explorer.handover.map_codec import MapCodecError
from explorer.handover.tiles import TileError, decode_tile, encode_tiles
from schema import codec
from schema.errors import (
    MalformedMessageError,
    OversizedMessageError,
    SchemaError,
    UnsupportedVersionError,
    WrongIdentifierError,
)
from schema.generate import golden_messages
from schema.messages import MapChunk, MapCloud

FUZZ = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much]
)
KINDS = sorted(MESSAGES)
wire_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70).filter(lambda v: -(2**63) <= v < 2**64)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=5), children, max_size=3),
    max_leaves=8,
)


def _blob(message) -> bytes:
    return codec.encode(message, mission_id="m", sender="s", seq=1, stamp_ns=2)


def _decode_typed(blob: bytes, **kwargs) -> codec.Decoded | None:
    """Refused with the codec's own typed error (None), or accepted, and then the message must be
    a fixed point of the codec: encoding what was decoded and decoding that again gives the same
    envelope and the same bytes (nothing accepted that the schema cannot carry)."""
    try:
        decoded = codec.decode(blob, **kwargs)
    except SchemaError:
        return None
    env = decoded.envelope
    again_blob = codec.encode(
        decoded.message, mission_id=env.mission_id, sender=env.sender, seq=env.seq, stamp_ns=env.stamp_ns
    )
    again = codec.decode(again_blob, **kwargs)
    assert again.envelope.model_dump(exclude={"payload"}) == env.model_dump(exclude={"payload"})
    assert type(again.message) is type(decoded.message) and again.message.KIND == env.kind
    assert (
        codec.encode(again.message, mission_id=env.mission_id, sender=env.sender, seq=env.seq, stamp_ns=env.stamp_ns)
        == again_blob
    )
    return decoded


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_truncated_is_refused(kind):
    @FUZZ
    @given(MESSAGES[kind], st.data())
    def check(message, data):
        blob = _blob(message)
        cut = data.draw(st.integers(0, len(blob) - 1))
        with pytest.raises(SchemaError):
            codec.decode(blob[:cut])

    check()


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_oversized_foreign_or_future_is_refused(kind):
    @FUZZ
    @given(MESSAGES[kind], st.integers(3, 99), st.text(max_size=20).filter(lambda s: s != "persephone.handover"))
    def check(message, major, identifier):
        blob = _blob(message)
        with pytest.raises(OversizedMessageError):
            codec.decode(blob, max_bytes=len(blob) - 1)
        tree = codec.unpack_tree(blob)
        with pytest.raises(UnsupportedVersionError):
            codec.decode(codec.pack_tree({**tree, "schema_version": f"{major}.0.0"}))
        with pytest.raises(WrongIdentifierError):
            codec.decode(codec.pack_tree({**tree, "identifier": identifier}))

    check()


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_with_a_retyped_field_is_typed_or_decodes(kind):
    @FUZZ
    @given(MESSAGES[kind], st.data(), wire_values)
    def check(message, data, value):
        tree = codec.unpack_tree(_blob(message))
        target = data.draw(st.sampled_from(["payload", "envelope"]))
        if target == "payload" and tree["payload"]:
            field = data.draw(st.sampled_from(sorted(tree["payload"])))
            tree["payload"][field] = value
        else:
            field = data.draw(st.sampled_from(["kind", "mission_id", "sender", "seq", "stamp_ns", "payload"]))
            tree[field] = value
        decoded = _decode_typed(codec.pack_tree(tree))
        if decoded is not None and target == "envelope" and field in ("mission_id", "sender", "seq", "stamp_ns"):
            # accepted only as it was sent: never a string taken for a number or the reverse
            kept = getattr(decoded.envelope, field)
            assert kept == value and type(kept) is type(value), (field, value, kept)
        if decoded is not None and target == "payload" and tree["payload"]:
            # the retyped field came through as a value of the field's own type, not the garbage
            # under another type (a payload field's garbage decodes only where the type allows it)
            original = getattr(message, field)
            if original is not None:  # an optional field may take any value of its type
                assert type(getattr(decoded.message, field)) is type(original), (field, value)

    check()


MAP_CLOUD = MapCloud(stamp_ns=1, voxel_m=0.05, frames=2, xyz=np.arange(12, dtype=np.float32).reshape(4, 3))


@FUZZ
@given(
    st.one_of(st.text(max_size=6), st.integers(-(2**63), 2**63 - 1), st.none()),
    st.lists(st.integers(-3, 2**40) | st.booleans() | st.text(max_size=2), max_size=4),
    st.binary(max_size=64),
)
def test_hostile_array_maps_are_typed(dtype, shape, data):
    tree = codec.unpack_tree(_blob(MAP_CLOUD))
    tree["payload"]["xyz"] = {"dtype": dtype, "shape": shape, "data": data}
    _decode_typed(codec.pack_tree(tree))


@FUZZ
@given(
    st.one_of(st.text(max_size=6), st.integers(-(2**63), 2**63 - 1), st.none()),
    st.lists(st.integers(-3, 2**40) | st.booleans() | st.text(max_size=2), max_size=4),
    st.binary(max_size=64),
    st.sampled_from(["xyz", "revision", "tile_key"]),
)
def test_hostile_map_tiles_payload_tiles_are_typed(dtype, shape, data, field):
    """The array nested in a MapTiles payload tile (1.3), and its key and revision, as garbage."""
    tree = codec.unpack_tree(_blob(golden_messages()["map_tiles"]))
    tile = tree["payload"]["tiles"][0]
    tile[field] = (
        {"dtype": dtype, "shape": shape, "data": data} if field == "xyz" else (data if field == "tile_key" else dtype)
    )
    _decode_typed(codec.pack_tree(tree))


@FUZZ
@given(st.binary(max_size=300), st.binary(min_size=32, max_size=32))
def test_a_chunk_whose_hash_lies_is_refused(data, other):
    claimed = hashlib.sha256(other).hexdigest()
    assume(claimed != hashlib.sha256(data).hexdigest())
    blob = codec.encode(
        MapChunk.model_construct(content_hash=claimed, data=data), mission_id="m", sender="s", seq=0, stamp_ns=0
    )
    with pytest.raises(MalformedMessageError, match="hash mismatch"):
        codec.decode(blob)
    good = codec.decode_as(
        codec.encode(
            MapChunk(content_hash=hashlib.sha256(data).hexdigest(), data=data),
            mission_id="m",
            sender="s",
            seq=0,
            stamp_ns=0,
        ),
        MapChunk,
    )
    assert good.data == data


# -- map codec and tiles --------------------------------------------------------------------------
def _recrc(blob: bytearray) -> bytes:
    """Make both CRCs of an XMAP blob valid again (docs/handover.md section 3)."""
    struct.pack_into("<I", blob, 92, zlib.crc32(bytes(blob[100:])))
    struct.pack_into("<I", blob, 96, zlib.crc32(bytes(blob[:96])))
    return bytes(blob)


@pytest.fixture(scope="module")
def xmap_blob():
    rng = np.random.default_rng(7)
    pts = np.concatenate([rng.uniform(0, 2, (300, 3)), rng.uniform(0, 0.2, (200, 3)) + 1.0])
    return map_codec.encode(pts, 0.005, origin=np.zeros(3), attribute=rng.integers(0, 255, len(pts)).astype(np.uint8))


def test_an_xmap_origin_float32_cannot_hold_is_a_codec_error(xmap_blob):
    """Found by the fuzz test below: byte 31 (the origin's x) set to 0x48 makes x ~1e40, which the
    CRCs cannot catch once recomputed and float32 turns into inf."""
    blob = bytearray(xmap_blob)
    blob[31] = 72
    with pytest.raises(MapCodecError, match="non-finite"):
        map_codec.decode(_recrc(blob), max_points=10_000)


def test_mutated_xmap_with_valid_crcs_is_a_codec_error_or_decodes_in_bounds(xmap_blob):
    @FUZZ
    @given(st.lists(st.tuples(st.integers(0, len(xmap_blob) - 1), st.integers(0, 255)), min_size=1, max_size=4))
    def check(edits):
        blob = bytearray(xmap_blob)
        for i, v in edits:
            blob[i] = v
        try:
            points, _ = map_codec.decode(_recrc(blob), max_points=10_000)
        except MapCodecError:
            return
        assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 3 and len(points) <= 10_000
        assert np.all(np.isfinite(points))

    check()


@FUZZ
@given(st.tuples(st.integers(-5, 5), st.integers(-5, 5), st.integers(-5, 5)), st.binary(max_size=200))
def test_tiles_under_random_keys_or_random_bytes_are_refused(key, junk):
    pts = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    ((true_key, blob),) = encode_tiles(pts, 10.0, 0.01).items()
    if key != true_key:
        with pytest.raises((TileError, MapCodecError)):
            decode_tile(key, blob, 10.0)
    with pytest.raises((TileError, MapCodecError)):
        decode_tile(key, junk, 10.0)


# -- live ROS 2 input: valid CDR, nonsense content -------------------------------------------------
@pytest.fixture(scope="module")
def ros():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _header(ros, sec: int, frame: str = "lidar"):
    T = ros.types
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=0), frame_id=frame)


u32 = st.integers(0, 70)


def test_nonsense_point_clouds_and_images_are_value_errors(ros):
    T = ros.types
    fields = st.lists(
        st.builds(
            lambda name, off, dt, n: T["sensor_msgs/msg/PointField"](name=name, offset=off, datatype=dt, count=n),
            st.sampled_from(["x", "y", "z", "intensity", "x"]),
            st.integers(0, 40),
            st.integers(0, 9),
            st.integers(0, 3),
        ),
        max_size=5,
    )

    @FUZZ
    @given(
        fields,
        u32,
        u32,
        st.integers(0, 40),
        st.integers(0, 200),
        st.binary(max_size=600),
        st.booleans(),
        st.sampled_from(["rgb8", "bgr8", "mono8", "mono16", "rgba8", "32FC1", "yuv422", ""]),
        st.integers(0, 300),
    )
    def check(pfields, height, width, point_step, row_step, data, big, encoding, step):
        live = LiveRosFrames(slop_ns=10**8)
        raw = np.frombuffer(data, np.uint8)
        cloud = T["sensor_msgs/msg/PointCloud2"](
            header=_header(ros, 1),
            height=height,
            width=width,
            fields=pfields,
            is_bigendian=big,
            point_step=point_step,
            row_step=row_step,
            data=raw,
            is_dense=False,
        )
        image = T["sensor_msgs/msg/Image"](
            header=_header(ros, 1, "camera"),
            height=height,
            width=width,
            encoding=encoding,
            is_bigendian=big,
            step=step,
            data=raw,
        )
        for role, msg, typename in (
            ("cloud", cloud, "sensor_msgs/msg/PointCloud2"),
            ("labels", image, "sensor_msgs/msg/Image"),
        ):
            try:
                live.push(role, ros.serialize_cdr(msg, typename))
            except ValueError:
                pass

    check()


def test_nonsense_camera_info_and_transforms_are_value_errors_or_dropped(ros):
    T = ros.types
    floats = st.floats(allow_nan=True, allow_infinity=True, width=64)

    @FUZZ
    @given(
        u32,
        u32,
        st.lists(floats, min_size=9, max_size=9),
        st.sampled_from(["plumb_bob", "equidistant", "fisheye", ""]),
        st.lists(floats, min_size=4, max_size=4),
        st.lists(floats, min_size=3, max_size=3),
    )
    def check(height, width, k, model, q, t):
        live = LiveRosFrames(slop_ns=10**8)
        info = T["sensor_msgs/msg/CameraInfo"](
            header=_header(ros, 1, "camera"),
            height=height,
            width=width,
            distortion_model=model,
            d=np.zeros(5),
            k=np.array(k),
            r=np.eye(3).ravel(),
            p=np.zeros(12),
            binning_x=0,
            binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )
        tf = T["geometry_msgs/msg/TransformStamped"](
            header=_header(ros, 1, "base_link"),
            child_frame_id="lidar",
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
            ),
        )
        for role, msg, typename in (
            ("camera_info", info, "sensor_msgs/msg/CameraInfo"),
            ("tf_static", T["tf2_msgs/msg/TFMessage"](transforms=[tf]), "tf2_msgs/msg/TFMessage"),
        ):
            try:
                live.push(role, ros.serialize_cdr(msg, typename))
            except ValueError:
                pass
        if live.camera is not None:  # what was accepted is a usable calibration
            assert np.all(np.isfinite(live.camera.K)) and live.camera.K[0, 0] > 0 and live.camera.width > 0

    check()
