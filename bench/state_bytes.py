"""Map-node state per map voxel and per deposit, and what each incremental checkpoint writes, on a
real pipeline run (Perception + Mapping over a recording, checkpoint every N scans):

    python bench/state_bytes.py [--input runs/cache/procedural-seed0-40s] [--every 20]

Prints, per save: scans, voxels, tiles, boxes, tiles/shards rewritten and bytes written; at the
end the checkpoint folder's bytes per voxel (tile files) and per deposit box (box shards), the
bounded core, and the in-memory bytes of the world map's keys and the boxes' arrays.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script: bench.results

from bench import results  # noqa: E402
from explorer import map_checkpoint  # noqa: E402
from explorer.config import load_config  # noqa: E402
from explorer.datasets.rosbag import open_recording  # noqa: E402
from explorer.inputs import make_segmenter, resolve_input  # noqa: E402
from explorer.pipeline import Mapping, Perception  # noqa: E402


def box_memory_bytes(box) -> int:
    return sum(
        a.nbytes
        for a in (
            box.points,
            box.weights,
            box.confidence,
            box.sensor_positions,
            box.sensor_sum,
            box.aabb_min,
            box.aabb_max,
        )
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--input",
        type=Path,
        default=Path("runs/cache/procedural-seed0-40s"),
        help="simulator output (make run creates it)",
    )
    parser.add_argument(
        "--every", type=int, default=20, help="checkpoint interval, scans (track.checkpoint_every_frames)"
    )
    parser.add_argument("--set", action="append", default=[], help="config override key=value (repeatable)")
    results.add_arguments(parser)
    args = parser.parse_args()
    run = results.start("state_bytes")
    config = load_config(None, ["model.ransac_backend=numpy", *args.set])
    bag, truth = resolve_input(args.input)
    perception = Perception(config, make_segmenter(config, truth))
    mapping = Mapping(config, config.nodes.map_voxel_m)
    print(f"{'scans':>6} {'voxels':>9} {'tiles':>6} {'boxes':>6} {'tiles w':>8} {'shards w':>9} {'bytes written':>14}")
    with tempfile.TemporaryDirectory() as tmp, open_recording(bag, config) as dataset:
        folder = Path(tmp) / "checkpoint"
        written = []
        for index, frame in enumerate(dataset.frames()):
            mapping.integrate(perception.perceive(frame, index))
            if mapping.frames_done % args.every == 0:
                w = map_checkpoint.save(folder, mapping, "bench", {})
                written.append(w.bytes_written)
                print(
                    f"{mapping.frames_done:>6} {len(mapping.world_map):>9} {mapping.world_map.n_tiles:>6} {len(mapping.deposit_map):>6} "
                    f"{w.tiles_written:>8} {w.box_shards_written:>9} {w.bytes_written:>14,}"
                )
        w = map_checkpoint.save(folder, mapping, "bench", {})
        files = {p.name: p.stat().st_size for p in folder.iterdir()}
    voxels, boxes = len(mapping.world_map), list(mapping.deposit_map.iter_boxes())
    tile_bytes = sum(v for k, v in files.items() if k.startswith("tile-"))
    shard_bytes = sum(v for k, v in files.items() if k.startswith("boxes-"))
    core_bytes = sum(v for k, v in files.items() if k.startswith("core-"))
    box_points = sum(b.n_points for b in boxes)
    print(
        f"\nscans {mapping.frames_done}, voxels {voxels:,} in {mapping.world_map.n_tiles} tiles, deposit boxes {len(boxes)} ({box_points:,} points)"
    )
    print(
        f"checkpoint folder {sum(files.values()):,} B: tiles {tile_bytes / max(voxels, 1):.2f} B/voxel, "
        f"box shards {shard_bytes / max(len(boxes), 1):,.0f} B/box ({shard_bytes / max(box_points, 1):.1f} B/box point), "
        f"core {core_bytes:,} B, manifest {files['manifest.json']:,} B"
    )
    print(
        f"in memory: world map keys {mapping.world_map.state_bytes() / max(voxels, 1):.1f} B/voxel, "
        f"boxes {sum(map(box_memory_bytes, boxes)) / max(len(boxes), 1):,.0f} B/box (arrays only)"
    )
    if written:
        print(
            f"bytes written per save: first {written[0]:,}, last {written[-1]:,}, median {sorted(written)[len(written) // 2]:,}"
        )
    figures = {
        "input": str(args.input),
        "every": args.every,
        "scans": mapping.frames_done,
        "voxels": voxels,
        "tiles": mapping.world_map.n_tiles,
        "boxes": len(boxes),
        "box_points": box_points,
        "checkpoint_bytes": {
            "total": sum(files.values()),
            "tiles": tile_bytes,
            "box_shards": shard_bytes,
            "core": core_bytes,
        },
        "memory_bytes": {
            "world_map_keys": mapping.world_map.state_bytes(),
            "box_arrays": sum(map(box_memory_bytes, boxes)),
        },
        "bytes_written_per_save": written,
    }
    print(f"saved {run.save(figures, directory=args.results)}")


if __name__ == "__main__":
    main()
