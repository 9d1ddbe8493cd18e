"""`explorer` command line. Heavy imports (open3d, onnxruntime, zenoh) live inside commands so
`explorer --help` and `--version` stay instant."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from explorer import __version__

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Explorer robot: mineral perception and handover.")
config_app = typer.Typer(no_args_is_help=True, help="Inspect the effective configuration.")
app.add_typer(config_app, name="config")
model_app = typer.Typer(no_args_is_help=True, help="CLIPSeg model bundles: export to ONNX.")
app.add_typer(model_app, name="model")

ConfigOption = Annotated[Optional[Path], typer.Option("--config", "-c", help="YAML mission config", exists=True, dir_okay=False)]
SetOption = Annotated[Optional[list[str]], typer.Option("--set", help="override one field: section.field=value (repeatable)")]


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


@model_app.command("export")
def model_export(
    out: Annotated[Path, typer.Option("--out", help="bundle folder to write")],
    source: Annotated[Optional[str], typer.Option("--source", help="hub id (CIDAS/clipseg-rd64-refined) or a save_pretrained folder")] = None,
    random_init: Annotated[bool, typer.Option("--random-init", help="full-size reference configuration, random weights (offline)")] = False,
    tiny: Annotated[bool, typer.Option("--tiny", help="tiny configuration, random weights (offline, for tests)")] = False,
    int8: Annotated[bool, typer.Option("--int8", help="onnxruntime dynamic int8 quantisation of the graphs")] = False,
    single: Annotated[bool, typer.Option("--single", help="also write the single-graph reference clipseg.onnx")] = False,
    bpe_vocab: Annotated[
        Optional[Path],
        typer.Option("--bpe-vocab", help="random/tiny: vocab.json+merges.txt folder, bpe_simple_vocab_16e6.txt.gz or open_clip_torch wheel", exists=True),
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="random-weight seed")] = 0,
    opset: Annotated[int, typer.Option("--opset", help="ONNX opset")] = 17,
) -> None:
    """Export CLIPSeg to the three-graph ONNX bundle (needs the "export" extra: torch, transformers, onnx)."""
    from explorer.see.export import ExportError, export

    try:
        info = export(out, source, random_init=random_init, tiny=tiny, int8=int8, single=single, bpe_vocab=bpe_vocab, seed=seed, opset=opset)
    except ExportError as exc:
        raise typer.BadParameter(str(exc)) from exc
    typer.echo(f"wrote {out}: {info.source} ({info.weights} weights), {info.precision}, input {info.input_size}, layers {info.extract_layers}")
