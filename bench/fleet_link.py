"""A fleet on the link (issue 23, part 8): bytes each Inspector fetches per Explorer and how long,
over a sweep of fleet sizes (Explorers x Inspectors), with the Explorers replaying recorded
handovers instead of perceiving.

    python bench/fleet_link.py --runs RUNS [--sizes 1x1,2x1,2x2,3x2,4x2] [--timeout 300] [--variant NAME]
    python bench/fleet_link.py plot docs/results/fleet_link.json docs/img/fleet_sweep.png

RUNS holds `explorer run` outputs (bench/fleet.py's fidelity runs: RUNS/alpha, RUNS/bravo). Explorer
k of a fleet is `explorer-<k>`: a real handover node (`explorer node handover`, its own router on
loopback) fed by a replay process that puts the recorded run's map (one MapTiles snapshot of its
map.pcd) and scene graph on the Explorer's `map` and `scene_graph` keys, as the map node would;
explorer-0, 2, ... replay alpha, explorer-1, 3, ... bravo, each with its recorded alignment as
its `align.world_from_odom` (surveyed). Each Inspector is `inspector listen --fleet` connected to
every Explorer's router. A size's run ends when every Inspector holds a complete bundle of every
Explorer (its fleet.json names them all) or at --timeout. With --truth (the recording's fleet.json),
two-Explorer sizes score every Inspector's planned targets together against the deposits either
Explorer saw: each planned exactly once is precision 1 and recall 1. Per Explorer and Inspector: bytes held
(the bundle plus its chunks on disk), seconds from start to complete; per size: wall time, targets
planned over all Inspectors, and CPU seconds of all processes (2 cores shared with the machine's
other work: the wall times are what this machine gave, not what the code needs).

The result is saved through bench/results.py (docs/results/fleet_link[-VARIANT].json).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a script: bench.results, explorer

from bench import results  # noqa: E402

MISSION = "m-fleet-bench"


def replay(run_dir: Path, endpoint: str, mission: str, robot: str, stopfile: Path) -> None:
    """Put a recorded run's map and scene graph for the Explorer's handover node, then wait."""
    from explorer import channels
    from explorer.channels import Keys
    from explorer.config import HandoverConfig
    from explorer.handover.tiles import key_to_str, split_tiles
    from explorer.pcd import read_pcd
    from explorer.transport import connect_retry, open_session
    from schema import codec
    from schema.messages import HandoverBundle, MapTileEntry, MapTilePoints, MapTiles

    bundle = codec.decode_as((run_dir / "handover.msgpack").read_bytes(), HandoverBundle)
    f = read_pcd(run_dir / "map.pcd")
    xyz = np.column_stack([f["x"], f["y"], f["z"]]).astype(np.float32)
    tile_m = HandoverConfig().tile_size_m
    tiles = [MapTilePoints(tile_key=key_to_str(k), revision=1, xyz=xyz[i]) for k, i in split_tiles(xyz, tile_m).items()]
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
    keys = Keys(mission)
    with open_session(mode="client", connect=[endpoint], extra_json5=connect_retry()) as session:
        pubs = {n: channels.publisher(session, channels.channel(n), keys, robot=robot) for n in ("map", "scene_graph")}
        stamp = time.time_ns()
        pubs["map"].put(codec.encode(snapshot, mission_id=mission, sender=robot, seq=1, stamp_ns=stamp))
        graph = bundle.scene_graph
        pubs["scene_graph"].put(codec.encode(graph, mission_id=mission, sender=robot, seq=1, stamp_ns=stamp))
        print("fed", flush=True)
        while not stopfile.exists():
            time.sleep(0.2)
        for pub in pubs.values():
            pub.undeclare()


def _read(path: Path):
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _held_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def planned_against_truth(outs: dict[str, Path], truth_path: Path) -> dict:
    """Every Inspector's planned targets, as the polygons they were planned from (in the mission
    frame, from the bundle each Inspector holds), scored against the fleet's truth (fleet.json:
    every deposit some Explorer saw): a deposit planned twice is a false positive."""
    from explorer.evaluate import Deposit, evaluate
    from inspector_stub.fleet_plan import polygon_in_world
    from schema.messages import HandoverBundle, StandoffPlan

    record = json.loads(truth_path.read_text())
    truth = [Deposit.from_dict({**d, "corners": d["rectangle"]}) for d in record["deposits"] if d["seen_by"]]
    planned = []
    for inspector, out in outs.items():
        plan = StandoffPlan.model_validate_json((out / "plan.json").read_text())
        for t in plan.targets:
            explorer = t.sources[0].explorer_id
            bundle = HandoverBundle.model_validate_json((out / "explorers" / explorer / "bundle.json").read_text())
            T = np.eye(4) if bundle.alignment is None else np.asarray(bundle.alignment.world_from_odom)
            p = next(q for q in bundle.polygons if (q.deposit_id, q.part) == (t.deposit_id, t.part))
            w = polygon_in_world(p, T)
            planned.append(
                Deposit(
                    f"{inspector}.{explorer}.{p.deposit_id}.{p.part}", w.mineral, w.centroid, w.normal, w.corners, 0
                )
            )
    overall = evaluate(planned, truth)["overall"]
    return {k: overall[k] for k in ("n_pred", "n_truth", "true_positives", "precision", "recall")}


def one_size(
    runs: Path, n_explorers: int, n_inspectors: int, work: Path, timeout_s: float, truth: Path | None = None
) -> dict:
    from explorer.mainjob.mission import free_port
    from explorer.mission import EXPLORER_ZENOH, INSPECTOR_ZENOH
    from explorer.mission import Mission as MissionSpec
    from explorer.supervisor import Supervisor
    from schema import codec
    from schema.messages import HandoverBundle, StandoffPlan

    work.mkdir(parents=True, exist_ok=True)
    stopfile = work / "stop"
    sources = ["alpha", "bravo"]
    explorers = [f"explorer-{k}" for k in range(n_explorers)]
    inspectors = [f"inspector-{k + 1}" for k in range(n_inspectors)]
    replays, missions = [], {}
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.monotonic()
    with Supervisor(stop_timeout_s=30.0) as supervisor:
        for k, explorer in enumerate(explorers):
            run_dir = runs / sources[k % 2]
            alignment = codec.decode_as((run_dir / "handover.msgpack").read_bytes(), HandoverBundle).alignment
            T = np.eye(4) if alignment is None else np.asarray(alignment.world_from_odom)
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            missions[explorer] = spec = MissionSpec(
                MISSION,
                endpoint,
                work / explorer,
                overrides=(f"robot_id={explorer}", f"align.world_from_odom={json.dumps(T.tolist())}"),
                explorer_zenoh=EXPLORER_ZENOH,
                logs=work,
                cwd=REPO,
            )
            spec.node("handover", name=f"handover-{explorer}").start(supervisor)
            log = (work / f"replay-{explorer}.log").open("w")
            replays.append(
                subprocess.Popen(
                    [sys.executable, __file__, "replay", str(run_dir), endpoint, MISSION, explorer, str(stopfile)],
                    cwd=REPO,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    env={**os.environ, "PYTHONPATH": str(REPO)},
                )
            )
        first = missions[explorers[0]]
        outs = {i: work / i for i in inspectors}
        for i in inspectors:
            connect = [a for e in explorers[1:] for a in ("--connect", missions[e].endpoint)]
            first.inspector(outs[i], i, "--fleet", *connect, zenoh_config=INSPECTOR_ZENOH, name=i).start(supervisor)
        complete_s: dict[str, dict[str, float]] = {i: {} for i in inspectors}
        deadline = started + timeout_s
        while time.monotonic() < deadline:
            for i in inspectors:
                fleet = _read(outs[i] / "fleet.json") or {}
                for e in explorers:
                    if e in fleet and e not in complete_s[i]:
                        complete_s[i][e] = time.monotonic() - started
            if all(len(v) == n_explorers for v in complete_s.values()):
                break
            time.sleep(0.5)
        wall = time.monotonic() - started
        time.sleep(2.0)  # the last plan written after the last bundle
        per = {}
        targets = merged = 0
        for i in inspectors:
            plan_path = outs[i] / "plan.json"
            if plan_path.exists():
                plan = StandoffPlan.model_validate_json(plan_path.read_text())
                targets += len(plan.targets)
                merged += sum(len({s.explorer_id for s in t.sources}) > 1 for t in plan.targets)
            per[i] = {
                e: {
                    "complete_s": complete_s[i].get(e),
                    "held_bytes": _held_bytes(outs[i] / "explorers" / e) if (outs[i] / "explorers" / e).exists() else 0,
                }
                for e in explorers
            }
        scored = planned_against_truth(outs, truth) if truth is not None and n_explorers == 2 else None
        stopfile.touch()
        supervisor.stop_all()
    for proc in replays:
        proc.wait(timeout=60)
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {
        "explorers": n_explorers,
        "inspectors": n_inspectors,
        "all_complete": all(len(v) == n_explorers for v in complete_s.values()),
        "wall_s": wall,
        "cpu_s": (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime),
        "targets_planned": targets,
        "targets_naming_several_explorers": merged,
        "planned_against_truth": scored,
        "per_inspector": per,
        "load_after": os.getloadavg(),
    }


def plot(rows: list[dict], path: Path) -> None:
    """Time until every Inspector held every Explorer's handover, and bytes each Inspector held
    per Explorer, against the fleet size (Explorers x Inspectors)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{r['explorers']}x{r['inspectors']}" for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    ax1.bar(labels, [r["wall_s"] for r in rows], color="#4878a8")
    ax1.set_xlabel("Explorers x Inspectors")
    ax1.set_ylabel("s until every Inspector holds every Explorer")
    held = [np.mean([v["held_bytes"] for per in r["per_inspector"].values() for v in per.values()]) / 1e3 for r in rows]
    ax2.bar(labels, held, color="#a86848")
    ax2.set_xlabel("Explorers x Inspectors")
    ax2.set_ylabel("kB held per Explorer per Inspector")
    fig.suptitle("A fleet on loopback, Explorers replaying recorded handovers (2 shared cores)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "plot":
        plot(results.load_path(Path(sys.argv[2])).figures["sizes"], Path(sys.argv[3]))
        return
    if len(sys.argv) > 1 and sys.argv[1] == "replay":
        replay(Path(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5], Path(sys.argv[6]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, required=True, help="folder with explorer run outputs alpha/ and bravo/")
    ap.add_argument("--sizes", default="1x1,2x1,2x2,3x2,4x2", help="Explorers x Inspectors, comma separated")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per size")
    ap.add_argument(
        "--truth", type=Path, default=None, help="the recording's fleet.json: score two-Explorer plans against it"
    )
    ap.add_argument("--work", type=Path, default=Path("/tmp/persephone-bench-fleet-link"))
    ap.add_argument("--variant", default=None)
    results.add_arguments(ap)
    args = ap.parse_args()
    run = results.start("fleet_link", variant=args.variant)
    rows = []
    for size in args.sizes.split(","):
        e, i = (int(v) for v in size.split("x"))
        row = one_size(args.runs, e, i, args.work / size, args.timeout, args.truth)
        rows.append(row)
        print(json.dumps(row), flush=True)
    path = run.save({"sizes": rows}, directory=args.results)
    print(f"saved {path}")


if __name__ == "__main__":
    main()
