"""Handover sizes on a real pipeline run, side by side: the bundle (graph + polygons) against the
raw semantic cloud it replaces, the tiled map against raw float32, and what a second bundle
version costs after more exploration (only the tiles that changed cross the link).

    python bench/bundle.py [--input runs/cache/procedural-seed0-40s] [--split 0.5]

The recording is played through Perception + Mapping; version 1 is cut after `--split` of the
frames, version 2 at the end.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script: bench.results

from bench import results  # noqa: E402
from explorer.config import load_config  # noqa: E402
from explorer.datasets.rosbag import open_recording  # noqa: E402
from explorer.handover.bundle import make_bundle, store_map_tiles  # noqa: E402
from explorer.handover.chunk_store import ChunkStore  # noqa: E402
from explorer.inputs import make_segmenter, resolve_input  # noqa: E402
from explorer.pipeline import Mapping, Perception, to_schema  # noqa: E402
from schema import codec  # noqa: E402


def version(mapping: Mapping, number: int, config, store: ChunkStore):
    polygons = mapping.polygons()
    graph, inspection = to_schema(mapping.scene_graph(polygons, "bench"), mapping)
    tiles = store_map_tiles(mapping.world_map.points(), config.handover, store)
    bundle = make_bundle(
        number, config.mission_id, config.robot_id, time.time_ns(), graph, inspection, tiles, config.handover
    )
    blob = codec.encode(
        bundle.model_copy(update={"tiles": []}), mission_id="bench", sender="bench", seq=number, stamp_ns=0
    )
    return bundle, len(blob)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--input",
        type=Path,
        default=Path("runs/cache/procedural-seed0-40s"),
        help="simulator output (make run creates it)",
    )
    parser.add_argument("--split", type=float, default=0.5, help="fraction of frames before version 1")
    results.add_arguments(parser)
    args = parser.parse_args()
    run = results.start("bundle")
    config = load_config(None, [])
    bag, truth = resolve_input(args.input)
    perception, mapping = Perception(config, make_segmenter(config, truth)), Mapping(config, config.nodes.map_voxel_m)
    with open_recording(bag, config) as dataset:
        frames = list(dataset.frames())
    cut = int(len(frames) * args.split)
    with tempfile.TemporaryDirectory() as tmp:
        store = ChunkStore(Path(tmp) / "chunks")
        for index, frame in enumerate(frames[:cut]):
            mapping.integrate(perception.perceive(frame, index))
        v1, v1_graph = version(mapping, 1, config, store)
        raw_semantic_v1 = mapping.raw_semantic_bytes
        for index, frame in enumerate(frames[cut:], start=cut):
            mapping.integrate(perception.perceive(frame, index))
        v2, v2_graph = version(mapping, 2, config, store)
    raw_map = 12 * len(mapping.world_map.points())
    v1_hashes = {t.content_hash for t in v1.tiles}
    changed = [t for t in v2.tiles if t.content_hash not in v1_hashes]
    tiles_v2 = sum(t.n_bytes for t in v2.tiles)
    print(
        f"{args.input}: {len(frames)} frames, v1 after {cut}; {len(v2.polygons)} polygons, {len(v2.tiles)} tiles in v2"
    )
    print(f"{'quantity':<46}{'bytes':>14}{'ratio':>12}")
    print(f"{'raw semantic cloud (Locate output, v1 / v2)':<46}{raw_semantic_v1:>14,}{mapping.raw_semantic_bytes:>14,}")
    print(f"{'  its mineral points (v2)':<46}{mapping.raw_mineral_bytes:>14,}")
    print(
        f"{'bundle graph + polygons v1':<46}{v1_graph:>14,}{raw_semantic_v1 / v1_graph:>11.0f}x smaller than raw semantic"
    )
    print(
        f"{'bundle graph + polygons v2':<46}{v2_graph:>14,}{mapping.raw_semantic_bytes / v2_graph:>11.0f}x smaller than raw semantic"
    )
    print(f"{'':<46}{'':>14}{mapping.raw_mineral_bytes / v2_graph:>11.0f}x smaller than mineral points")
    print(
        f"{'map tiles v2 (codec, 1 cm)':<46}{tiles_v2:>14,}{raw_map / tiles_v2:>11.1f}x smaller than float32 ({raw_map:,} B)"
    )
    print(
        f"{'v2 tiles not in v1 (what v2 sends)':<46}{sum(t.n_bytes for t in changed):>14,}"
        f"{sum(t.n_bytes for t in changed) / tiles_v2:>11.2f} of v2's tiles ({len(changed)}/{len(v2.tiles)})"
    )
    figures = {
        "input": str(args.input),
        "frames": len(frames),
        "v1_after_frames": cut,
        "polygons_v2": len(v2.polygons),
        "tiles_v2": len(v2.tiles),
        "raw_semantic_bytes": {"v1": raw_semantic_v1, "v2": mapping.raw_semantic_bytes},
        "raw_mineral_bytes_v2": mapping.raw_mineral_bytes,
        "bundle_graph_polygons_bytes": {"v1": v1_graph, "v2": v2_graph},
        "map_tiles_bytes_v2": tiles_v2,
        "map_float32_bytes": raw_map,
        "v2_changed_tiles": len(changed),
        "v2_changed_tile_bytes": sum(t.n_bytes for t in changed),
    }
    print(f"saved {run.save(figures, directory=args.results)}")


if __name__ == "__main__":
    main()
