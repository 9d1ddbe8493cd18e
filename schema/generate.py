"""Generate the committed JSON Schema files (`schema/json/`) and golden vectors (`schema/vectors/`).

    python -m schema.generate          # rewrite both folders
    python -m schema.generate --check  # exit 1 if anything committed is stale

Golden vectors are fixed example messages: `<name>.msgpack` holds the exact bytes and
`<name>.json` the values they decode to (the JSON rendering: arrays as nested lists, bytes as
base64) plus the envelope; `invalid_*.msgpack` must be rejected with the error named in its
`.json`. Other languages test their decoders against these files.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from schema import codec
from schema.messages import (
    IDENTIFIER,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    Ack,
    AreaNode,
    AugmentedCloud,
    CodecParams,
    DepositBox,
    DepositNode,
    DepositSource,
    Envelope,
    ExplorerVersion,
    FrameAlignment,
    HandoverBundle,
    InspectionPolygon,
    InspectorAreas,
    MapChunk,
    MapCloud,
    MapTileEntry,
    MapTilePoints,
    MapTileRef,
    MapTiles,
    Message,
    MineNode,
    Odometry,
    SceneGraph,
    SignedBundle,
    StandoffPlan,
    StandoffTarget,
    Viewpoint,
)

ROOT = Path(__file__).resolve().parent
JSON_DIR = ROOT / "json"
VECTOR_DIR = ROOT / "vectors"
MISSION = "golden-mission"
STAMP = 1_765_000_000_123_456_789  # > 2**53 on purpose: decoders must keep int64 exact
# The golden vectors' Ed25519 key: public on purpose (the seed is right here), never a mission key.
GOLDEN_SIGNING_SEED = hashlib.sha256(b"persephone golden signing key").digest()


def golden_signing_key():
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    return Ed25519PrivateKey.from_private_bytes(GOLDEN_SIGNING_SEED)


def golden_signed_bundle(bundle: HandoverBundle) -> SignedBundle:
    """The golden bundle encoded as the Explorer sends it, signed with the golden key."""
    from schema import signing

    inner = codec.encode(
        bundle, mission_id=MISSION, sender=bundle.explorer_id, seq=bundle.bundle_version, stamp_ns=STAMP
    )
    return signing.sign(inner, golden_signing_key())


def json_schemas() -> dict[str, dict[str, Any]]:
    """File name -> JSON Schema (draft 2020-12) of the envelope and of each payload kind."""
    out: dict[str, dict[str, Any]] = {}
    env = Envelope.model_json_schema()
    env["properties"]["identifier"] = {"const": IDENTIFIER}
    env["properties"]["schema_version"] = {"type": "string", "pattern": r"^\d+\.\d+\.\d+$"}
    env["properties"]["kind"] = {"enum": sorted(MESSAGE_TYPES)}
    out["envelope.json"] = env
    for kind, model in sorted(MESSAGE_TYPES.items()):
        out[f"{kind}.json"] = schema = model.model_json_schema()
        # (1.4) The kind's bound, envelope included (schema/limits.py): a consumer refuses a
        # message over it before validating anything.
        bound = codec.kind_bound(model)
        schema["x-max-message-bytes"] = bound.max_bytes
        schema["x-max-message-values"] = bound.max_values
    for name, schema in out.items():
        schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
        schema["$id"] = f"urn:persephone:schema:{SCHEMA_VERSION.split('.')[0]}:{name.removesuffix('.json')}"
        schema["x-schema-version"] = SCHEMA_VERSION
    return out


def _polygon(deposit_id: int, x: float, area_id: int) -> InspectionPolygon:
    corners = np.array([[x, 2.0, 0.5], [x + 1.5, 2.0, 0.5], [x + 1.5, 2.0, 1.25], [x, 2.0, 1.25]])
    return InspectionPolygon(
        deposit_id=deposit_id,
        mineral="magnesite" if deposit_id % 2 else "iron",
        corners=corners,
        normal=[0.0, -1.0, 0.0],
        centroid=corners.mean(axis=0),
        area_m2=1.125,
        n_points=812,
        inlier_ratio=0.875,
        bbox_min=[x, 1.95, 0.5],
        bbox_max=[x + 1.5, 2.05, 1.25],
        area_id=area_id,
    )


def golden_messages() -> dict[str, Message]:
    """Name -> fixed example message. Values are exact in binary (halves, quarters) on purpose."""
    rng = np.random.default_rng(7)
    n = 5
    segmenter = "clipseg-onnx (CIDAS/clipseg-rd64-refined, int8)"
    cloud = AugmentedCloud(
        stamp_ns=STAMP,
        frame_id="lidar",
        prompts=["white mineral", "iron vein"],
        segmenter=segmenter,
        xyz=(rng.integers(-64, 64, (n, 3)) / 8.0).astype(np.float32),
        confidence=np.array([0.5, 0.625, 0.0625, 0.75, 0.0], np.float32),
        label=np.array([1, 1, 0, 2, 0], np.int32),
        instance=np.array([1, 1, 0, 2, 0], np.int32),
        rgb=np.array([0xF0F0F0, 0xEEEEEE, 0x404040, 0x8B3A1A, 0], np.uint32),
        in_image=np.array([True, True, True, True, False]),
    )
    odom = Odometry(stamp_ns=STAMP, position=[12.5, -3.25, 0.75], orientation_xyzw=[0.0, 0.0, 0.6, 0.8])
    p1, p2, p3 = _polygon(1, 0.0, 0), _polygon(2, 3.0, 0), _polygon(5, 40.0, 1)
    deposits = [
        DepositNode(
            deposit_id=p.deposit_id,
            mineral=p.mineral,
            area_id=p.area_id,
            box=DepositBox(bbox_min=p.bbox_min, bbox_max=p.bbox_max, n_points=p.n_points, n_observations=9),
            polygons=[p],
        )
        for p in (p1, p2, p3)
    ]
    graph = SceneGraph(
        segmenter=segmenter,
        mine=MineNode(mine_id="procedural-seed-0", bbox_min=[-2.0, -2.0, 0.0], bbox_max=[60.0, 30.0, 3.5]),
        areas=[
            AreaNode(
                area_id=0,
                deposit_ids=[1, 2],
                centroid=[2.25, 2.0, 0.875],
                extent=[4.5, 0.1, 0.75],
                density=0.5,
                priority_rank=0,
                assigned_inspector=0,
            ),
            AreaNode(
                area_id=1,
                deposit_ids=[5],
                centroid=[40.75, 2.0, 0.875],
                extent=[1.5, 0.1, 0.75],
                density=0.25,
                priority_rank=1,
                assigned_inspector=1,
            ),
        ],
        deposits=deposits,
    )
    chunk_data = bytes(range(32))
    chunk_hash = hashlib.sha256(chunk_data).hexdigest()
    tile = MapTileRef(
        tile_key="0_0_0",
        content_hash=chunk_hash,
        codec="pmc1",
        n_points=1234,
        n_bytes=len(chunk_data),
        max_error_m=0.01,
    )
    bundle = HandoverBundle(
        bundle_version=3,
        mission_id=MISSION,
        created_ns=STAMP,
        explorer_id="explorer-1",
        scene_graph=graph,
        polygons=[p1, p2, p3],
        tiles=[tile],
        codec=CodecParams(name="pmc1", version=1, max_error_m=0.01, tile_size_m=10.0),
        assignments=[
            InspectorAreas(inspector_id="inspector-1", area_ids=[0]),
            InspectorAreas(inspector_id="inspector-2", area_ids=[1]),
        ],
        # (1.5) registered to explorer-2's map: a quarter turn about z and an offset, exact in binary
        alignment=FrameAlignment(
            world_from_odom=np.array(
                [[0.0, -1.0, 0.0, 12.5], [1.0, 0.0, 0.0, -3.25], [0.0, 0.0, 1.0, 0.125], [0.0, 0.0, 0.0, 1.0]]
            ),
            status="registered",
            reference_explorer="explorer-2",
            fitness=0.875,
            rmse_m=0.03125,
        ),
    )
    target = StandoffTarget(
        deposit_id=1,
        part=0,
        area_id=0,
        order=0,
        position=p1.centroid + p1.normal,
        orientation_xyzw=[0.0, 0.0, 0.7071067811865476, 0.7071067811865476],
        heading=-p1.normal,
        standoff_m=1.0,
        viewpoints=[
            Viewpoint(position=[0.375, 1.0, 0.875], orientation_xyzw=[0.0, 0.0, 0.7071067811865476, 0.7071067811865476])
        ],
        # (1.5) a deposit both Explorers saw, planned once from explorer-1's polygon
        sources=[
            DepositSource(explorer_id="explorer-1", deposit_id=1),
            DepositSource(explorer_id="explorer-2", deposit_id=14),
        ],
    )
    return {
        "augmented_cloud": cloud,
        "odometry": odom,
        "map_cloud": MapCloud(
            stamp_ns=STAMP,
            voxel_m=0.05,
            frames=12,
            xyz=np.array([[0.025, 0.025, 0.025], [1.025, -2.025, 0.475]], np.float32),
        ),
        "map_tiles": MapTiles(
            stamp_ns=STAMP,
            voxel_m=0.05,
            tile_size_m=10.0,
            frames=12,
            map_epoch=STAMP - 60_000_000_000,
            snapshot=False,
            manifest=[
                MapTileEntry(tile_key="-1_0_0", revision=4, n_points=1),
                MapTileEntry(tile_key="0_0_0", revision=7, n_points=2),
                MapTileEntry(tile_key="0_-1_0", revision=2, n_points=1),
            ],
            tiles=[
                MapTilePoints(
                    tile_key="0_0_0",
                    revision=7,
                    xyz=np.array([[0.025, 0.025, 0.025], [9.975, 0.475, 2.525]], np.float32),
                )
            ],
        ),
        "inspection_polygon": p1,
        "scene_graph": graph,
        "map_tile_ref": tile,
        "handover_bundle": bundle,
        "signed_bundle": golden_signed_bundle(bundle),
        "map_chunk": MapChunk(content_hash=chunk_hash, data=chunk_data),
        "ack": Ack(
            inspector_id="inspector-1", mission_id=MISSION, bundle_version=3, tiles_held=[chunk_hash], complete=True
        ),
        "standoff_plan": StandoffPlan(
            mission_id=MISSION,
            inspector_id="inspector-1",
            bundle_version=3,
            segmenter=segmenter,
            targets=[target],
            bundles=[
                ExplorerVersion(explorer_id="explorer-1", bundle_version=3),
                ExplorerVersion(explorer_id="explorer-2", bundle_version=2),
            ],
        ),
    }


def _encode(message: Message, seq: int) -> bytes:
    return codec.encode(message, mission_id=MISSION, sender="golden", seq=seq, stamp_ns=STAMP)


def _rewrite(blob: bytes, payload_changes: dict[str, Any] | None = None, **header_changes: Any) -> bytes:
    tree = codec.unpack_tree(blob)
    tree.update(header_changes)
    tree["payload"].update(payload_changes or {})
    return codec.pack_tree(tree)


def golden_vectors() -> dict[str, bytes]:
    """File name -> bytes, for the valid vectors and the invalid ones with their expected error."""
    files: dict[str, bytes] = {}
    blobs: dict[str, bytes] = {}
    for seq, (name, message) in enumerate(sorted(golden_messages().items())):
        blobs[name] = blob = _encode(message, seq)
        decoded = codec.decode(blob)
        doc = {
            "valid": True,
            "envelope": decoded.envelope.model_dump(mode="json", exclude={"payload"}),
            "payload": message.model_dump(mode="json"),
        }
        files[f"{name}.msgpack"] = blob
        files[f"{name}.json"] = (json.dumps(doc, indent=1) + "\n").encode()
    # What a verifier needs besides the message: the public key and the exact bytes signed.
    from cryptography.hazmat.primitives import serialization

    from schema.signing import SIGNING_DOMAIN

    doc = json.loads(files["signed_bundle.json"])
    public = golden_signing_key().public_key()
    doc["verify"] = {
        "algorithm": "ed25519",
        "public_key_raw_hex": public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw).hex(),
        "public_key_pem": public.public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        ).decode(),
        "signed_bytes": "SIGNING_DOMAIN + payload.bundle",
        "signing_domain_hex": SIGNING_DOMAIN.hex(),
        "inner_kind": "handover_bundle",
    }
    files["signed_bundle.json"] = (json.dumps(doc, indent=1) + "\n").encode()
    odom = blobs["odometry"]
    # (1.4) An ack of one-byte entries, one more value than its kind's bound: refused before
    # any entry is validated (a 2.1 MB one with 2 M entries once cost 8.8 s and 2.3 GB).
    over = codec.kind_bound(Ack).max_values
    flooded_ack = _rewrite(blobs["ack"], {"tiles_held": [0] * over})
    lying_position = {"position": {"dtype": "<f8", "shape": [2**40], "data": bytes(24)}}
    invalid = {
        "invalid_identifier": (_rewrite(odom, identifier="ros2.bag"), "WrongIdentifierError"),
        "invalid_future_major": (_rewrite(odom, schema_version="2.0.0"), "UnsupportedVersionError"),
        "invalid_truncated": (odom[: len(odom) // 2], "MalformedMessageError"),
        "invalid_array_length": (_rewrite(odom, lying_position), "OversizedMessageError"),
        "invalid_oversized_ack": (flooded_ack, "OversizedMessageError"),
    }
    for name, (blob, error) in invalid.items():
        files[f"{name}.msgpack"] = blob
        files[f"{name}.json"] = (json.dumps({"valid": False, "error": error}, indent=1) + "\n").encode()
    # A newer minor version with extra fields (envelope and payload) must still decode, to the same values.
    files["newer_minor.msgpack"] = _rewrite(
        odom, {"covariance_hint": [1, 2, 3]}, schema_version="1.7.0", route_hint="relay-2"
    )
    doc = json.loads(files["odometry.json"])
    doc["envelope"]["schema_version"] = "1.7.0"
    files["newer_minor.json"] = (json.dumps(doc, indent=1) + "\n").encode()
    # (1.5) A bundle as a 1.4 sender writes it (no alignment): still decodes, alignment None.
    older = golden_messages()["handover_bundle"].model_copy(update={"alignment": None})
    tree = codec.unpack_tree(_rewrite(_encode(older, 99), schema_version="1.4.0"))
    del tree["payload"]["alignment"]  # a field 1.4 does not know is absent, not null
    files["older_minor.msgpack"] = codec.pack_tree(tree)
    decoded = codec.decode(files["older_minor.msgpack"])
    doc = {
        "valid": True,
        "envelope": decoded.envelope.model_dump(mode="json", exclude={"payload"}),
        "payload": older.model_dump(mode="json"),  # alignment None: the decoder's default for an absent field
        "absent_on_wire": ["alignment"],
    }
    files["older_minor.json"] = (json.dumps(doc, indent=1) + "\n").encode()
    return files


def expected_files() -> dict[Path, bytes]:
    files = {
        JSON_DIR / name: (json.dumps(s, indent=1, sort_keys=True) + "\n").encode() for name, s in json_schemas().items()
    }
    files.update({VECTOR_DIR / name: blob for name, blob in golden_vectors().items()})
    return files


def stale_files() -> list[Path]:
    """Committed files that differ from what the code generates (or are missing / extra)."""
    expected = expected_files()
    stale = [p for p, blob in expected.items() if not p.exists() or p.read_bytes() != blob]
    for folder, pattern in ((JSON_DIR, "*.json"), (VECTOR_DIR, "*.msgpack")):
        stale += [p for p in folder.glob(pattern) if p not in expected]
    return sorted(stale)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only report stale files")
    args = parser.parse_args(argv)
    if args.check:
        stale = stale_files()
        for p in stale:
            print(f"stale: {p.relative_to(ROOT.parent)}")
        return 1 if stale else 0
    for folder in (JSON_DIR, VECTOR_DIR):
        folder.mkdir(exist_ok=True)
        for old in list(folder.glob("*.json")) + list(folder.glob("*.msgpack")):
            old.unlink()
    for path, blob in expected_files().items():
        path.write_bytes(blob)
    print(f"wrote {len(expected_files())} files under {ROOT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
