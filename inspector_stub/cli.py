"""`inspector` command line (the Inspector robot stub)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from explorer.cli_errors import one_line, run_cli
from inspector_stub import __version__

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="Inspector robot stub: receive a handover, plan stand-off poses."
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"inspector {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="print the version and exit")
    ] = False,
) -> None:
    """Inspector robot stub."""


@app.command("listen")
def listen(
    connect: Annotated[
        list[str],
        typer.Option(
            "--connect",
            help="Zenoh endpoint of the Explorer's router, e.g. tcp/10.0.0.1:7447 (with --fleet repeatable: each "
            "Explorer's router, or the mission network's)",
        ),
    ],
    mission: Annotated[str, typer.Option("--mission", help="mission id")],
    out: Annotated[Path, typer.Option("--out", help="output folder: plan.json, plan.msgpack, map.pcd, chunks/")],
    inspector_id: Annotated[str, typer.Option("--id", help="this Inspector's id")] = "inspector-1",
    index: Annotated[
        int | None, typer.Option("--index", help="plan only the areas assigned to this inspector index")
    ] = None,
    exit_after: Annotated[
        int | None, typer.Option("--exit-after-version", help="stop once this bundle version is planned")
    ] = None,
    eta: Annotated[
        float | None, typer.Option("--eta", help="stand-off distance, metres (= --set inspector.eta_m=ETA)")
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(
            "--config",
            "-c",
            help="YAML mission config; the Inspector reads its inspector section",
            exists=True,
            dir_okay=False,
        ),
    ] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="override one field: inspector.field=value (repeatable)")
    ] = None,
    tls_ca: Annotated[
        Path | None,
        typer.Option(
            "--tls-ca",
            help="mission CA certificate (PEM): with --tls-cert/--tls-key, mutual TLS to a tls/ endpoint",
            exists=True,
            dir_okay=False,
        ),
    ] = None,
    tls_cert: Annotated[
        Path | None,
        typer.Option(
            "--tls-cert",
            help="this Inspector's certificate (PEM); its common name is its identity in the Explorer's access control",
            exists=True,
            dir_okay=False,
        ),
    ] = None,
    tls_key: Annotated[
        Path | None, typer.Option("--tls-key", help="the certificate's private key (PEM)", exists=True, dir_okay=False)
    ] = None,
    zenoh_config: Annotated[
        Path | None,
        typer.Option(
            "--zenoh-config",
            help="Zenoh JSON5 file the session starts from (deploy/zenoh/inspector.json5: lease, keep-alive, connect retry); --connect replaces its endpoints",
            exists=True,
            dir_okay=False,
        ),
    ] = None,
    explorer_keys: Annotated[
        list[str] | None,
        typer.Option(
            "--explorer-key",
            help="NAME=PATH: Explorer NAME's bundle-signing public key (PEM); only bundles NAME signed with it are taken "
            "from NAME (repeat per Explorer, and per key during a rotation). PATH alone: the one Explorer's key "
            "(--explorer-id names it)",
        ),
    ] = None,
    explorer_id: Annotated[
        str | None,
        typer.Option(
            "--explorer-id",
            help="the Explorer the --explorer-key keys belong to (its certificate's common name); a bundle naming another Explorer is refused",
        ),
    ] = None,
    fleet: Annotated[
        bool,
        typer.Option(
            "--fleet",
            help="take the handover of every Explorer of the mission (found by liveliness, or named by "
            "--explorer-key NAME=PATH) and plan one tour over all of them (docs/fleet.md); on by itself with keys "
            "of two Explorers",
        ),
    ] = False,
    secure: Annotated[
        bool | None,
        typer.Option(
            "--secure/--insecure",
            help="--secure: refuse to start without mutual TLS and --explorer-key; --insecure: a lab run with whatever "
            "is given, after a warning (= security.profile secure/lab; neither: secure over a tls/ endpoint, docs/security.md)",
        ),
    ] = None,
) -> None:
    """Receive the handover (resuming from OUT/chunks), verify it and plan stand-off poses."""
    import logging

    from explorer.cli_errors import stop_on_signals
    from explorer.config import load_config
    from explorer.transport import TlsFiles, init_log
    from inspector_stub.node import listen as run_listen
    from schema.signing import load_public_key

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    init_log("error")  # RUST_LOG=zenoh_link_tls=warn shows refused handshakes
    from explorer.config import check_endpoint

    try:
        for endpoint in connect:
            check_endpoint(endpoint)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--connect") from exc
    given = [tls_ca, tls_cert, tls_key]
    if any(given) and not all(given):
        raise typer.BadParameter("give --tls-ca, --tls-cert and --tls-key together", param_hint="--tls-*")
    tls = TlsFiles(tls_ca, tls_cert, tls_key) if all(given) else None
    if tls is not None and tls.common_name() != inspector_id:
        raise typer.BadParameter(
            f"--id {inspector_id!r} differs from the certificate's common name {tls.common_name()!r}: "
            "the Explorer accepts acks only in the certificate's name",
            param_hint="--id",
        )
    if any((tls is not None) != e.startswith("tls/") for e in connect):
        raise typer.BadParameter(
            "a tls/ endpoint needs --tls-ca/--tls-cert/--tls-key, and they need a tls/ endpoint", param_hint="--connect"
        )
    try:
        named, unnamed = parse_explorer_keys(explorer_keys or [])
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--explorer-key") from exc
    if unnamed and explorer_id is not None:
        named, unnamed = {explorer_id: unnamed}, []
    fleet = fleet or len(named) > 1
    if not fleet and len(named) == 1:  # NAME=PATH for the one Explorer: the old form, bound to it
        if explorer_id is not None and explorer_id not in named:
            raise typer.BadParameter(
                f"--explorer-id {explorer_id!r} has no key: {sorted(named)}", param_hint="--explorer-id"
            )
        (explorer_id, unnamed), named = next(iter(named.items())), {}
    if fleet and unnamed:
        raise typer.BadParameter(
            "with --fleet every key names its Explorer: --explorer-key NAME=PATH", param_hint="--explorer-key"
        )
    if fleet and (exit_after is not None or index is not None):
        raise typer.BadParameter(
            "--exit-after-version and --index are for one Explorer (a fleet plans what each Explorer assigns it)",
            param_hint="--fleet",
        )
    if not fleet and len(connect) > 1:
        raise typer.BadParameter("several --connect endpoints are for a fleet: add --fleet", param_hint="--connect")
    trusted = [load_public_key(p) for p in unnamed]
    trusted_by_explorer = {name: [load_public_key(p) for p in paths] for name, paths in named.items()}
    from explorer.cli_errors import enforce_profile, profile_override
    from explorer.security_profile import inspector_pieces

    overrides = [*(set_ or []), *([f"inspector.eta_m={eta!r}"] if eta is not None else []), *profile_override(secure)]
    try:
        mission_cfg = load_config(config, overrides)
    except ValueError as exc:  # pydantic's ValidationError included
        raise typer.BadParameter(one_line(exc), param_hint="--config/--set/--eta") from exc
    n_keys = len(trusted) + sum(len(k) for k in trusted_by_explorer.values())
    enforce_profile(inspector_pieces(tls is not None, n_keys), mission_cfg.security.profile, "inspector listen")
    cfg = mission_cfg.inspector
    if fleet:
        from inspector_stub.fleet import listen_fleet

        result = listen_fleet(
            connect, mission, out, inspector_id, cfg, stop_on_signals(), tls, trusted_by_explorer, zenoh_config
        )
        typer.echo(f"planned {len(result['planned_versions'])} times, fetched {result['fetched']} chunks -> {out}")
        return
    result = run_listen(
        connect[0],
        mission,
        out,
        inspector_id,
        cfg,
        stop_on_signals(),
        exit_after,
        index,
        tls=tls,
        trusted_keys=trusted,
        zenoh_config=zenoh_config,
        explorer_id=explorer_id,
    )
    typer.echo(f"planned versions {result['planned_versions']}, fetched {result['fetched']} chunks -> {out}")


def parse_explorer_keys(items: list[str]) -> tuple[dict[str, list[Path]], list[Path]]:
    """`--explorer-key` items -> ({Explorer name: its key files}, key files named by no Explorer).
    NAME=PATH names its Explorer (a valid key chunk); PATH alone is the one Explorer's key
    (the form before fleets). Raises ValueError for a missing file or mixed forms."""
    from explorer.channels import Keys

    named: dict[str, list[Path]] = {}
    unnamed: list[Path] = []
    for item in items:
        name, sep, path = item.partition("=")
        if sep and not Path(item).is_file():
            Keys("m").bundle(name)  # a name must be a key chunk: its handover keys start with it
            named.setdefault(name, []).append(Path(path))
        else:
            unnamed.append(Path(item))
    for path in [*unnamed, *(p for paths in named.values() for p in paths)]:
        if not path.is_file():
            raise ValueError(f"{path}: no such key file")
    if named and unnamed:
        raise ValueError("give every key as NAME=PATH, or one Explorer's keys as PATH alone, not both")
    return named, unnamed


@app.command("export")
def export(
    from_: Annotated[
        Path,
        typer.Option(
            "--from",
            help="an `inspector listen` output folder (plan.json, bundle.json, map.pcd, config.yaml)",
            exists=True,
            file_okay=False,
        ),
    ],
    ros2_bag: Annotated[
        Path,
        typer.Option(
            "--ros2-bag",
            help="rosbag2 folder to create (MCAP storage): poses, path, markers and the map (a topic per tile), latched",
        ),
    ],
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="override one output setting: inspector.ros2.field=value (repeatable)"),
    ] = None,
) -> None:
    """Write the folder's plan, polygon markers and map as an MCAP rosbag2 (Foxglove, `ros2 bag play`; docs/ros2.md)."""
    from inspector_stub.ros2_io import export_bag

    if ros2_bag.exists():
        raise typer.BadParameter(
            f"{ros2_bag} exists already: the bag is written to a new folder", param_hint="--ros2-bag"
        )
    if (from_ / "fleet.json").is_file():  # an `inspector listen --fleet` folder (docs/fleet.md)
        from inspector_stub.fleet import export_fleet_bag as export_bag
    try:
        summary = export_bag(from_, ros2_bag, set_)
    except (FileNotFoundError, ValueError) as exc:  # pydantic's ValidationError included
        raise typer.BadParameter(one_line(exc), param_hint="--from/--set") from exc
    tile_topics = [t for t in summary["topics"] if "/t_" in t]
    for topic, msgtype in summary["topics"].items():
        if topic not in tile_topics:
            typer.echo(f"{topic}  {msgtype}")
    if tile_topics:
        typer.echo(
            f"{tile_topics[0].rsplit('/', 1)[0]}/t_*  {summary['topics'][tile_topics[0]]} ({len(tile_topics)} tiles)"
        )
    typer.echo(
        f"bundle v{summary['bundle_version']}: {summary['targets']} targets, {summary['map_points']} map points "
        f"in {summary['tiles']} tiles -> {summary['mcap']}"
    )


def entry() -> None:
    """The `inspector` console script: every failure a one-line error (explorer/cli_errors.py)."""
    run_cli(app, "inspector")
