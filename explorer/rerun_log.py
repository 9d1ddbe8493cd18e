"""A Rerun recording (.rrd) of one mission, written headless to a file (no viewer): open it
with `rerun FILE.rrd` (`pip install rerun-sdk`).

Entities (world frame, metres, z up):
  world/map                        Points3D, coloured by confidence (grey = rock / unlabelled)
  world/deposits/<id>_<part>       LineStrips3D: the polygon, closed, coloured by mineral
  world/deposits/<id>_<part>/normal  Arrows3D from the centroid along the normal (0.5 m)
  world/scene_graph/nodes          Points3D: mine, area and deposit nodes, labelled
  world/scene_graph/edges          LineStrips3D: mine -> area -> deposit
  scene_graph                      GraphNodes + GraphEdges (the same graph, for a graph view)
  world/camera                     Transform3D + Pinhole per keyframe (timeline `frame`)
  world/camera/image               the camera frame (JPEG)
  world/camera/confidence/<prompt> its confidence map as a heat map (JPEG)
  world/inspector                  Transform3D (+ axes) per stand-off pose (timeline `visit`)
  world/inspector_heading          Arrows3D along the viewing direction
  world/inspector_tour             LineStrips3D: the whole tour (static)
  world/inspector_viewpoints       Points3D: coverage viewpoints of the pose being visited
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

MINERAL_RGB = {"iron": (200, 40, 30), "magnesite": (40, 200, 220)}
ENTITY_SAFE = str.maketrans({" ": "_", "/": "_"})


def confidence_colours(conf: np.ndarray) -> np.ndarray:
    """(N,) confidence in [0, 1] -> (N, 3) uint8: grey at 0, inferno above."""
    from matplotlib import colormaps

    c = np.clip(np.asarray(conf, np.float32), 0.0, 1.0)
    rgb = (colormaps["inferno"](0.25 + 0.75 * c)[:, :3] * 255).astype(np.uint8)
    rgb[c <= 0] = (150, 150, 150)
    return rgb


def heat_overlay(image: np.ndarray, conf: np.ndarray, alpha: float = 0.6) -> np.ndarray:
    """(H, W, 3) uint8 image blended with the (H, W) confidence as an inferno heat map."""
    from matplotlib import colormaps

    heat = colormaps["inferno"](np.clip(conf, 0.0, 1.0))[..., :3] * 255
    w = alpha * np.clip(conf[..., None] * 2.0, 0.0, 1.0)  # rock stays visible, mineral glows
    return (image * (1 - w) + heat * w).astype(np.uint8)


def keyframe_strip(
    keyframes: list[dict[str, Any]], prompts: list[str], path: Path, tile_width: int = 320
) -> Path | None:
    """A PNG grid: one row per keyframe, the camera image then one heat map per prompt."""
    from PIL import Image, ImageDraw

    if not keyframes:
        return None
    rows = []
    for frame in keyframes:
        image = np.asarray(frame["image"])
        tiles = [image] + [heat_overlay(image, c) for c in np.asarray(frame["confidence"])]
        h = int(round(image.shape[0] * tile_width / image.shape[1]))
        row = Image.new("RGB", (tile_width * len(tiles), h))
        for i, tile in enumerate(tiles):
            row.paste(Image.fromarray(tile).resize((tile_width, h)), (i * tile_width, 0))
        draw = ImageDraw.Draw(row)
        for i, text in enumerate([f"frame {frame['index']}", *prompts]):
            draw.text((i * tile_width + 6, 4), text, fill=(255, 255, 255))
        rows.append(row)
    grid = Image.new("RGB", (max(r.width for r in rows), sum(r.height for r in rows)))
    y = 0
    for r in rows:
        grid.paste(r, (0, y))
        y += r.height
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    grid.save(path)
    return path


def write_rrd(
    path: Path,
    map_xyz: np.ndarray,
    map_conf: np.ndarray,
    bundle,
    plan,
    keyframes: list[dict[str, Any]],
    prompts: list[str],
    max_map_points: int = 150_000,
    application_id: str = "persephone_mission",
) -> Path:
    """Write the recording to `path` and return it.

    map_xyz (N, 3) float, map_conf (N,) in [0, 1]; bundle: HandoverBundle; plan: StandoffPlan;
    keyframes: dicts with index, image (H, W, 3) uint8, confidence (P, H, W), K (3, 3),
    T_world_camera (4, 4) (optical frame: x right, y down, z forward)."""
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id)
    rec.save(path)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    xyz = np.asarray(map_xyz, np.float32).reshape(-1, 3)
    conf = np.asarray(map_conf, np.float32).reshape(-1)
    if len(xyz) > max_map_points:  # keep the file small; mineral points are always kept
        keep = conf > 0
        rest = np.flatnonzero(~keep)
        pick = (
            np.random.default_rng(0).choice(rest, size=max(0, max_map_points - int(keep.sum())), replace=False)
            if len(rest)
            else rest
        )
        keep[pick] = True
        xyz, conf = xyz[keep], conf[keep]
    rec.log("world/map", rr.Points3D(xyz, colors=confidence_colours(conf), radii=0.02), static=True)

    for p in bundle.polygons:
        name = f"world/deposits/{p.deposit_id}_{p.part}"
        corners = np.asarray(p.corners, np.float32)
        colour = MINERAL_RGB.get(p.mineral, (180, 80, 200))
        rec.log(
            name,
            rr.LineStrips3D(
                [np.vstack([corners, corners[:1]])],
                colors=[colour],
                radii=0.015,
                labels=[f"{p.mineral} {p.deposit_id}.{p.part} ({p.area_m2:.2f} m2)"],
            ),
            static=True,
        )
        rec.log(
            f"{name}/normal",
            rr.Arrows3D(origins=[p.centroid], vectors=[0.5 * np.asarray(p.normal)], colors=[colour]),
            static=True,
        )

    graph = bundle.scene_graph
    mine_c = 0.5 * (np.asarray(graph.mine.bbox_min) + np.asarray(graph.mine.bbox_max))
    mine_c[2] = np.asarray(graph.mine.bbox_max)[2] + 2.0  # above the roof, so the edges fan out visibly
    area_c = {a.area_id: np.asarray(a.centroid) + np.array([0, 0, 1.0]) for a in graph.areas}
    dep_c = {d.deposit_id: (np.asarray(d.box.bbox_min) + np.asarray(d.box.bbox_max)) / 2 for d in graph.deposits}
    node_ids, node_pos, node_labels, edges, strips = ["mine"], [mine_c], [f"mine {graph.mine.mine_id}"], [], []
    for a in graph.areas:
        node_ids.append(f"area_{a.area_id}")
        node_pos.append(area_c[a.area_id])
        node_labels.append(f"area {a.area_id} (priority {a.priority_rank + 1})")
        edges.append(("mine", f"area_{a.area_id}"))
        strips.append([mine_c, area_c[a.area_id]])
    for d in graph.deposits:
        node_ids.append(f"deposit_{d.deposit_id}")
        node_pos.append(dep_c[d.deposit_id])
        node_labels.append(f"{d.mineral} {d.deposit_id}")
        if d.area_id in area_c:
            edges.append((f"area_{d.area_id}", f"deposit_{d.deposit_id}"))
            strips.append([area_c[d.area_id], dep_c[d.deposit_id]])
    rec.log(
        "world/scene_graph/nodes",
        rr.Points3D(np.array(node_pos, np.float32), labels=node_labels, radii=0.08),
        static=True,
    )
    if strips:
        rec.log(
            "world/scene_graph/edges",
            rr.LineStrips3D(np.array(strips, np.float32), radii=0.01, colors=[(60, 180, 75)]),
            static=True,
        )
    rec.log("scene_graph", rr.GraphNodes(node_ids, labels=node_labels), static=True)
    if edges:
        rec.log("scene_graph", rr.GraphEdges(edges, graph_type="directed"), static=True)

    for frame in keyframes:
        rec.set_time("frame", sequence=int(frame["index"]))
        T = np.asarray(frame["T_world_camera"])
        image = np.asarray(frame["image"])
        h, w = image.shape[:2]
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        rec.log(
            "world/camera",
            rr.Pinhole(image_from_camera=np.asarray(frame["K"]), width=w, height=h, image_plane_distance=1.0),
        )
        rec.log("world/camera/image", rr.Image(image).compress(jpeg_quality=70))
        for prompt, c in zip(prompts, np.asarray(frame["confidence"]), strict=False):
            rec.log(
                f"world/camera/confidence/{prompt.translate(ENTITY_SAFE)}",
                rr.Image(heat_overlay(image, c)).compress(jpeg_quality=70),
            )

    rec.reset_time()  # the poses live on their own timeline, not on the camera's
    targets = sorted(plan.targets, key=lambda t: t.order)
    if targets:
        rec.log(
            "world/inspector_tour",
            rr.LineStrips3D([np.array([t.position for t in targets], np.float32)], colors=[(30, 90, 220)], radii=0.02),
            static=True,
        )
    for t in targets:
        rec.set_time("visit", sequence=int(t.order))
        rec.log(
            "world/inspector",
            rr.Transform3D(translation=t.position, quaternion=rr.Quaternion(xyzw=t.orientation_xyzw)),
            rr.TransformAxes3D(0.3),
        )
        rec.log(
            "world/inspector_heading",
            rr.Arrows3D(
                origins=[t.position],
                vectors=[t.standoff_m * np.asarray(t.heading)],
                colors=[(30, 90, 220)],
                labels=[f"#{t.order} deposit {t.deposit_id}.{t.part}"],
            ),
        )
        if t.viewpoints:
            rec.log(
                "world/inspector_viewpoints",
                rr.Points3D(
                    np.array([v.position for v in t.viewpoints], np.float32), radii=0.04, colors=[(30, 90, 220)]
                ),
            )
    rec.flush()
    rec.disconnect()
    return path


def rrd_entities(path: Path) -> dict[str, set[str]]:
    """Entity path -> the component columns logged to it, read back from the file."""
    from rerun.chunk import RrdReader

    out: dict[str, set[str]] = {}
    for chunk in RrdReader(str(path)).stream():
        names = set(chunk.to_record_batch().schema.names)
        out.setdefault(str(chunk.entity_path), set()).update(names)
    return out
