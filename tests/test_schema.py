"""The wire contract: round trips, golden vectors, typed rejections, committed JSON Schemas."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydantic import BaseModel

from schema import codec, generate
from schema.errors import (
    MalformedMessageError,
    OversizedMessageError,
    SchemaError,
    UnknownKindError,
    UnsupportedVersionError,
    WrongIdentifierError,
)
from schema.messages import (
    Ack,
    AreaNode,
    AugmentedCloud,
    CodecParams,
    DepositBox,
    DepositNode,
    HandoverBundle,
    InspectionPolygon,
    MapChunk,
    MapCloud,
    MapTileEntry,
    MapTilePoints,
    MapTileRef,
    MapTiles,
    MineNode,
    Odometry,
    SceneGraph,
    StandoffPlan,
    StandoffTarget,
    Viewpoint,
)

VECTORS = Path(generate.VECTOR_DIR)
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
text = st.text(min_size=0, max_size=12)
ints64 = st.integers(-(2**63), 2**63 - 1)


def vec(n: int):
    return hnp.arrays(np.float64, (n,), elements=finite)


def unit3():
    return vec(3).filter(lambda v: np.linalg.norm(v) > 1e-3).map(lambda v: v / np.linalg.norm(v))


def quat():
    return vec(4).filter(lambda v: np.linalg.norm(v) > 1e-3).map(lambda v: v / np.linalg.norm(v))


@st.composite
def clouds(draw):
    n = draw(st.integers(0, 50))
    return AugmentedCloud(
        stamp_ns=draw(ints64),
        frame_id=draw(text),
        prompts=draw(st.lists(text, max_size=3)),
        xyz=draw(hnp.arrays(np.float32, (n, 3), elements=st.floats(-1e3, 1e3, width=32))),
        confidence=draw(hnp.arrays(np.float32, (n,), elements=st.floats(0, 1, width=32))),
        label=draw(hnp.arrays(np.int32, (n,))),
        instance=draw(hnp.arrays(np.int32, (n,))),
        rgb=draw(hnp.arrays(np.uint32, (n,))),
        in_image=draw(hnp.arrays(np.bool_, (n,))),
    )


@st.composite
def polygons(draw, deposit_id=None, area_id=None):
    lo = draw(vec(3))
    return InspectionPolygon(
        deposit_id=deposit_id if deposit_id is not None else draw(st.integers(0, 10**6)),
        part=draw(st.integers(0, 4)),
        mineral=draw(text),
        corners=draw(hnp.arrays(np.float64, (4, 3), elements=finite)),
        normal=draw(unit3()),
        centroid=draw(vec(3)),
        area_m2=draw(st.floats(0, 1e3)),
        n_points=draw(st.integers(0, 10**7)),
        inlier_ratio=draw(st.floats(0, 1)),
        bbox_min=lo,
        bbox_max=lo + draw(hnp.arrays(np.float64, (3,), elements=st.floats(0, 10))),
        area_id=area_id if area_id is not None else draw(st.integers(-1, 100)),
    )


@st.composite
def graphs(draw):
    n = draw(st.integers(0, 4))
    deposits = []
    for i in range(n):
        p = draw(polygons(deposit_id=i, area_id=0))
        deposits.append(
            DepositNode(
                deposit_id=i,
                mineral=p.mineral,
                area_id=0,
                box=DepositBox(bbox_min=p.bbox_min, bbox_max=p.bbox_max, n_points=3, n_observations=2),
                polygons=[p],
            )
        )
    areas = [
        AreaNode(
            area_id=0,
            deposit_ids=list(range(n)),
            centroid=draw(vec(3)),
            extent=[1.0, 2.0, 3.0],
            density=1.5,
            priority_rank=0,
            assigned_inspector=0,
        )
    ]
    return SceneGraph(
        mine=MineNode(mine_id=draw(text), bbox_min=[0, 0, 0], bbox_max=[1, 1, 1]), areas=areas, deposits=deposits
    )


hashes = st.binary(max_size=16).map(lambda b: hashlib.sha256(b).hexdigest())
tiles = st.builds(
    MapTileRef,
    tile_key=st.tuples(st.integers(-99, 99), st.integers(-99, 99), st.integers(-9, 9)).map(
        lambda t: "_".join(map(str, t))
    ),
    content_hash=hashes,
    codec=text,
    n_points=st.integers(0, 10**9),
    n_bytes=st.integers(0, 10**9),
    max_error_m=st.floats(1e-4, 1.0),
)


@st.composite
def bundles(draw):
    graph = draw(graphs())
    return HandoverBundle(
        bundle_version=draw(st.integers(1, 10**6)),
        mission_id=draw(text),
        created_ns=draw(ints64),
        explorer_id=draw(text),
        scene_graph=graph,
        polygons=[p for d in graph.deposits for p in d.polygons],
        tiles=draw(st.lists(tiles, max_size=4)),
        codec=CodecParams(name="pmc1", version=1, max_error_m=0.01, tile_size_m=10.0),
    )


@st.composite
def chunks(draw):
    data = draw(st.binary(max_size=256))
    return MapChunk(content_hash=hashlib.sha256(data).hexdigest(), data=data)


@st.composite
def signed_bundles(draw):
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from schema import signing

    inner = codec.encode(
        draw(bundles()), mission_id="m", sender="e", seq=draw(st.integers(0, 99)), stamp_ns=draw(ints64)
    )
    return signing.sign(inner, Ed25519PrivateKey.from_private_bytes(draw(st.binary(min_size=32, max_size=32))))


@st.composite
def plans(draw):
    targets = [
        StandoffTarget(
            deposit_id=i,
            area_id=0,
            order=i,
            position=draw(vec(3)),
            orientation_xyzw=draw(quat()),
            heading=draw(unit3()),
            standoff_m=1.0,
            viewpoints=[
                Viewpoint(position=draw(vec(3)), orientation_xyzw=draw(quat())) for _ in range(draw(st.integers(0, 3)))
            ],
        )
        for i in range(draw(st.integers(0, 3)))
    ]
    return StandoffPlan(
        mission_id=draw(text), inspector_id=draw(text), bundle_version=draw(st.integers(1, 99)), targets=targets
    )


@st.composite
def map_tiles(draw):
    """A MapTiles delta: a manifest of distinct tiles, some of them sent with points inside them."""
    size = draw(st.sampled_from([0.5, 2.0, 10.0]))
    keys = draw(
        st.lists(st.tuples(st.integers(-50, 50), st.integers(-50, 50), st.integers(-3, 3)), max_size=6, unique=True)
    )
    snapshot = draw(st.booleans())
    manifest, sent = [], []
    for key in keys:
        n = draw(st.integers(0, 20))
        revision = draw(st.integers(0, 10**6))
        manifest.append(MapTileEntry(tile_key="_".join(map(str, key)), revision=revision, n_points=n))
        if snapshot or draw(st.booleans()):
            frac = draw(hnp.arrays(np.float64, (n, 3), elements=st.floats(0.01, 0.99)))
            xyz = ((np.asarray(key, np.float64) + frac) * size).astype(np.float32)
            sent.append(MapTilePoints(tile_key=manifest[-1].tile_key, revision=revision, xyz=xyz))
    return MapTiles(
        stamp_ns=draw(ints64),
        voxel_m=draw(st.floats(0.001, 1.0)),
        tile_size_m=size,
        frames=draw(st.integers(0, 10**6)),
        map_epoch=draw(ints64),
        snapshot=snapshot,
        manifest=manifest,
        tiles=sent,
    )


MESSAGES = {
    "augmented_cloud": clouds(),
    "map_cloud": st.builds(
        MapCloud,
        stamp_ns=ints64,
        voxel_m=st.floats(0.001, 1.0),
        frames=st.integers(0, 10**6),
        xyz=hnp.arrays(np.float32, st.tuples(st.integers(0, 40), st.just(3)), elements=st.floats(-1e3, 1e3, width=32)),
    ),
    "map_tiles": map_tiles(),
    "odometry": st.builds(Odometry, stamp_ns=ints64, position=vec(3), orientation_xyzw=quat()),
    "inspection_polygon": polygons(),
    "scene_graph": graphs(),
    "map_tile_ref": tiles,
    "handover_bundle": bundles(),
    "signed_bundle": signed_bundles(),
    "map_chunk": chunks(),
    "ack": st.builds(
        Ack,
        inspector_id=text,
        mission_id=text,
        bundle_version=st.integers(1, 99),
        tiles_held=st.lists(hashes, max_size=3),
        complete=st.booleans(),
    ),
    "standoff_plan": plans(),
}


def _assert_same(a, b):
    """Deep equality of two messages, arrays compared exactly with their dtype."""
    assert type(a) is type(b)
    for name in type(a).model_fields:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
        elif isinstance(x, list):
            assert len(x) == len(y), name
            for u, v in zip(x, y, strict=True):
                if isinstance(u, BaseModel):
                    _assert_same(u, v)
                else:
                    assert u == v, name
        elif isinstance(x, BaseModel):
            _assert_same(x, y)
        else:
            assert x == y, name


def test_every_message_kind_has_a_strategy():
    from schema.messages import MESSAGE_TYPES

    assert set(MESSAGES) == set(MESSAGE_TYPES)


@pytest.mark.parametrize("kind", sorted(MESSAGES))
def test_round_trip(kind):
    @SETTINGS
    @given(MESSAGES[kind], st.integers(0, 2**64 - 1), ints64)
    def check(message, seq, stamp):
        blob = codec.encode(message, mission_id="m", sender="s", seq=seq, stamp_ns=stamp)
        decoded = codec.decode(blob)
        assert decoded.envelope.kind == kind and decoded.envelope.seq == seq and decoded.envelope.stamp_ns == stamp
        _assert_same(message, decoded.message)
        # Deterministic: the decoded message encodes to the same bytes.
        assert codec.encode(decoded.message, mission_id="m", sender="s", seq=seq, stamp_ns=stamp) == blob

    check()


def test_arrays_travel_as_raw_bytes_not_lists():
    cloud = AugmentedCloud(
        stamp_ns=0,
        xyz=np.ones((1000, 3), np.float32),
        confidence=np.zeros(1000, np.float32),
        label=np.zeros(1000, np.int32),
        instance=np.zeros(1000, np.int32),
        rgb=np.zeros(1000, np.uint32),
        in_image=np.ones(1000, bool),
    )
    blob = codec.encode(cloud, mission_id="m", sender="s", seq=0, stamp_ns=0)
    tree = codec.unpack_tree(blob)
    assert tree["payload"]["xyz"] == {"dtype": "<f4", "shape": [1000, 3], "data": np.ones((1000, 3), "<f4").tobytes()}
    assert len(blob) < 1000 * (12 + 4 * 4 + 1) + 400


def _vector_cases():
    return sorted(p.stem for p in VECTORS.glob("*.msgpack"))


@pytest.mark.parametrize("name", _vector_cases())
def test_golden_vector(name):
    blob = (VECTORS / f"{name}.msgpack").read_bytes()
    doc = json.loads((VECTORS / f"{name}.json").read_text())
    if not doc["valid"]:
        with pytest.raises(SchemaError) as info:
            codec.decode(blob)
        assert type(info.value).__name__ == doc["error"]
        return
    decoded = codec.decode(blob)
    assert decoded.envelope.model_dump(mode="json", exclude={"payload"}) == doc["envelope"]
    assert decoded.message.model_dump(mode="json") == doc["payload"]


def test_golden_values_spelled_out():
    """A few values typed by hand, so the vectors cannot drift with the generator unnoticed."""
    odom = codec.decode_as((VECTORS / "odometry.msgpack").read_bytes(), Odometry)
    assert odom.stamp_ns == 1_765_000_000_123_456_789
    assert odom.position.tolist() == [12.5, -3.25, 0.75] and odom.orientation_xyzw.tolist() == [0.0, 0.0, 0.6, 0.8]
    bundle = codec.decode_as((VECTORS / "handover_bundle.msgpack").read_bytes(), HandoverBundle)
    assert bundle.bundle_version == 3 and [p.deposit_id for p in bundle.polygons] == [1, 2, 5]
    assert bundle.polygons[0].corners.tolist()[2] == [1.5, 2.0, 1.25]
    assert [a.priority_rank for a in bundle.scene_graph.areas] == [0, 1]


def test_committed_schema_files_are_fresh():
    stale = generate.stale_files()
    assert not stale, f"run `python -m schema.generate`: stale {[str(p) for p in stale]}"


@pytest.mark.parametrize("name", [p.stem for p in VECTORS.glob("*.json") if json.loads(p.read_text())["valid"]])
def test_vectors_validate_against_json_schema(name):
    """The JSON rendering validates against the committed schemas (the Node test does the msgpack one)."""
    doc = json.loads((VECTORS / f"{name}.json").read_text())
    schemas = {p.name: json.loads(p.read_text()) for p in generate.JSON_DIR.glob("*.json")}
    jsonschema.validate({**doc["envelope"], "payload": doc["payload"]}, schemas["envelope.json"])
    jsonschema.validate(doc["payload"], schemas[f"{doc['envelope']['kind']}.json"])


ODOM = codec.encode(
    Odometry(stamp_ns=1, position=[1, 2, 3], orientation_xyzw=[0, 0, 0, 1]),
    mission_id="m",
    sender="s",
    seq=0,
    stamp_ns=1,
)


def _patched(payload=None, **header):
    tree = codec.unpack_tree(ODOM)
    tree.update(header)
    tree["payload"].update(payload or {})
    return codec.pack_tree(tree)


@pytest.mark.parametrize(
    "blob, error",
    [
        (_patched(identifier="other.robot"), WrongIdentifierError),
        (_patched(identifier=None), WrongIdentifierError),
        (_patched(schema_version="2.0.0"), UnsupportedVersionError),
        (_patched(schema_version="0.9.0"), UnsupportedVersionError),
        (_patched(schema_version="one"), MalformedMessageError),
        (_patched(kind="teleport"), UnknownKindError),
        (_patched({"position": {"dtype": "<f8", "shape": [2**40], "data": b"\0" * 24}}), OversizedMessageError),
        (_patched({"position": {"dtype": "<f8", "shape": [1000], "data": b"\0" * 24}}), OversizedMessageError),
        (_patched({"position": {"dtype": "<f8", "shape": [2], "data": b"\0" * 24}}), MalformedMessageError),
        (_patched({"position": {"dtype": ">f8", "shape": [3], "data": b"\0" * 24}}), MalformedMessageError),
        (_patched({"position": {"dtype": "<f4", "shape": [3], "data": b"\0" * 12}}), MalformedMessageError),
        (_patched({"position": [1.0, float("nan"), 0.0]}), MalformedMessageError),
        (_patched({"orientation_xyzw": [0.0, 0.0, 0.0, 2.0]}), MalformedMessageError),
        (_patched({"stamp_ns": "yesterday"}), MalformedMessageError),
        (_patched(seq=-1), MalformedMessageError),
        (ODOM + b"\x00", MalformedMessageError),
        (codec.pack_tree([1, 2, 3]), MalformedMessageError),
        # {"identifier": ..., "t": ext type 1 holding b"x"}: the nil packed last swapped for fixext1 bytes.
        (codec.pack_tree({"identifier": "persephone.handover", "t": None})[:-1] + b"\xd4\x01x", MalformedMessageError),
        (b"", MalformedMessageError),
    ],
)
def test_rejections_are_typed(blob, error):
    with pytest.raises(error):
        codec.decode(blob)


def test_every_truncation_is_rejected():
    for cut in range(len(ODOM)):
        with pytest.raises(SchemaError):
            codec.decode(ODOM[:cut])


def test_oversized_message_refused_before_parsing():
    with pytest.raises(OversizedMessageError):
        codec.decode(ODOM, max_bytes=10)


def test_expected_kind_mismatch():
    with pytest.raises(UnknownKindError, match="expected a 'ack'"):
        codec.decode_as(ODOM, Ack)


def test_newer_minor_unknown_fields_are_ignored():
    decoded = codec.decode(_patched({"new_thing": 5}, schema_version="1.9.2", relay="r2"))
    assert decoded.message.position.tolist() == [1.0, 2.0, 3.0]


def test_chunk_hash_is_checked():
    with pytest.raises(MalformedMessageError, match="hash mismatch"):
        blob = codec.encode(
            MapChunk.model_construct(content_hash="0" * 64, data=b"abc"), mission_id="m", sender="s", seq=0, stamp_ns=0
        )
        codec.decode(blob)


@SETTINGS
@given(st.binary(max_size=400))
def test_random_bytes_never_escape_as_untyped(blob):
    try:
        codec.decode(blob)
    except SchemaError:
        pass


@SETTINGS
@given(st.integers(0, len(ODOM) - 1), st.integers(0, 7))
def test_bit_flips_are_typed_or_decode(index, bit):
    flipped = bytearray(ODOM)
    flipped[index] ^= 1 << bit
    try:
        codec.decode(bytes(flipped))
    except SchemaError:
        pass


def _n_values(tree) -> int:
    if isinstance(tree, dict):
        return 1 + sum(_n_values(k) + _n_values(v) for k, v in tree.items())
    if isinstance(tree, list):
        return 1 + sum(_n_values(v) for v in tree)
    return 1


wire_trees = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=40)
    | st.binary(max_size=300),
    lambda children: st.lists(children, max_size=20) | st.dictionaries(st.text(max_size=5), children, max_size=20),
    max_leaves=60,
)


@SETTINGS
@given(wire_trees)
def test_value_count_walks_every_msgpack_type(tree):
    """The pre-parse walk counts exactly the values unpackb would build: the bound holds at the
    count and refuses one fewer."""
    blob = codec.pack_tree(tree)
    n = _n_values(tree)
    codec._check_value_count(blob, n)
    with pytest.raises(OversizedMessageError, match=f"more than {n - 1} values"):
        codec._check_value_count(blob, n - 1)


@pytest.mark.parametrize(
    "tree",
    [list(range(70_000)), {str(i): None for i in range(70_000)}, "s" * 70_000, b"b" * 70_000, ["x" * 300, b"y" * 300]],
)
def test_value_count_of_16_and_32_bit_headers(tree):
    blob = codec.pack_tree(tree)
    codec._check_value_count(blob, _n_values(tree))
    with pytest.raises(OversizedMessageError):
        codec._check_value_count(blob, _n_values(tree) - 1)


def test_many_tiny_values_are_refused_before_they_are_built():
    """4 MiB of one-byte empty maps would be ~300 MB of Python dicts (~18 GB at the byte bound):
    refused by count, under its own typed error, without unpacking."""
    n = 4 * 2**20
    blob = b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n
    with pytest.raises(OversizedMessageError, match="values"):
        codec.decode(blob)
    # A real message is far below the bound: the golden bundle holds ~600 values.
    bundle = (VECTORS / "handover_bundle.msgpack").read_bytes()
    codec.decode(bundle, max_values=1000)
    with pytest.raises(OversizedMessageError):
        codec.decode(bundle, max_values=500)


def _golden_tiles_payload() -> dict:
    return codec.unpack_tree(
        codec.encode(generate.golden_messages()["map_tiles"], mission_id="m", sender="s", seq=1, stamp_ns=1)
    )["payload"]


def _with_payload(payload: dict) -> bytes:
    tree = codec.unpack_tree(
        codec.encode(generate.golden_messages()["map_tiles"], mission_id="m", sender="s", seq=1, stamp_ns=1)
    )
    tree["payload"] = payload
    return codec.pack_tree(tree)


def _nan_points(p: dict) -> None:
    xyz = np.frombuffer(p["tiles"][0]["xyz"]["data"], np.float32).copy()
    xyz[1] = np.nan
    p["tiles"][0]["xyz"]["data"] = xyz.tobytes()


def _outside_points(p: dict) -> None:
    xyz = np.frombuffer(p["tiles"][0]["xyz"]["data"], np.float32).copy()
    xyz[0] = 10.5  # tile 0_0_0 ends at x = 10 m
    p["tiles"][0]["xyz"]["data"] = xyz.tobytes()


MAP_TILES_HOSTILE = {
    "key with spaces": lambda p: p["manifest"][0].update(tile_key="1_ 2_3"),
    "key with a fourth index": lambda p: p["manifest"][0].update(tile_key="1_2_3_4"),
    "key out of range": lambda p: p["manifest"][0].update(tile_key=f"{2**41}_0_0"),
    "key with too many digits": lambda p: p["manifest"][0].update(tile_key="12345678901234_0_0"),
    "payload tile not in the manifest": lambda p: p["tiles"][0].update(tile_key="5_5_5"),
    "payload at another revision": lambda p: p["tiles"][0].update(revision=8),
    "manifest point count disagrees": lambda p: p["manifest"][1].update(n_points=3),
    "manifest tile twice": lambda p: p["manifest"].append(dict(p["manifest"][0])),
    "payload tile twice": lambda p: p["tiles"].append(dict(p["tiles"][0])),
    "NaN point": _nan_points,
    "point outside its tile": _outside_points,
    "snapshot without every tile": lambda p: p.update(snapshot=True),
    "negative revision": lambda p: p["manifest"][0].update(revision=-1),
    "infinite tile size": lambda p: p.update(tile_size_m=float("inf")),
}


@pytest.mark.parametrize("case", sorted(MAP_TILES_HOSTILE))
def test_map_tiles_hostile_payloads_are_refused(case):
    assert (
        codec.decode_as(_with_payload(_golden_tiles_payload()), MapTiles).tiles[0].tile_key == "0_0_0"
    )  # the base case is valid
    payload = _golden_tiles_payload()
    MAP_TILES_HOSTILE[case](payload)
    with pytest.raises(MalformedMessageError):
        codec.decode(_with_payload(payload))


@SETTINGS
@given(map_tiles().filter(lambda m: m.tiles), st.data())
def test_map_tiles_refuses_a_sent_tile_the_manifest_lacks(message, data):
    victim = data.draw(st.sampled_from(message.tiles)).tile_key
    payload = codec.unpack_tree(codec.encode(message, mission_id="m", sender="s", seq=1, stamp_ns=1))
    assert codec.decode_as(codec.pack_tree(payload), MapTiles).manifest == message.manifest
    payload["payload"]["manifest"] = [r for r in payload["payload"]["manifest"] if r["tile_key"] != victim]
    with pytest.raises(MalformedMessageError, match="not in the manifest"):
        codec.decode(codec.pack_tree(payload))


def test_a_1_4_bundle_decodes_without_the_1_5_fields():
    """(1.5) Minor bump: what a 1.4 Explorer sends (no alignment) decodes, alignment None."""
    decoded = codec.decode((VECTORS / "older_minor.msgpack").read_bytes())
    assert decoded.envelope.schema_version == "1.4.0"
    assert "alignment" not in codec.unpack_tree((VECTORS / "older_minor.msgpack").read_bytes())["payload"]
    assert decoded.message.alignment is None and decoded.message.explorer_id == "explorer-1"
    plan = codec.decode_as(_patched_plan(), StandoffPlan)
    assert plan.bundles == [] and all(t.sources == [] for t in plan.targets)


def _patched_plan() -> bytes:
    """The golden plan as a 1.4 sender writes it: no `bundles`, no target `sources`."""
    tree = codec.unpack_tree((VECTORS / "standoff_plan.msgpack").read_bytes())
    tree["schema_version"] = "1.4.0"
    del tree["payload"]["bundles"]
    for t in tree["payload"]["targets"]:
        del t["sources"]
    return codec.pack_tree(tree)


def _alignment(**changes):
    from schema.messages import FrameAlignment

    fields = {"world_from_odom": np.eye(4), "status": "surveyed", **changes}
    return FrameAlignment(**fields)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"world_from_odom": np.diag([1.0, 1.0, -1.0, 1.0])}, "not a rotation"),
        ({"world_from_odom": np.vstack([np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0]])}, "last row"),
        ({"world_from_odom": np.full((4, 4), np.nan)}, "NaN"),
        ({"world_from_odom": np.eye(3)}, "shape"),
        ({"status": "refused"}, "reason"),
        ({"status": "registered"}, "names the Explorer"),
        ({"status": "guessed"}, "surveyed"),
    ],
)
def test_frame_alignment_refuses_what_is_no_rigid_transform(changes, message):
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=message):
        _alignment(**changes)


def test_fleet_fields_are_bounded_and_checked():
    from pydantic import ValidationError

    from schema import limits
    from schema.messages import DepositSource, ExplorerVersion

    golden = generate.golden_messages()
    target = golden["standoff_plan"].targets[0]
    twice = [DepositSource(explorer_id="explorer-1", deposit_id=1)] * 2
    with pytest.raises(ValidationError, match="twice"):
        StandoffPlan.model_validate(
            {**golden["standoff_plan"].model_dump(), "targets": [{**target.model_dump(), "sources": twice}]}
        )
    with pytest.raises(ValidationError, match="sorted"):
        golden["standoff_plan"].model_validate(
            {
                **golden["standoff_plan"].model_dump(),
                "bundles": [
                    ExplorerVersion(explorer_id="b", bundle_version=1),
                    ExplorerVersion(explorer_id="a", bundle_version=1),
                ],
            }
        )
    many = [DepositSource(explorer_id=f"e{i}", deposit_id=1) for i in range(limits.SOURCES_PER_TARGET + 1)]
    with pytest.raises(ValidationError, match="at most"):
        StandoffPlan.model_validate(
            {**golden["standoff_plan"].model_dump(), "targets": [{**target.model_dump(), "sources": many}]}
        )
    # kind_bound covers the new fields (an unbounded one raises UnboundedFieldError)
    assert codec.kind_bound(StandoffPlan).max_bytes > 0 and codec.kind_bound(HandoverBundle).max_bytes > 0
