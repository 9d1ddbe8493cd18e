"""Store-and-forward over breadcrumb relays (docs/relay.md): measured on this machine's network
namespaces, then a discrete-event model (bench/relay_sim.py) beyond it.

    sudo python bench/relay.py [--skip-measure] [--seeds 30] [--out bench_out/relay]

Measured (root; deploy/netns/chain.py; Explorer - relay-1 - relay-2 - Inspector, the default
simulated mission's map, 10 % loss and 4 Mbit/s per hop):
* `disjoint`: one hop up at a time, 12 s windows, no end-to-end path ever: bytes over each hop
  as a ratio to the payload, time from the Explorer's publication to the Inspector's completion
  against the sum of the windows until then, the ack's return;
* `path`: every hop up throughout (Zenoh routes end to end): the baseline time;
* `outage`: every hop up, the middle hop down 10 s from t=1 s: what a hop's outage costs;
* `random`: a seeded random schedule (hops up and down independently, mean 10 s each).
Simulated: the mission's real chunk sizes over a chain of 1-8 relays and a random mesh of 12
robots and relays, each link down 0-80 % of the time (mean cycle 60 s); store-and-forward
against Zenoh's routers alone (a chunk moves only while the whole path is up). The model's
goodput is the measured `disjoint` run's (payload / bytes over a hop).

Writes OUT/relay.json and docs/img/relay.png.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "deploy" / "netns"), str(ROOT / "bench"), str(ROOT)]

import chain as chainctl  # noqa: E402
import relay_sim  # noqa: E402
from relay_roles import build_mission_state, run_chain  # noqa: E402

from bench import results  # noqa: E402

RELAYS = list(range(1, 9))
OUTAGES = [0.0, 0.2, 0.4, 0.6, 0.8]


def measure(workdir: Path, only: list[str] | None = None) -> dict:
    scenarios = {
        "disjoint": chainctl.disjoint_windows(3, 12.0, gap_s=1.0, back=True),
        "path": None,
        "outage": [chainctl.Window(0, 0, 400), chainctl.Window(1, 0, 1.0), chainctl.Window(1, 11.0, 400)]
        + [chainctl.Window(2, 0, 400)],
        "random": chainctl.random_schedule(3, 400.0, seed=1, mean_up_s=10.0, mean_down_s=10.0),
    }
    results = {}
    for name, windows in scenarios.items():
        if only and name not in only:
            continue
        run = run_chain(workdir / name, windows, relays=2, loss_pct=10, rate="4mbit", timeout_s=400.0)
        report = run["report"]
        report["inspector_rc"] = run["inspector_rc"]
        report["acked"] = run["explorer"].get("acks")
        report["relay_chunks_fetched"] = {n: s["chunks_fetched"] for n, s in run["relays"].items()}
        if windows is not None:
            report["windows"] = report["windows"][:12]
            # Windows (up time) that passed before the Inspector completed, summed over every hop.
            report["window_s_before_completion"] = round(
                sum(max(0.0, min(w.end_s, report["completed_s"]) - w.start_s) for w in windows), 1
            )
        results[name] = report
        print(name, json.dumps(report), flush=True)
    if "outage" in results and "path" in results:
        results["outage_cost_s"] = round(results["outage"]["completed_s"] - results["path"]["completed_s"], 2)
    return results


def simulate(chunk_sizes: list[int], efficiency: float, seeds: int) -> dict:
    def runs(links, n_nodes, sink, outage, store_and_forward=True):
        out = [
            relay_sim.simulate(
                chunk_sizes, links, 0, sink, n_nodes, outage, seed, efficiency=efficiency,
                store_and_forward=store_and_forward,
            )
            for seed in range(seeds)
        ]  # fmt: skip
        times = [r.delivered_s for r in out if r.delivered_s is not None]
        ratios = [max(r.hop_ratio().values()) for r in out if r.delivered_s is not None and r.hop_ratio()]
        return {
            "delivered": len(times) / len(out),
            "median_s": round(statistics.median(times), 1) if times else None,
            "p90_s": round(sorted(times)[int(0.9 * (len(times) - 1))], 1) if times else None,
            "max_hop_ratio": round(statistics.mean(ratios), 3) if ratios else None,
        }

    chain = {}
    for relays in RELAYS:
        for outage in OUTAGES:
            links = relay_sim.chain_links(relays)
            chain[f"{relays}/{outage}"] = {
                "store_and_forward": runs(links, relays + 2, relays + 1, outage),
                "routers_only": runs(links, relays + 2, relays + 1, outage, store_and_forward=False),
            }
            print("chain", relays, outage, chain[f"{relays}/{outage}"], flush=True)
    mesh = {}
    for outage in OUTAGES:
        per_seed = []
        for seed in range(seeds):
            links = relay_sim.random_mesh(12, seed)
            r = relay_sim.simulate(chunk_sizes, links, 0, 11, 12, outage, seed, efficiency=efficiency)
            per_seed.append(r)
        times = [r.delivered_s for r in per_seed if r.delivered_s is not None]
        mesh[str(outage)] = {
            "delivered": len(times) / seeds,
            "median_s": round(statistics.median(times), 1) if times else None,
            "bytes_per_payload": round(
                statistics.mean(sum(r.link_bytes.values()) / r.payload_bytes for r in per_seed), 2
            ),
        }
        print("mesh", outage, mesh[str(outage)], flush=True)
    return {"chain": chain, "mesh": mesh, "seeds": seeds, "efficiency": round(efficiency, 3)}


def plot(sim: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for outage in OUTAGES:
        sf = [sim["chain"][f"{r}/{outage}"]["store_and_forward"]["median_s"] for r in RELAYS]
        ro = [sim["chain"][f"{r}/{outage}"]["routers_only"]["median_s"] for r in RELAYS]
        (line,) = axes[0].plot(RELAYS, sf, marker="o", label=f"{outage:.0%} down")
        axes[0].plot(RELAYS, [v if v is not None else float("nan") for v in ro], ls="--", color=line.get_color())
        ratio = [sim["chain"][f"{r}/{outage}"]["store_and_forward"]["max_hop_ratio"] for r in RELAYS]
        axes[1].plot(RELAYS, ratio, marker="o", label=f"{outage:.0%} down")
    axes[0].set_yscale("log")
    axes[0].set(xlabel="relays in the chain", ylabel="delivery time, median (s)",
                title="chain: relays (solid) vs routers only (dashed)")  # fmt: skip
    axes[0].legend(fontsize=8)
    axes[1].set(xlabel="relays in the chain", ylabel="bytes sent / payload, worst hop",
                title="chain: bytes per hop (store-and-forward)")  # fmt: skip
    axes[1].axhline(1.3, color="grey", lw=0.8, ls=":")
    mesh = sim["mesh"]
    axes[2].plot([float(o) for o in mesh], [m["median_s"] for m in mesh.values()], marker="o")
    axes[2].set(xlabel="share of time each link is down", ylabel="delivery time, median (s)",
                title="random mesh, 12 robots and relays")  # fmt: skip
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench_out/relay"))
    parser.add_argument("--skip-measure", action="store_true", help="only the simulation (no root needed)")
    parser.add_argument("--efficiency", type=float, default=None, help="goodput share (default: measured)")
    parser.add_argument("--seeds", type=int, default=30)
    parser.add_argument("--scenarios", nargs="*", help="measure only these (disjoint path outage random)")
    parser.add_argument("--measured", type=Path, help="take the measured part from this relay.json (no root)")
    results.add_arguments(parser)
    args = parser.parse_args()
    # A saved result holds what this run measured: --measured (an earlier run's part) or
    # --skip-measure make a simulation-only result.
    run = results.start("relay", variant="sim-only" if (args.skip_measure or args.measured) else None)
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        bundle = build_mission_state(Path(tmp) / "state")
        sizes = [t.n_bytes for t in bundle.tiles]  # the Inspector's order is by area; sizes are what matter
        measured = json.loads(args.measured.read_text())["measured"] if args.measured else None
        if not args.skip_measure and measured is None:
            ok, why = chainctl.available()
            if not ok:
                raise SystemExit(f"measuring needs network namespaces: {why} (or --skip-measure)")
            measured = measure(Path(tmp), args.scenarios)
    efficiency = args.efficiency
    if efficiency is None:
        ratios = list(measured["disjoint"]["hop_ratio"].values()) if measured and "disjoint" in measured else [1.14]
        efficiency = 1.0 / statistics.mean(ratios)
    sim = simulate(sizes, efficiency, args.seeds)
    result = {"chunk_sizes": sizes, "measured": measured, "simulated": sim}
    (args.out / "relay.json").write_text(json.dumps(result, indent=1))
    plot(sim, ROOT / "docs" / "img" / "relay.png")
    print(f"wrote {args.out / 'relay.json'} and docs/img/relay.png")
    saved = {**result, "measured": None if args.measured else measured, "efficiency": efficiency}
    if args.measured:
        saved["measured_from"] = str(args.measured)
    print(f"saved {run.save(saved, directory=args.results)}")


if __name__ == "__main__":
    main()
