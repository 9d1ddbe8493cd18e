"""`explorer` command line. Heavy imports (open3d, onnxruntime, zenoh) live inside commands so
`explorer --help` and `--version` stay instant."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

from explorer import __version__
from explorer.cli_errors import run_cli

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Explorer robot: mineral perception and handover.",
)
config_app = typer.Typer(no_args_is_help=True, help="Inspect the effective configuration.")
app.add_typer(config_app, name="config")
model_app = typer.Typer(no_args_is_help=True, help="CLIPSeg model bundles: export to ONNX.")
app.add_typer(model_app, name="model")

ConfigOption = Annotated[
    Path | None,
    typer.Option("--config", "-c", help="YAML mission config", exists=True, dir_okay=False),
]
SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", help="override one field: section.field=value (repeatable)"),
]


INPUT_HELP = (
    "recording: rosbag2 folder (MCAP or sqlite3), ROS 1 .bag, KITTI odometry sequence / raw drive / object "
    "frames folder, PJLab calibration folder, or a simulator output (bag/ + ground_truth.json); docs/own-data.md"
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"explorer {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="print the version and exit"),
    ] = False,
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
    source: Annotated[
        str | None,
        typer.Option("--source", help="hub id (CIDAS/clipseg-rd64-refined) or a save_pretrained folder"),
    ] = None,
    random_init: Annotated[
        bool,
        typer.Option("--random-init", help="full-size reference configuration, random weights (offline)"),
    ] = False,
    tiny: Annotated[
        bool, typer.Option("--tiny", help="tiny configuration, random weights (offline, for tests)")
    ] = False,
    int8: Annotated[bool, typer.Option("--int8", help="onnxruntime dynamic int8 quantisation of the graphs")] = False,
    single: Annotated[
        bool, typer.Option("--single", help="also write the single-graph reference clipseg.onnx")
    ] = False,
    bpe_vocab: Annotated[
        Path | None,
        typer.Option(
            "--bpe-vocab",
            help="random/tiny: vocab.json+merges.txt folder, bpe_simple_vocab_16e6.txt.gz or open_clip_torch wheel",
            exists=True,
        ),
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="random-weight seed")] = 0,
    opset: Annotated[int, typer.Option("--opset", help="ONNX opset")] = 17,
) -> None:
    """Export CLIPSeg to the three-graph ONNX bundle (needs the "export" extra: torch, transformers, onnx)."""
    from explorer_tools.clipseg_export import ExportError, export

    try:
        info = export(
            out,
            source,
            random_init=random_init,
            tiny=tiny,
            int8=int8,
            single=single,
            bpe_vocab=bpe_vocab,
            seed=seed,
            opset=opset,
        )
    except ExportError as exc:
        raise typer.BadParameter(str(exc)) from exc
    typer.echo(
        f"wrote {out}: {info.source} ({info.weights} weights), {info.precision}, input {info.input_size}, layers {info.extract_layers}"
    )


def _mission_config(config: Path | None, overrides: list[str] | None, extra: list[str]):
    from explorer.cli_errors import one_line
    from explorer.config import load_config

    try:
        return load_config(config, [*(overrides or []), *extra])
    except ValueError as exc:
        raise typer.BadParameter(one_line(exc)) from exc


@app.command("run")
def run(
    input: Annotated[
        Path,
        typer.Option(
            "--input",
            "-i",
            help=INPUT_HELP,
            exists=True,
        ),
    ],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="output folder; a run killed part-way resumes from its checkpoint here")
    ],
    prompt: Annotated[
        list[str] | None, typer.Option("--prompt", "-p", help="free-text prompt, one class each (repeatable)")
    ] = None,
    segmenter: Annotated[
        str | None,
        typer.Option("--segmenter", help="oracle (simulation ground truth degraded like a model) or clipseg"),
    ] = None,
    model: Annotated[
        Path | None,
        typer.Option(
            "--model", help="CLIPSeg model bundle folder (with --segmenter clipseg)", exists=True, file_okay=False
        ),
    ] = None,
    odometry: Annotated[
        str | None,
        typer.Option(
            "--odometry",
            help="where scan poses come from: topic (nav_msgs/Odometry), lidar (KISS-ICP on the scans) or none "
            "(a static sensor); default: topic when the recording has one, else lidar",
        ),
    ] = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="no progress bar")] = False,
) -> None:
    """Run the whole Explorer pipeline offline over a recording and write the handover bundle."""
    import json

    from explorer.run import RunError, run_offline
    from explorer.run_outcome import NothingMapped, damaged_line

    extra = []
    if prompt:
        extra.append("see.prompts=" + json.dumps(list(prompt)))
    if segmenter:
        extra.append(f"see.segmenter={segmenter}")
    if model:
        extra.append(f"see.model_dir={json.dumps(str(model))}")
    if odometry:
        extra.append(f"odometry.source={odometry}")
    cfg = _mission_config(config, set_, extra)
    try:
        stats = run_offline(input, out, cfg, progress=not quiet, say=lambda line: typer.echo(line, err=True))
    except NothingMapped:
        raise  # its own line: the cause and the fix
    except RunError as exc:
        raise typer.BadParameter(str(exc)) from exc
    counts, size = stats["counts"], stats["bytes"]
    typer.echo(
        f"{stats['frames']} frames with the {stats['segmenter']} segmenter: {counts['boxes']} deposits, {counts['polygons']} polygons, "
        f"{counts['areas']} areas; bundle {size['bundle_without_tiles']:,} B vs raw semantic cloud {size['raw_semantic_cloud']:,} B "
        f"({size['raw_over_bundle']:.0f}x) -> {out}"
    )
    if stats["input_damage"]:
        typer.echo(f"explorer: error: {damaged_line(stats['input_damage'], stats['frames'], out)}", err=True)
        raise typer.Exit(2)


@app.command("evaluate")
def evaluate(
    run_dir: Annotated[
        Path, typer.Option("--run", help="output folder of `explorer run`", exists=True, file_okay=False)
    ],
    truth: Annotated[
        Path, typer.Option("--truth", help="ground_truth.json of the recording", exists=True, dir_okay=False)
    ],
    gate_m: Annotated[
        float, typer.Option("--gate", help="matching gate, metres (at least half the deposit's diagonal)")
    ] = 1.0,
) -> None:
    """Score a run against ground truth: writes RUN/metrics.json and RUN/plots/, prints a table."""
    from explorer.report import evaluate_run

    metrics, table = evaluate_run(run_dir, truth, gate_m)
    typer.echo(table)


@app.command("sim")
def sim(
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder: bag/, ground_truth.json, preview.png")],
    world: Annotated[
        str, typer.Option("--world", help="procedural | gm-kum | path to an STL/OBJ/PLY mine mesh")
    ] = "procedural",
    seed: Annotated[int, typer.Option("--seed", help="random seed")] = 0,
    duration: Annotated[
        float | None, typer.Option("--duration", help="recorded seconds (default: SimConfig.duration_s)")
    ] = None,
    sim_config: Annotated[
        Path | None, typer.Option("--sim-config", help="YAML file of SimConfig fields", exists=True, dir_okay=False)
    ] = None,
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


@app.command("sim-fleet")
def sim_fleet(
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder: <robot>/bag, ground_truth.json; fleet.json")],
    seed: Annotated[int, typer.Option("--seed", help="seed of the mine and its deposits")] = 0,
    overlap_m: Annotated[float, typer.Option("--overlap", help="metres of drift A both robots drive")] = 20.0,
    apart: Annotated[bool, typer.Option("--apart", help="routes that do not overlap (bravo stays on B)")] = False,
    told: Annotated[bool, typer.Option("--told", help="bravo's start pose is told to the pipeline")] = False,
    drift: Annotated[bool, typer.Option("--drift", help="odometry drift on both robots")] = False,
    fleet_config: Annotated[
        Path | None, typer.Option("--fleet-config", help="YAML FleetSimConfig (overrides the options above)")
    ] = None,
    set_: SetOption = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="no progress bar")] = False,
) -> None:
    """Simulate a fleet: two (or, from --fleet-config, more) robots through one network mine (docs/fleet.md)."""
    import yaml

    from explorer.config import parse_override
    from explorer.sim.fleet import FleetSimConfig, fleet_mine, simulate_fleet, two_robot_fleet

    try:
        if fleet_config is not None:
            fleet = FleetSimConfig.model_validate(yaml.safe_load(fleet_config.read_text()))
        else:
            sets = dict(parse_override(t) for t in set_ or [])
            mine = fleet_mine(seed=seed, **{k.removeprefix("sim."): v for k, v in sets.items()})
            fleet = two_robot_fleet(mine, overlap_m=overlap_m, overlapping=not apart, told=told, drift=drift)
    except ValueError as exc:  # pydantic's ValidationError is one
        raise typer.BadParameter(str(exc)) from exc
    record = simulate_fleet(fleet, out, progress=not quiet)
    for robot in record["robots"]:
        typer.echo(
            f"{robot['name']}: {len(robot['deposits_seen'])} deposits seen, start pose told: {robot['start_pose_told']}"
        )
    typer.echo(f"driven overlap {record['driven_overlap_m']} m; {len(record['deposits'])} deposits in {out}/fleet.json")


@app.command("bag-info")
def bag_info(
    path: Annotated[
        Path,
        typer.Argument(help="a recording of any format `explorer run --input` takes (docs/own-data.md)", exists=True),
    ],
    config: ConfigOption = None,
    set_: SetOption = None,
) -> None:
    """What a recording holds (a bag's topics with types, counts and rates) and which streams a
    run uses; exit 2 when it is damaged."""
    from explorer.datasets.recording import info_lines

    lines, damage = info_lines(path, _mission_config(config, set_, []))
    for line in lines:
        typer.echo(line)
    if damage:
        typer.echo(f"explorer: error: input damaged: {damage}; a run maps the frames before the damage", err=True)
        raise typer.Exit(2)


node_app = typer.Typer(no_args_is_help=True, help="Run one Explorer process on Zenoh.")
app.add_typer(node_app, name="node")
EndpointOption = Annotated[
    str | None, typer.Option("--endpoint", help="Zenoh endpoint of the handover node's router (default nodes.endpoint)")
]
StateOption = Annotated[
    Path | None, typer.Option("--state", help="state folder: checkpoints, chunks, bundles (default nodes.state_dir)")
]
MissionOption = Annotated[str | None, typer.Option("--mission", help="mission id (default mission_id)")]
ProfileOption = Annotated[
    bool | None,
    typer.Option(
        "--secure/--insecure",
        help="--secure: refuse to start unless mutual TLS, access control and bundle signing are all set; --insecure: "
        "a lab run with whatever is set, after a warning (= security.profile secure/lab; neither: secure when the "
        "TLS files are set, docs/security.md)",
    ),
]


def _explorer_config(prog, config, set_, endpoint, state, mission, secure, extra=()):
    """`_node_config` of an Explorer process (`prog`: its command, for the banner), held to its
    security profile."""
    from explorer.cli_errors import enforce_profile, profile_override
    from explorer.security_profile import explorer_pieces

    cfg = _node_config(config, set_, endpoint, state, mission, [*extra, *profile_override(secure)])
    enforce_profile(explorer_pieces(cfg.nodes), cfg.security.profile, prog)
    return cfg


def _node_config(config, set_, endpoint, state, mission, extra=()):
    import json

    more = list(extra)
    if endpoint:
        more.append(f"nodes.endpoint={json.dumps(endpoint)}")
    if state:
        more.append(f"nodes.state_dir={json.dumps(str(state))}")
    if mission:
        more.append(f"mission_id={json.dumps(mission)}")
    return _mission_config(config, set_, more)


def _logging() -> None:
    import logging

    from explorer.transport import init_log

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    # Zenoh's own log (refused TLS handshakes, dropped links) on stderr: errors by default,
    # more with RUST_LOG, e.g. RUST_LOG=zenoh_link_tls=warn (docs/security.md).
    init_log("error")


@node_app.command("perceive")
def node_perceive(
    input: Annotated[
        Path | None,
        typer.Option("--input", "-i", help=INPUT_HELP + ", replayed", exists=True),
    ] = None,
    live: Annotated[
        bool, typer.Option("--live", help="consume live ROS 2 CDR messages from the Zenoh keys of nodes.ros_keys")
    ] = False,
    truth: Annotated[
        Path | None,
        typer.Option(
            "--truth",
            help="ground_truth.json for the oracle segmenter on live simulated input",
            exists=True,
            dir_okay=False,
        ),
    ] = None,
    rate: Annotated[
        float | None, typer.Option("--rate", help="replay speed, 1 = real time, 0 = as fast as possible")
    ] = None,
    odometry: Annotated[
        str | None,
        typer.Option(
            "--odometry", help="with --input: topic, lidar (KISS-ICP) or none; default topic if any, else lidar"
        ),
    ] = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    endpoint: EndpointOption = None,
    state: StateOption = None,
    mission: MissionOption = None,
    secure: ProfileOption = None,
) -> None:
    """See + Locate per frame; puts AugmentedCloud and Odometry messages."""
    from explorer.cli_errors import stop_on_signals
    from explorer.nodes.perceive import run_perceive

    _logging()
    if (input is None) == (not live):
        raise typer.BadParameter("give exactly one of --input BAG and --live")
    cfg = _explorer_config(
        "explorer node perceive",
        config,
        set_,
        endpoint,
        state,
        mission,
        secure,
        ([f"nodes.replay_rate={rate}"] if rate is not None else [])
        + ([f"odometry.source={odometry}"] if odometry else []),
    )
    run_perceive(cfg, input, stop_on_signals(), truth=truth)


def _node_command(name: str, load_node: Callable[[], type], doc: str) -> None:
    """Register `explorer node NAME`, the one body of the nodes that take only the common
    options: read the config, start logging, run the node `load_node()` gives until a signal.
    `load_node` imports the node's module when the command runs, not when the CLI loads."""

    def command(
        config: ConfigOption = None,
        set_: SetOption = None,
        endpoint: EndpointOption = None,
        state: StateOption = None,
        mission: MissionOption = None,
        secure: ProfileOption = None,
    ) -> None:
        from explorer.cli_errors import stop_on_signals

        _logging()
        cfg = _explorer_config(f"explorer node {name}", config, set_, endpoint, state, mission, secure)
        load_node()(cfg).run(stop_on_signals())

    command.__doc__ = doc
    command.__name__ = f"node_{name}"
    node_app.command(name)(command)


_node_command(
    "map",
    lambda: importlib.import_module("explorer.nodes.mapper").MapNode,
    "Track + Model + Plan; owns the persistent map; publishes the graph and the map.",
)
_node_command(
    "handover",
    lambda: importlib.import_module("explorer.nodes.handover").HandoverNode,
    "The Zenoh router of the Explorer: versioned bundles, chunks by hash, acks.",
)


@app.command("serve")
def serve(
    input: Annotated[
        Path,
        typer.Option("--input", "-i", help=INPUT_HELP + ", replayed", exists=True),
    ],
    rate: Annotated[float, typer.Option("--rate", help="replay speed, 1 = real time, 0 = as fast as possible")] = 1.0,
    exit_when_acked: Annotated[
        str | None,
        typer.Option(
            "--exit-when-acked",
            help="stop once these Inspectors hold the last bundle: an id, ids separated by commas, or `all` (every Inspector the handover node sees alive)",
        ),
    ] = None,
    timeout: Annotated[float, typer.Option("--timeout", help="give up (exit 1) after this many seconds")] = 3600.0,
    config: ConfigOption = None,
    set_: SetOption = None,
    endpoint: EndpointOption = None,
    state: StateOption = None,
    mission: MissionOption = None,
    secure: ProfileOption = None,
) -> None:
    """All three Explorer processes (handover, map, perceive), each its own OS process and Zenoh
    session; stops them when the replay is over and the last bundle is out, or on Ctrl-C."""
    from explorer.nodes.serve import serve_all

    _logging()
    cfg = _explorer_config("explorer serve", config, set_, endpoint, state, mission, secure)
    raise typer.Exit(serve_all(cfg, input, rate, config, set_ or [], exit_when_acked, timeout))


@app.command("relay")
def relay(
    upstream: Annotated[
        str,
        typer.Option("--upstream", help="the upstream hop's router: the Explorer's or another relay's, tcp/HOST:PORT"),
    ],
    listen: Annotated[
        str, typer.Option("--listen", help="where downstream relays and Inspectors connect, e.g. tcp/0.0.0.0:7448")
    ],
    store: Annotated[Path, typer.Option("--store", help="relay state: bundles/, chunks/, acks/, stats/relay.json")],
    explorer_key: Annotated[
        Path,
        typer.Option(
            "--explorer-key",
            help="the Explorer's bundle-signing public key (PEM): only bundles it signed are kept",
            exists=True,
            dir_okay=False,
        ),
    ],
    mission: MissionOption = None,
    relay_id: Annotated[
        str, typer.Option("--id", help="this relay's id (its certificate's common name with TLS), e.g. relay-1")
    ] = "relay-1",
    explorer_id: Annotated[
        str | None, typer.Option("--explorer-id", help="the Explorer the key belongs to (default robot_id)")
    ] = None,
    zenoh_config: Annotated[
        Path | None,
        typer.Option(
            "--zenoh-config", help="Zenoh JSON5 file the session starts from (= nodes.zenoh_config)", exists=True
        ),
    ] = None,
    tls_ca: Annotated[
        Path | None, typer.Option("--tls-ca", help="mission CA (PEM): mutual TLS on both hops", exists=True)
    ] = None,
    tls_cert: Annotated[
        Path | None, typer.Option("--tls-cert", help="this relay's certificate (PEM), common name = --id", exists=True)
    ] = None,
    tls_key: Annotated[
        Path | None, typer.Option("--tls-key", help="the certificate's private key (PEM)", exists=True)
    ] = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    secure: Annotated[
        bool | None,
        typer.Option(
            "--secure/--insecure",
            help="--secure: refuse to start unless mutual TLS and access control on its router are set; --insecure: "
            "a lab run, after a warning (= security.profile secure/lab; neither: secure with the TLS files)",
        ),
    ] = None,
) -> None:
    """A breadcrumb relay: keeps the Explorer's newest signed bundle and its chunks on disk,
    serves them downstream whether or not the Explorer is reachable, carries acks back
    (docs/relay.md)."""
    import faulthandler
    import json
    import signal

    from explorer.cli_errors import one_line, stop_on_signals
    from explorer.config import check_endpoint
    from explorer.relay.node import RelayNode
    from explorer.transport import TlsFiles
    from schema.signing import load_public_key

    _logging()
    faulthandler.register(signal.SIGUSR1)  # `kill -USR1 <pid>`: every thread's stack on stderr
    tls_given = [f for f in (tls_ca, tls_cert, tls_key) if f is not None]
    if tls_given and len(tls_given) != 3:
        raise typer.BadParameter("TLS needs --tls-ca, --tls-cert and --tls-key together")
    # The relay's router listens on --listen: that is its nodes.endpoint (the TLS and access
    # control checks of the nodes section apply to it as to the Explorer's router).
    extra = [f"nodes.zenoh_config={json.dumps(str(zenoh_config))}"] if zenoh_config else []
    for field, path in (("tls_root_ca", tls_ca), ("tls_certificate", tls_cert), ("tls_private_key", tls_key)):
        if path is not None:
            extra.append(f"nodes.{field}={json.dumps(str(path))}")
    from explorer.cli_errors import enforce_profile, profile_override

    cfg = _node_config(config, set_, listen, None, mission, [*extra, *profile_override(secure)])
    try:
        for endpoint in (upstream, listen):
            check_endpoint(endpoint)
        key = load_public_key(explorer_key)
    except ValueError as exc:
        raise typer.BadParameter(one_line(exc)) from exc
    from explorer.security_profile import relay_pieces

    enforce_profile(relay_pieces(cfg.nodes), cfg.security.profile, "explorer relay")
    tls = TlsFiles.of(cfg.nodes)
    node = RelayNode(cfg, upstream, listen, store, [key], relay_id=relay_id, explorer_id=explorer_id, tls=tls)
    node.run(stop_on_signals())


@app.command("demo")
def demo(
    out: Annotated[Path | None, typer.Option("--out", "-o", help="run folder (default runs/<UTC timestamp>)")] = None,
    out_root: Annotated[Path, typer.Option("--out-root", help="parent of the timestamped run folder")] = Path("runs"),
    cache: Annotated[
        Path, typer.Option("--cache", help="simulated recordings, keyed by a digest of the simulator config")
    ] = Path("runs/cache"),
    seed: Annotated[int, typer.Option("--seed", help="simulator seed")] = 0,
    duration: Annotated[float, typer.Option("--duration", help="simulated seconds of driving")] = 40.0,
    segmenter: Annotated[str | None, typer.Option("--segmenter", help="oracle (default) or clipseg")] = None,
    model: Annotated[
        Path | None,
        typer.Option(
            "--model",
            help="CLIPSeg bundle folder (with --segmenter clipseg; docs/models.md)",
            exists=True,
            file_okay=False,
        ),
    ] = None,
    rate: Annotated[
        float, typer.Option("--rate", help="replay speed, 1 = real time, 0 = as fast as the nodes go")
    ] = 0.0,
    timeout: Annotated[float, typer.Option("--timeout", help="give up on the mission after this many seconds")] = 480.0,
    keyframes: Annotated[
        int, typer.Option("--keyframes", help="camera keyframes with confidence heat maps in the Rerun file")
    ] = 4,
    config: ConfigOption = None,
    set_: SetOption = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="no progress bars")] = False,
    secure: Annotated[
        bool,
        typer.Option(
            "--secure",
            help="mutual TLS, access control and signed bundles, with identities made for this run, every process "
            "started with --secure (= security.profile secure; without: a lab run, docs/security.md)",
        ),
    ] = False,
) -> None:
    """The main job: simulate the default mine (cached), run the Explorer's processes and an
    Inspector as separate processes over loopback Zenoh, hand over, plan, then score the received
    bundle against ground truth; summary, metrics, PNGs, HTML report and a Rerun file in one folder."""
    import json

    from explorer.mainjob import MainJobError, default_sim_config, run_main_job

    extra = []
    if segmenter:
        extra.append(f"see.segmenter={segmenter}")
    if model:
        extra.append(f"see.model_dir={json.dumps(str(model.resolve()))}")
    cfg = _mission_config(config, set_, extra)
    secure = secure or cfg.security.profile == "secure"
    if cfg.see.segmenter == "clipseg" and cfg.see.model_dir is None:
        raise typer.BadParameter(
            "--segmenter clipseg needs --model DIR (a bundle written by `explorer model export`, docs/models.md)"
        )
    try:
        result = run_main_job(
            cfg,
            default_sim_config(seed, duration),
            out_root=out_root,
            cache_dir=cache,
            out=out,
            rate=rate,
            timeout_s=timeout,
            n_keyframes=keyframes,
            progress=not quiet,
            secure=secure,
        )
    except MainJobError as exc:
        typer.echo(f"main job failed: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(result.table)
    typer.echo("\nsteps: " + ", ".join(f"{k} {v:.1f} s" for k, v in result.seconds.items()))
    typer.echo(
        f"outputs in {result.out}: summary.txt, summary.json, metrics.json, report/report.html (+ PNGs), mission.rrd, "
        "inspector/ (plan, map, received bundle), explorer_state/, logs/"
    )


def entry() -> None:
    """The `explorer` console script: every failure a one-line error (explorer/cli_errors.py)."""
    run_cli(app, "explorer")
