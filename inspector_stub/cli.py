"""`inspector` command line (the Inspector robot stub)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from inspector_stub import __version__

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Inspector robot stub: receive a handover, plan stand-off poses.")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"inspector {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="print the version and exit")] = False,
) -> None:
    """Inspector robot stub."""


@app.command("listen")
def listen(
    connect: Annotated[str, typer.Option("--connect", help="Zenoh endpoint of the Explorer's router, e.g. tcp/10.0.0.1:7447")],
    mission: Annotated[str, typer.Option("--mission", help="mission id")],
    out: Annotated[Path, typer.Option("--out", help="output folder: plan.json, plan.msgpack, map.pcd, chunks/")],
    inspector_id: Annotated[str, typer.Option("--id", help="this Inspector's id")] = "inspector-1",
    index: Annotated[int | None, typer.Option("--index", help="plan only the areas assigned to this inspector index")] = None,
    exit_after: Annotated[int | None, typer.Option("--exit-after-version", help="stop once this bundle version is planned")] = None,
    eta: Annotated[float | None, typer.Option("--eta", help="stand-off distance, metres")] = None,
) -> None:
    """Receive the handover (resuming from OUT/chunks), verify it and plan stand-off poses."""
    import logging

    from explorer.config import InspectorConfig
    from explorer.nodes.common import stop_on_signals
    from inspector_stub.node import listen as run_listen

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = InspectorConfig() if eta is None else InspectorConfig(eta_m=eta)
    result = run_listen(connect, mission, out, inspector_id, cfg, stop_on_signals(), exit_after, index)
    typer.echo(f"planned versions {result['planned_versions']}, fetched {result['fetched']} chunks -> {out}")
