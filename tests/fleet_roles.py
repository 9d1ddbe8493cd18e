"""Processes for tests/test_fleet_handover.py and test_fleet_merge_live.py, each its own OS
process and Zenoh session, and `running_fleet`, which starts the two tests' fleet.

feeder ENDPOINT MISSION ROBOT Y STOPFILE   stands in for an Explorer's map node: puts one
                                           `MapTiles` snapshot and one `SceneGraph` (four areas
                                           of one deposit each along x, at y = Y) on
                                           `<ROBOT>/map` and `<ROBOT>/scene_graph` for the real
                                           handover node, then stays until STOPFILE exists
forger ENDPOINT CERTS                      holds explorer-2's certificate: puts a bundle, declares
                                           a chunk queryable and a presence token in explorer-1's
                                           name, then its sentinel bundle on its own key; prints
                                           "done" and stays until stdin closes
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from explorer import channels
from explorer.channels import Keys
from explorer.config import HandoverConfig
from explorer.handover.tiles import key_to_str, split_tiles
from explorer.mission import EXPLORER_ZENOH, INSPECTOR_ZENOH
from explorer.mission import Mission as MissionSpec
from explorer.transport import TlsFiles, connect_retry, open_session
from schema import codec
from schema.generate import golden_messages
from schema.messages import (
    AreaNode,
    DepositBox,
    DepositNode,
    InspectionPolygon,
    MapTileEntry,
    MapTilePoints,
    MapTiles,
    MineNode,
    SceneGraph,
)

AREAS = 4
SPACING_M = 12.0


def polygon(deposit_id: int, x: float, y: float, area_id: int) -> InspectionPolygon:
    """A 1.5 m x 0.75 m vein on the wall y = y + 2, facing -y."""
    corners = np.array([[x, y + 2.0, 0.5], [x + 1.5, y + 2.0, 0.5], [x + 1.5, y + 2.0, 1.25], [x, y + 2.0, 1.25]])
    return InspectionPolygon(
        deposit_id=deposit_id,
        mineral="iron" if deposit_id % 2 else "magnesite",
        corners=corners,
        normal=[0.0, -1.0, 0.0],
        centroid=corners.mean(axis=0),
        area_m2=1.125,
        n_points=400,
        inlier_ratio=0.9,
        bbox_min=[x, y + 1.95, 0.5],
        bbox_max=[x + 1.5, y + 2.05, 1.25],
        area_id=area_id,
    )


def scene(y: float) -> tuple[SceneGraph, MapTiles]:
    """Four areas along the drift at y, one deposit each (ids 10, 20, 30, 40; area = deposit id),
    and a map snapshot of a few wall points per area, in the handover's 10 m tiles."""
    tile_m = HandoverConfig().tile_size_m
    areas, deposits, points = [], [], []
    for k in range(AREAS):
        did, x = 10 * (k + 1), k * SPACING_M
        p = polygon(did, x, y, did)
        deposits.append(
            DepositNode(
                deposit_id=did,
                mineral=p.mineral,
                area_id=did,
                box=DepositBox(bbox_min=p.bbox_min, bbox_max=p.bbox_max, n_points=400, n_observations=5),
                polygons=[p],
            )
        )
        areas.append(
            AreaNode(
                area_id=did,
                deposit_ids=[did],
                centroid=p.centroid,
                extent=[1.5, 0.1, 0.75],
                density=0.5,
                priority_rank=k,
                assigned_inspector=0,
            )
        )
        points.append(np.array([[x + 0.25 * i, y + 2.0, 0.75] for i in range(6)], np.float32))
    xyz = np.concatenate(points)
    tiles = [MapTilePoints(tile_key=key_to_str(k), revision=1, xyz=xyz[i]) for k, i in split_tiles(xyz, tile_m).items()]
    graph = SceneGraph(
        segmenter="oracle",
        mine=MineNode(mine_id="fleet-test", bbox_min=[-2.0, y - 2.0, 0.0], bbox_max=[60.0, y + 4.0, 3.5]),
        areas=areas,
        deposits=deposits,
    )
    snapshot = MapTiles(
        stamp_ns=time.time_ns(),
        voxel_m=0.05,
        tile_size_m=tile_m,
        frames=1,
        map_epoch=1,
        snapshot=True,
        manifest=[MapTileEntry(tile_key=t.tile_key, revision=1, n_points=len(t.xyz)) for t in tiles],
        tiles=tiles,
    )
    return graph, snapshot


