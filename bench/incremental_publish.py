"""What a handover version costs with incremental publish (issue 12, part 3), side by side with a
whole-map encode, on a map of about 2 M voxels: the bar is that a version in which no tile
changed costs at most 5% of a full encode.

    python bench/incremental_publish.py [--copies 6] [--spacing 45]

The map: bench/handover.py's synthetic drift (50 m, rough walls, sampled every 1.5 cm) voxelised
at `nodes.map_voxel_m` and replicated `--copies` times `--spacing` m apart along the drift (as the
issue's table replicated the main job's map), in a `TiledVoxelMap`. Cases, CPU seconds of this
process (time.process_time, so other load on the machine counts less):

* full encode: `store_map_tiles` of the whole map into a fresh store (what every version cost
  before: tile + encode every tile), plus the `MapCloud` it was sent in.
* first version: the map node's snapshot `MapTiles` encoded and decoded, and the handover node's
  `make_version` encoding every tile into its table (the one full cost of a start).
* no change: the map node's delta with no tile changed (the manifest only), through the codec,
  and `make_version` (stale check, refs, digest; the bundle is not re-made as nothing changed).
* one tile changed: a voxel added to one tile, its delta, and the version that encodes it.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]
from handover import synthetic_tunnel  # noqa: E402

from bench import results  # noqa: E402
from explorer.config import load_config  # noqa: E402
from explorer.handover.bundle import store_map_tiles  # noqa: E402
from explorer.handover.chunk_store import ChunkStore  # noqa: E402
from explorer.nodes.handover_core import HandoverCore  # noqa: E402
from explorer.nodes.map_core import MapCore  # noqa: E402
from explorer.voxel_map import TiledVoxelMap  # noqa: E402
from schema import codec  # noqa: E402
from schema.messages import MapCloud, MapTiles, MineNode, SceneGraph  # noqa: E402


def cpu(fn, *args):
    t0 = time.process_time()
    out = fn(*args)
    return out, time.process_time() - t0


def build_map(copies: int, spacing_m: float, voxel_m: float, tile_size_m: float) -> TiledVoxelMap:
    drift = synthetic_tunnel(50.0, 0.015).astype(np.float64)
    drift = drift[:, [1, 0, 2]] + [0.0, 0.0, 1.0]  # along x, floor at z = 1 m
    world = TiledVoxelMap(voxel_m, tile_size_m)
    for c in range(copies):
        world.add(drift + [c * spacing_m, 0.0, 0.0])
    return world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=6, help="copies of the 50 m drift (6: about 2 M voxels)")
    parser.add_argument("--spacing", type=float, default=45.0, help="metres between copies along the drift")
    results.add_arguments(parser)
    args = parser.parse_args()
    run = results.start("incremental_publish")
    with tempfile.TemporaryDirectory() as tmp:
        config = load_config(None, [f'nodes.state_dir="{tmp}/state"'])
        world = build_map(args.copies, args.spacing, config.nodes.map_voxel_m, config.handover.tile_size_m)
        points = world.points()
        print(
            f"map: {len(points):,} voxels in {world.n_tiles} tiles ({args.copies} copies of a 50 m drift, {args.spacing:.0f} m apart)"
        )

        def full_encode():
            refs = store_map_tiles(points, config.handover, ChunkStore(Path(tempfile.mkdtemp(dir=tmp)) / "full"))
            blob = codec.encode(
                MapCloud(stamp_ns=1, voxel_m=world.voxel_m, frames=1, xyz=points),
                mission_id="b",
                sender="b",
                seq=1,
                stamp_ns=1,
            )
            return refs, len(blob)

        cpu(full_encode)  # warm-up: first-call costs (imports, caches) are not a version's
        (full_refs, cloud_bytes), t_full = cpu(full_encode)

        mapper = MapCore(config)
        mapper.mapping.world_map = world
        handover = HandoverCore(config)
        graph = codec.encode(
            SceneGraph(mine=MineNode(mine_id="b", bbox_min=[0, 0, 0], bbox_max=[1, 1, 1])),
            mission_id="b",
            sender="b",
            seq=1,
            stamp_ns=1,
        )
        published: dict = {}

        def version(seq: int, send):
            blob = codec.encode(mapper.tiles_message(send), mission_id="b", sender="b", seq=seq, stamp_ns=1)
            handover.take_tiles(codec.decode_as(blob, MapTiles), seq)  # decoded as the node's shell would
            handover.take_graph(codec.decode_as(graph, SceneGraph), seq)
            encoded = handover.tiles.tiles_encoded
            bundle, _ = handover.make_version()
            return len(blob), handover.tiles.tiles_encoded - encoded, bundle

        (first_bytes, first_encoded, first_bundle), t_first = cpu(version, 1, None)
        published.update(world.revisions)
        assert [t.content_hash for t in first_bundle.tiles] == [t.content_hash for t in full_refs], (
            "incremental tiles differ from a whole-map encode"
        )
        (none_bytes, none_encoded, _), t_none = cpu(version, 2, world.changed_since(published))
        tile = world.tiles()[len(world.tiles()) // 2]
        world.add(
            world.tile_points(tile)[:1].astype(np.float64) + world.voxel_m * 0.6
        )  # one new voxel beside one of the tile's
        changed = world.changed_since(published)
        (one_bytes, one_encoded, one_bundle), t_one = cpu(version, 3, changed)

    print(f"{'case':<44}{'CPU s':>9}{'vs full':>10}{'tiles encoded':>15}{'map message B':>16}")
    print(
        f"{'full encode (store_map_tiles + MapCloud)':<44}{t_full:>9.2f}{1.0:>10.3f}{len(full_refs):>15}{cloud_bytes:>16,}"
    )
    print(
        f"{'first version (snapshot MapTiles)':<44}{t_first:>9.2f}{t_first / t_full:>10.3f}{first_encoded:>15}{first_bytes:>16,}"
    )
    print(f"{'no tile changed':<44}{t_none:>9.3f}{t_none / t_full:>10.3f}{none_encoded:>15}{none_bytes:>16,}")
    print(
        f"{f'one tile changed ({len(changed)} in the delta)':<44}{t_one:>9.3f}{t_one / t_full:>10.3f}{one_encoded:>15}{one_bytes:>16,}"
    )
    print(f"no-change version / first version (every tile encoded through the table): {t_none / t_first:.4f}")
    print(
        f"bar: no-change version <= 5% of a full encode: {'met' if t_none <= 0.05 * min(t_full, t_first) else 'NOT met'} "
        f"({100 * t_none / t_full:.2f}% of store_map_tiles, {100 * t_none / t_first:.2f}% of the first version)"
    )
    figures = {
        "copies": args.copies,
        "voxels": len(points),
        "tiles": world.n_tiles,
        "cpu_s": {"full_encode": t_full, "first_version": t_first, "no_change": t_none, "one_tile": t_one},
        "tiles_encoded": {
            "full_encode": len(full_refs),
            "first_version": first_encoded,
            "no_change": none_encoded,
            "one_tile": one_encoded,
        },
        "map_message_bytes": {
            "full_encode": cloud_bytes,
            "first_version": first_bytes,
            "no_change": none_bytes,
            "one_tile": one_bytes,
        },
    }
    print(f"saved {run.save(figures, directory=args.results)}")


if __name__ == "__main__":
    main()
