"""`inspector` command line (the Inspector robot stub)."""

from __future__ import annotations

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
