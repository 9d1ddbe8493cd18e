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