def feeder(endpoint: str, mission: str, robot: str, y: float, stopfile: Path) -> None:
    keys = Keys(mission)
    graph, snapshot = scene(y)
    with open_session(mode="client", connect=[endpoint], extra_json5=connect_retry()) as session:
        pubs = {
            name: channels.publisher(session, channels.channel(name), keys, robot=robot)
            for name in ("map", "scene_graph")
        }
        stamp = time.time_ns()
        pubs["map"].put(codec.encode(snapshot, mission_id=mission, sender=robot, seq=1, stamp_ns=stamp))
        pubs["scene_graph"].put(codec.encode(graph, mission_id=mission, sender=robot, seq=1, stamp_ns=stamp))
        print("fed", flush=True)
        while not stopfile.exists():
            time.sleep(0.2)
        for pub in pubs.values():
            pub.undeclare()


@dataclass
class Fleet:
    """A running fleet: `procs` by name (handover-<explorer>, feeder-<explorer>, each Inspector id),
    `missions` per Explorer (its router's endpoint and state), `outs` per Inspector (OUT folders)."""

    procs: dict[str, subprocess.Popen]
    missions: dict[str, MissionSpec]
    outs: dict[str, Path]
    supervisor: object

    def start_inspector(self, inspector_id: str) -> None:
        """`inspector listen --fleet` as `inspector_id` on its OUT folder, dialling every Explorer's router."""
        first, *others = self.missions.values()
        dials = [a for m in others for a in ("--connect", m.endpoint)]
        listen = first.inspector(
            self.outs[inspector_id], inspector_id, "--fleet", *dials, zenoh_config=INSPECTOR_ZENOH, name=inspector_id
        )
        self.procs[inspector_id] = listen.start(self.supervisor)


@contextmanager
def running_fleet(
    tmp_path: Path,
    supervisor,
    mission: str,
    drifts: dict[str, float],
    inspectors: list[str] | tuple[str, ...],
    overrides: tuple[str, ...] = (),
) -> Iterator[Fleet]:
    """Per Explorer (name -> the y of its drift, metres) a real `explorer node handover` on its own
    router on a free loopback port, fed by this module's `feeder`; then one `inspector listen
    --fleet` per Inspector. Stops them all on leaving (the feeders by their stop file)."""
    from ports import free_port

    root = Path(__file__).parents[1]
    stopfile = tmp_path / "stop"
    fleet = Fleet({}, {}, {i: tmp_path / i for i in inspectors}, supervisor)
    try:
        for explorer, y in drifts.items():
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            fleet.missions[explorer] = spec = MissionSpec(
                mission,
                endpoint,
                tmp_path / explorer,
                overrides=(f"robot_id={explorer}", *overrides),
                explorer_zenoh=EXPLORER_ZENOH,
                logs=tmp_path,
                cwd=root,
            )
            fleet.procs[f"handover-{explorer}"] = spec.node("handover", name=f"handover-{explorer}").start(supervisor)
            log = (tmp_path / f"feeder-{explorer}.log").open("w")
            fleet.procs[f"feeder-{explorer}"] = subprocess.Popen(
                [sys.executable, str(Path(__file__)), "feeder", endpoint, mission, explorer, str(y), str(stopfile)],
                cwd=root,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        for i in inspectors:
            fleet.start_inspector(i)
        yield fleet
    finally:
        stopfile.touch()
        supervisor.stop_all()
        for name, proc in fleet.procs.items():
            if name.startswith("feeder"):
                proc.wait(timeout=30)


def forger(endpoint: str, certs: Path) -> None:
    """explorer-2's genuine certificate, used to speak as explorer-1, then as itself."""
    keys = Keys("fleet-acl")
    tls = TlsFiles(certs / "ca.crt", certs / "explorer-2.crt", certs / "explorer-2.key")
    bundle = golden_messages()["handover_bundle"].model_copy(update={"mission_id": "fleet-acl"})
    blob = codec.encode(bundle, mission_id="fleet-acl", sender="explorer-1", seq=1, stamp_ns=time.time_ns())
    with open_session(mode="client", connect=[endpoint], tls=tls, extra_json5=connect_retry()) as session:
        time.sleep(1.0)  # the router's interest reaches this session
        chunks = session.declare_queryable(keys.chunk("explorer-1"), lambda q: q.reply(q.key_expr, b"forged chunk"))
        token = session.liveliness().declare_token(keys.alive("explorer-1", "handover"))
        for key in (keys.bundle("explorer-1"), keys.cloud("explorer-1"), keys.scene_graph("explorer-1")):
            session.put(key, blob)
        own = session.liveliness().declare_token(keys.alive("explorer-2", "handover"))
        session.put(keys.bundle("explorer-2"), b"sentinel")  # its own name: admitted
        print("done", flush=True)
        sys.stdin.read()
        for declaration in (own, token, chunks):
            declaration.undeclare()


if __name__ == "__main__":
    role = sys.argv[1]
    if role == "feeder":
        feeder(sys.argv[2], sys.argv[3], sys.argv[4], float(sys.argv[5]), Path(sys.argv[6]))
    elif role == "forger":
        forger(sys.argv[2], Path(sys.argv[3]))
    else:
        raise SystemExit(f"unknown role {role!r}")
