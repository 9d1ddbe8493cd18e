"""`explorer` command line. Heavy imports (open3d, onnxruntime, zenoh) live inside commands so
`explorer --help` and `--version` stay instant."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from explorer import __version__

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Explorer robot: mineral perception and handover.")
config_app = typer.Typer(no_args_is_help=True, help="Inspect the effective configuration.")
app.add_typer(config_app, name="config")

ConfigOption = Annotated[Path | None, typer.Option("--config", "-c", help="YAML mission config", exists=True, dir_okay=False)]
SetOption = Annotated[list[str] | None, typer.Option("--set", help="override one field: section.field=value (repeatable)")]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"explorer {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="print the version and exit")] = False,
) -> None:
    """Explorer robot: mineral perception and handover."""


@config_app.command("show")
def config_show(config: ConfigOption = None, set_: SetOption = None) -> None:
    """Print the effective config (defaults < YAML file < --set overrides) as YAML."""
    import yaml

    from explorer.config import load_config

    cfg = load_config(config, set_)
    typer.echo(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False), nl=False)


@app.command("sim")
def sim(
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder: bag/, ground_truth.json, preview.png")],
    world: Annotated[str, typer.Option("--world", help="procedural | gm-kum | path to an STL/OBJ/PLY mine mesh")] = "procedural",
    seed: Annotated[int, typer.Option("--seed", help="random seed")] = 0,
    duration: Annotated[float | None, typer.Option("--duration", help="recorded seconds (default: SimConfig.duration_s)")] = None,
    sim_config: Annotated[Path | None, typer.Option("--sim-config", help="YAML file of SimConfig fields", exists=True, dir_okay=False)] = None,
    set_: SetOption = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="no progress bar")] = False,
) -> None:
    """Simulate a mine drive and record it as a rosbag2 (MCAP) with ground truth."""
    import yaml

    from explorer.config import parse_override
    from explorer.sim.config import SimConfig
    from explorer.sim.run import simulate

    tree = yaml.safe_load(sim_config.read_text()) if sim_config else {}
    tree = tree or {}
    for text in set_ or []:
        key, value = parse_override(text)
        tree[key.removeprefix("sim.")] = value
    tree.update({"world": world, "seed": seed})
    if duration is not None:
        tree["duration_s"] = duration
    if (out / "bag").exists():
        raise typer.BadParameter(f"{out / 'bag'} already exists; choose a new --out", param_hint="--out")
    cfg = SimConfig.model_validate(tree)
    result = simulate(cfg, out, progress=not quiet)
    typer.echo(
        f"wrote {out}/bag ({result.n_camera} images, {result.n_lidar} scans, {result.n_odom} odometry), "
        f"{result.n_deposits} deposits in {out}/ground_truth.json, preview {out}/preview.png"
    )
    typer.echo("seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in result.seconds.items()))


@app.command("bag-info")
def bag_info(path: Annotated[Path, typer.Argument(help="bag folder, or a simulation output folder holding bag/", exists=True)]) -> None:
    """List a bag's topics with message types, counts and rates."""
    from explorer.datasets.rosbag import bag_summary

    bag = path / "bag" if (path / "bag").is_dir() else path
    rows = bag_summary(bag)
    width = max((len(r["topic"]) for r in rows), default=5)
    typer.echo(f"{'topic':<{width}}  {'type':<32} {'count':>7} {'rate_hz':>8}")
    for r in rows:
        typer.echo(f"{r['topic']:<{width}}  {r['type']:<32} {r['count']:>7} {r['rate_hz']:>8.2f}")
