"""The Inspector's ROS 2 map bytes over a multi-version handover (issue 26): the former whole-map
`map_cloud` per plan against the tiled output (a cloud per changed tile, the index, the overview).

    PYTHONPATH=. python bench/ros2_map.py [--copies 6] [--versions 19] [--revisits 3] [--zenoh]

The mission: bench/handover.py's synthetic drift (50 m, rough walls, sampled every 1.5 cm)
replicated `--copies` times 45 m apart along x (as bench/incremental_publish.py builds its map),
driven in `--versions` handover versions: version v maps every point with x below the frontier
v / (versions - revisits) of the way along, voxelised at `nodes.map_voxel_m` in a
`TiledVoxelMap` (the map node's map); the last `--revisits` versions drive back over the first
drift and add 2 % more points there (a revisit re-observes tiles already sent). Each version's
changed tiles (the map's tile revisions) are encoded with the handover codec into a chunk store,
decoded as the Inspector does, and handed to `TiledMapOutput` (what `inspector listen` publishes)
and to `plan_messages(whole_map=True)`'s map cloud (what it published before). Every figure is
a count of CDR bytes, not a time (the CPU seconds of the tiled output per version, serialising
and, with --zenoh, putting included, are printed as well).

"Distinct tile versions received" is every (tile, content hash) pair the Inspector completed,
counted as 12 bytes a decoded point (float32 x, y, z, what a cloud of it carries; the chunks that
crossed the link are the codec's, about 20x smaller, printed too). With `--zenoh` the tiled
output also goes through `Ros2Publisher` (its own Zenoh session, listening on loopback): a live
subscriber in another session counts what it received per version, and a late advanced
subscriber with history that joins after the last version counts what it gets.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]
from handover import synthetic_tunnel  # noqa: E402

from bench import results  # noqa: E402
from explorer.config import Ros2OutputConfig, load_config  # noqa: E402
from explorer.handover.chunk_store import ChunkStore  # noqa: E402
from explorer.handover.tiles import decode_tile, encode_tiles, key_from_str, key_to_str  # noqa: E402
from explorer.voxel_map import TiledVoxelMap  # noqa: E402
from inspector_stub.ros2_out import POINT_CLOUD2, TileCloud, TiledMapOutput, point_cloud, typestore  # noqa: E402

INSPECTOR = "inspector-1"


def whole_map_cdr_bytes(points: np.ndarray) -> int:
    """CDR bytes of the former /<ns>/map_cloud of `points` (N, 3)."""
    return len(bytes(typestore().serialize_cdr(point_cloud(points, "map", 0), POINT_CLOUD2)))


def drive(copies: int, spacing_m: float, versions: int, revisits: int, voxel_m: float, tile_size_m: float):
    """Yield, per version, (version, world map after it, tiles changed since the previous version)."""
    drift = synthetic_tunnel(50.0, 0.015).astype(np.float64)
    drift = drift[:, [1, 0, 2]] + [0.0, 0.0, 1.0]  # along x, floor at z = 1 m
    surface = np.vstack([drift + [c * spacing_m, 0.0, 0.0] for c in range(copies)])
    order = np.argsort(surface[:, 0], kind="stable")
    surface = surface[order]
    length = float(surface[-1, 0]) + 1e-6
    world = TiledVoxelMap(voxel_m, tile_size_m)
    rng = np.random.default_rng(7)
    seen: dict = {}
    done = 0
    forward = versions - revisits
    for v in range(1, versions + 1):
        if v <= forward:
            frontier = np.searchsorted(surface[:, 0], length * v / forward)
            world.add(surface[done:frontier])
            done = frontier
        else:  # back over the first drift: more of the same wall, a little off the first pass
            first = drift[rng.random(len(drift)) < 0.02] + rng.normal(0.0, 0.02, size=(1, 3))
            world.add(first)
        changed = world.changed_since(seen)
        seen = dict(world.revisions)
        yield v, world, changed


def synthetic_versions(args, config, store: ChunkStore):
    """Per version of `drive`: (version, {tile name: (content hash, decoded (N, 3) float32 points,
    chunk bytes)} of the tiles that changed), encoded with the handover codec into `store`."""
    for v, world, changed in drive(
        args.copies, args.spacing, args.versions, args.revisits, config.nodes.map_voxel_m, config.handover.tile_size_m
    ):
        out = {}
        for tile in changed:
            points = world.tile_points(tile).astype(np.float32)
            [(key, blob)] = encode_tiles(points, config.handover.tile_size_m, config.handover.map_max_error_m).items()
            out[key_to_str(key)] = (store.put(blob), decode_tile(key, blob, config.handover.tile_size_m)[0], len(blob))
        yield v, out


def recording_versions(recording: Path, overrides: list[str], work: Path):
    """Per handover version of a recorded mission, as the Explorer's cores make them (perception,
    `MapCore` every scan, `MapCore.publish` + `HandoverCore.make_version` every
    `nodes.publish_every_frames`, bench/scale.py's offline run): (version, {tile name: (content hash,
    decoded points, chunk bytes)} of the bundle's tiles whose chunk the previous version did not
    name), decoded from the handover's own chunk store as the Inspector decodes what it fetched."""
    from bench.scale import offline_cores, perceived_scans

    config, bag, perception, mapper, handover = offline_cores(recording, overrides, work)
    named: dict[str, str] = {}  # tile -> content hash of the last version
    for index, cloud, odom in perceived_scans(bag, config, perception):
        mapper.integrate(index, cloud, odom)
        if mapper.mapping.frames_done % config.nodes.publish_every_frames:
            continue
        for out in mapper.publish():
            if out.channel == "map":
                handover.take_tiles(out.message, out.seq)
            elif out.channel == "scene_graph":
                handover.take_graph(out.message, out.seq)
        bundle, _ = handover.make_version()
        if bundle is None:
            continue
        changed = {}
        for t in bundle.tiles:
            if named.get(t.tile_key) != t.content_hash:
                blob = handover.store.get(t.content_hash)
                points = decode_tile(key_from_str(t.tile_key), blob, bundle.codec.tile_size_m)[0]
                changed[t.tile_key] = (t.content_hash, points, len(blob))
        named = {t.tile_key: t.content_hash for t in bundle.tiles}
        print(f"  scan {index}: version {bundle.bundle_version}", flush=True)
        yield bundle.bundle_version, changed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=6, help="copies of the 50 m drift (6: about 2 M voxels)")
    parser.add_argument("--spacing", type=float, default=45.0, help="metres between copies along the drift")
    parser.add_argument(
        "--versions", type=int, default=19, help="handover versions (the 30-minute mission had 19 plans)"
    )
    parser.add_argument(
        "--revisits", type=int, default=3, help="of those, the last ones drive back over the first drift"
    )
    parser.add_argument(
        "--recording",
        type=Path,
        help="take the versions from this simulator recording through the Explorer's cores instead of the synthetic drive",
    )
    parser.add_argument("--set", action="append", default=[], help="config overrides for --recording (key=value)")
    parser.add_argument("--zenoh", action="store_true", help="also publish through Ros2Publisher and count subscribers")
    parser.add_argument("--json", type=Path, help="write the figures here")
    results.add_arguments(parser)
    args = parser.parse_args()
    variant = [args.recording.name.lower()] if args.recording is not None else []
    variant += ["zenoh"] if args.zenoh else []
    run = results.start("ros2_map", variant="-".join(variant) or None)
    config = load_config(None, [])
    ros2 = Ros2OutputConfig()
    output = TiledMapOutput(ros2)
    rows = []
    distinct: dict[tuple[str, str], int] = {}  # (tile, hash) -> decoded points
    chunk_bytes = 0
    tiles_now: dict[str, TileCloud] = {}
    publisher = subscriber_session = None
    live_bytes: list[int] = []
    lock = threading.Lock()
    if args.zenoh:
        from explorer.transport import connect_retry, open_session
        from inspector_stub.ros2_io import Ros2Publisher

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        publisher = Ros2Publisher(Ros2OutputConfig(listen=[endpoint], connect=[]))
        client = connect_retry()
        subscriber_session = open_session(mode="client", connect=[endpoint], extra_json5=client)

        def on_sample(sample) -> None:
            with lock:
                live_bytes.append(len(sample.payload.to_bytes()))

        live_sub = subscriber_session.declare_subscriber("inspector_1/**", on_sample)
        time.sleep(1.0)
    with tempfile.TemporaryDirectory() as tmp:
        if args.recording is not None:
            versions = recording_versions(args.recording, args.set, Path(tmp))
        else:
            versions = synthetic_versions(args, config, ChunkStore(Path(tmp) / "chunks"))
        for v, changed in versions:
            for name, (content_hash, decoded, n_bytes) in changed.items():
                if (name, content_hash) not in distinct:
                    distinct[(name, content_hash)] = len(decoded)
                    chunk_bytes += n_bytes
                tiles_now[name] = TileCloud(name, content_hash, decoded)
            tiles = [tiles_now[k] for k in sorted(tiles_now)]
            whole_points = np.concatenate([t.points for t in tiles])
            before = whole_map_cdr_bytes(whole_points)
            cpu0 = time.process_time()
            if publisher is not None:
                after = publisher.publish_map(INSPECTOR, tiles, 1_765_000_000_000_000_000 + v, v)
            else:
                messages = output.messages(INSPECTOR, tiles, 1_765_000_000_000_000_000 + v, v)
                output.commit()
                after = sum(len(m.cdr()) for m in messages)
            cpu_s = time.process_time() - cpu0
            rows.append(
                {
                    "version": v,
                    "map_points": len(whole_points),
                    "tiles": len(tiles),
                    "tiles_changed": len(changed),
                    "whole_map_bytes": before,
                    "tiled_bytes": after,
                    "tiled_cpu_s": cpu_s,
                }
            )
            print(
                f"v{v:2d}: {len(whole_points):>9,} points in {len(tiles):3d} tiles, {len(changed):3d} changed: "
                f"whole map {before:>12,} B, tiled {after:>11,} B ({cpu_s * 1e3:.0f} ms CPU)",
                flush=True,
            )
        late = None
        if publisher is not None:
            deadline = time.monotonic() + 60
            total = sum(r["tiled_bytes"] for r in rows)
            while time.monotonic() < deadline and sum(live_bytes) < total:
                time.sleep(0.2)
            live_sub.undeclare()
            late = late_joiner(subscriber_session, len(tiles_now))
            subscriber_session.close()
            publisher.close()
    received_bytes = 12 * sum(distinct.values())
    before_total = sum(r["whole_map_bytes"] for r in rows)
    after_total = sum(r["tiled_bytes"] for r in rows)
    current = sum(whole_map_cdr_bytes(t.points) for t in tiles_now.values())
    result = {
        "versions": len(rows),
        "final_points": rows[-1]["map_points"],
        "final_tiles": rows[-1]["tiles"],
        "whole_map_bytes": before_total,
        "tiled_bytes": after_total,
        "distinct_tile_versions": len(distinct),
        "distinct_tile_versions_bytes": received_bytes,
        "distinct_tile_versions_chunk_bytes": chunk_bytes,
        "tiled_over_distinct": after_total / received_bytes,
        "whole_over_tiled": before_total / after_total,
        "current_map_tile_cloud_bytes": current,
        "tiled_cpu_s_max": max(r["tiled_cpu_s"] for r in rows),
        "rows": rows,
    }
    if publisher is not None:
        result["zenoh_live_received_bytes"] = sum(live_bytes)
        result["zenoh_late_joiner"] = late
    print(json.dumps({k: v for k, v in result.items() if k != "rows"}, indent=1))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    if args.recording is not None:
        source = {"recording": args.recording.name, "overrides": args.set}
    else:
        source = {"copies": args.copies, "versions": args.versions, "revisits": args.revisits}
    print(f"saved {run.save({'source': source, **result}, directory=args.results)}")


def late_joiner(session, n_tiles: int, timeout_s: float = 30.0) -> dict:
    """What an advanced subscriber with history on every tile topic receives when it joins now."""
    import zenoh.ext as ze

    got: dict[str, int] = {}
    lock = threading.Lock()
    every = threading.Event()

    def on_sample(sample) -> None:
        with lock:
            got[str(sample.key_expr)] = got.get(str(sample.key_expr), 0) + len(sample.payload.to_bytes())
            if len(got) >= n_tiles:
                every.set()

    sub = ze.declare_advanced_subscriber(
        session, "inspector_1/map_tiles/*", on_sample, history=ze.HistoryConfig(detect_late_publishers=True)
    )
    every.wait(timeout_s)
    time.sleep(1.0)
    sub.undeclare()
    return {"tiles": len(got), "bytes": sum(got.values())}


if __name__ == "__main__":
    main()
