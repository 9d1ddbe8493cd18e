"""Install (or remove) one robot's service: `deploy/systemd/install ROLE --config mission.yaml ...`.

ROLE is `explorer` (explorer serve), `relay` (explorer relay) or `inspector` (inspector listen).
From the mission's YAML config (the one `explorer serve --config` reads: mission_id, robot_id,
nodes.endpoint, the nodes.tls_* files, nodes.signing_key) it writes:

- /etc/systemd/system/persephone-ROLE.service: deploy/systemd/persephone-ROLE.service with this
  machine's Python filled in;
- /etc/persephone/ROLE.env: the unit's EnvironmentFile (mission id, endpoints, security options);
- /etc/persephone/ROLE.yaml: the effective config (the unit reads this one, not yours);

creates the system user `persephone` (it owns the state folder /var/lib/persephone/ROLE, which
systemd creates, and the private keys the role reads: mode 600), then `systemctl daemon-reload`
and `systemctl enable` (`--now` with `--start`). `--dry-run` prints every file and command and
changes nothing; `--root DIR` writes the files under DIR and runs no command (images, tests).
`deploy/systemd/install uninstall ROLE [--purge]` disables and removes them (`--purge`: the state
folder too). docs/deploy.md.

Standard library plus explorer.config (to read the YAML as the nodes do): run it with the
project's Python (the `install` wrapper picks .venv/bin/python).
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout: import this checkout's package
    sys.path.insert(0, str(ROOT))

ROLES = ("explorer", "relay", "inspector")
USER = "persephone"
ETC = Path("/etc/persephone")
UNIT_DIR = Path("/etc/systemd/system")
STATE = Path("/var/lib/persephone")
SYSTEMD_RUN = Path("/run/systemd/system")
# What `explorer serve` runs until a clean stop: its own --timeout defaults to an hour, after which
# it exits 1 (and systemd would restart it); a service serves for 30 days unless stopped.
SERVE_TIMEOUT_S = 30 * 24 * 3600


class InstallError(ValueError):
    """The config or the options cannot make a working service; the message says what to fix."""


@dataclass
class Plan:
    """What an install does: files (path, text, mode, group-readable by USER) and commands."""

    files: list[tuple[Path, str, int]] = field(default_factory=list)
    commands: list[list[str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def unit_name(role: str) -> str:
    return f"persephone-{role}.service"


def render_unit(role: str, python: Path) -> str:
    """The role's unit with this machine's interpreter. A Python under /home or /root cannot run
    with ProtectHome=yes (the service would not even find its interpreter): read-only there."""
    text = (HERE / unit_name(role)).read_text()
    home = any(python.is_relative_to(p) for p in (Path("/home"), Path("/root"), Path("/run/user")))
    return (
        text.replace("@PYTHON@", str(python))
        .replace("@ROOT@", str(ROOT))
        .replace("@PROTECT_HOME@", "read-only" if home else "yes")
    )


def _word(name: str, value: object) -> str:
    """`value` as one word of ExecStart (systemd splits $VAR at whitespace)."""
    text = str(value)
    if not text or any(c.isspace() or c in "\"'\\$" for c in text):
        raise InstallError(f"{name} {text!r}: a path or value for a unit may not be empty or hold spaces or quotes")
    return text


def env_text(role: str, values: dict[str, object], source: Path) -> str:
    lines = [
        f"# {ETC / (role + '.env')}: EnvironmentFile of {unit_name(role)}",
        f"# written by deploy/systemd/install {role} from {source}; edit and `systemctl restart {unit_name(role)}`",
    ]
    for key, value in values.items():
        words = value if isinstance(value, list) else [value]
        text = " ".join(_word(key, w) for w in words)
        lines.append(f'{key}="{text}"' if len(words) != 1 else f"{key}={text}")
    return "\n".join(lines) + "\n"


def _local(endpoint: str) -> str:
    """A listener on every interface is dialled on loopback from this machine."""
    return endpoint.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def _sets(items: list[str]) -> list[str]:
    return [w for item in items for w in ("--set", item)]


def role_values(role: str, cfg, config_copy: Path, args) -> tuple[dict[str, object], list[Path], list[Path]]:
    """(the env file's variables, the files the role reads, the private keys among them). The
    variables fill the unit's ExecStart so that it is the argv explorer/mission.py builds for the
    role (`Mission.serve`, `Mission.inspector` with its `Security.inspector_args`)."""
    from explorer.mission import Security

    nodes = cfg.nodes
    tls = [nodes.tls_root_ca, nodes.tls_certificate, nodes.tls_private_key]
    secured = all(f is not None for f in tls)
    security: list[str] = []
    reads: list[Path] = []
    keys: list[Path] = []
    zenoh = ROOT / "deploy" / "zenoh"
    if role == "explorer":
        if args.input is None:
            raise InstallError("explorer: give --input (the recording `explorer serve` replays)")
        items = []
        if secured:
            items += [f"nodes.{n}={_word(n, getattr(nodes, n))}" for n in ("tls_root_ca", "tls_certificate")]
            items += [f"nodes.tls_private_key={_word('tls_private_key', nodes.tls_private_key)}"]
            items += [f"nodes.access_control={str(nodes.access_control).lower()}"]
            reads += [Path(nodes.tls_root_ca), Path(nodes.tls_certificate)]
            keys += [Path(nodes.tls_private_key)]
        if nodes.signing_key is not None:
            items += [f"nodes.signing_key={_word('signing_key', nodes.signing_key)}"]
            keys += [Path(nodes.signing_key)]
        values = {
            "PERSEPHONE_MISSION": cfg.mission_id,
            "PERSEPHONE_ENDPOINT": nodes.endpoint,
            "PERSEPHONE_INPUT": Path(args.input).resolve(),
            "PERSEPHONE_RATE": repr(float(args.rate)),
            "PERSEPHONE_CONFIG": config_copy,
            "PERSEPHONE_SECURITY": _sets(items),
            # The config's own Zenoh file if it names one, else the committed one.
            "PERSEPHONE_ZENOH": [] if nodes.zenoh_config else _sets([f"nodes.zenoh_config={zenoh / 'explorer.json5'}"]),
            "PERSEPHONE_ARGS": [],
            "PERSEPHONE_TIMEOUT_S": repr(float(SERVE_TIMEOUT_S)),
        }
        return values, reads, keys
    ident = args.id or ("inspector-1" if role == "inspector" else "relay-1")
    tls_dir = Path(args.tls_dir) if args.tls_dir else (Path(nodes.tls_root_ca).parent if secured else None)
    files = Security(tls_dir or Path("/nonexistent"), cfg.robot_id, (ident,), signed=nodes.signing_key is not None)
    if tls_dir is not None:
        reads += [files.root_ca, files.certificate(ident)]
        keys += [files.private_key(ident)]
    if role == "inspector":
        pub = Path(nodes.signing_key).with_suffix(".pub") if nodes.signing_key is not None else None
        if tls_dir is not None:
            security = files.inspector_args(ident)  # TLS files, and the signing key's .pub beside them
            pub = files.signing_key.with_suffix(".pub") if files.signed else None
        elif pub is not None:  # signed bundles over a clear link
            security = ["--explorer-key", str(pub), "--explorer-id", cfg.robot_id]
        reads += [pub] if pub is not None else []
        values = {
            "PERSEPHONE_MISSION": cfg.mission_id,
            "PERSEPHONE_CONNECT": args.connect or _local(nodes.endpoint),
            "PERSEPHONE_ID": ident,
            "PERSEPHONE_ZENOH": ["--zenoh-config", zenoh / "inspector.json5"],
            "PERSEPHONE_SECURITY": security,
            "PERSEPHONE_CONFIG": config_copy,
            "PERSEPHONE_ARGS": [],
        }
        return values, reads, keys
    # relay (explorer/mission.py builds no relay command yet: the unit's own)
    if args.upstream is None or args.listen is None:
        raise InstallError("relay: give --upstream (the Explorer's or the next relay's router) and --listen")
    explorer_key = Path(args.explorer_key) if args.explorer_key else None
    if explorer_key is None and nodes.signing_key is not None:
        explorer_key = Path(nodes.signing_key).with_suffix(".pub")
    if explorer_key is None:
        raise InstallError("relay: give --explorer-key (the Explorer's bundle-signing public key) or nodes.signing_key")
    reads += [explorer_key]
    if tls_dir is not None:
        security = ["--tls-ca", str(files.root_ca), "--tls-cert", str(files.certificate(ident))]
        security += ["--tls-key", str(files.private_key(ident))]
    values = {
        "PERSEPHONE_MISSION": cfg.mission_id,
        "PERSEPHONE_UPSTREAM": args.upstream,
        "PERSEPHONE_LISTEN": args.listen,
        "PERSEPHONE_ID": ident,
        "PERSEPHONE_EXPLORER_KEY": explorer_key,
        "PERSEPHONE_SECURITY": [*security, "--explorer-id", cfg.robot_id],
        "PERSEPHONE_ARGS": ["--config", config_copy],
    }
    return values, reads, keys


def _systemctl(*args: str) -> list[str]:
    return ["systemctl", *args]


def install_plan(args) -> Plan:
    import yaml

    from explorer.config import load_config

    role = args.role
    config = Path(args.config).resolve()
    try:
        cfg = load_config(config, list(args.set or []))
    except (OSError, ValueError) as exc:
        raise InstallError(f"cannot read the mission config {config}: {exc}") from exc
    python = Path(args.python).absolute()
    config_copy = ETC / f"{role}.yaml"
    values, reads, keys = role_values(role, cfg, config_copy, args)
    plan = Plan()
    plan.files.append((UNIT_DIR / unit_name(role), render_unit(role, python), 0o644))
    plan.files.append((ETC / f"{role}.env", env_text(role, values, config), 0o640))
    # The effective config (the file with --set applied, every default spelled out), as
    # `explorer config show` prints it: what the service runs does not change with a later default.
    effective = yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
    plan.files.append((config_copy, f"# {config_copy}: the effective config of {config}\n{effective}", 0o640))
    for path in [*reads, *keys]:
        if not path.is_file():
            plan.warnings.append(f"{path} does not exist yet: install it before the service starts")
        elif not path.is_relative_to(ETC):
            plan.warnings.append(f"{path} is outside {ETC}: the unit reads it, but only {ETC} is mounted read-only")
    plan.commands.append(
        [
            "sh",
            "-c",
            f"getent passwd {USER} >/dev/null || useradd --system --user-group --home-dir {STATE} "
            f"--no-create-home --shell /usr/sbin/nologin {USER}",
        ]
    )
    plan.commands.append(["chgrp", USER, str(ETC / f"{role}.env"), str(config_copy)])
    for key in keys:  # the service user reads its keys; nobody else may (they are refused at load otherwise)
        plan.commands += [["chown", f"{USER}:{USER}", str(key)], ["chmod", "600", str(key)]]
    plan.commands.append(_systemctl("daemon-reload"))
    plan.commands.append(_systemctl("enable", *(["--now"] if args.start else []), unit_name(role)))
    return plan


def uninstall_plan(args) -> Plan:
    role = args.role
    plan = Plan()
    plan.commands.append(["sh", "-c", f"systemctl disable --now {unit_name(role)} || true"])
    paths = [UNIT_DIR / unit_name(role), ETC / f"{role}.env", ETC / f"{role}.yaml"]
    plan.commands.append(["rm", "-f", *map(str, paths)])
    plan.commands.append(_systemctl("daemon-reload"))
    if args.purge:
        plan.commands.append(["rm", "-rf", str(STATE / role)])
    else:
        plan.warnings.append(f"kept the state in {STATE / role} and the user {USER} (`--purge` removes the state)")
    return plan


def _under(root: Path, path: Path) -> Path:
    return root / path.relative_to("/")


def carry_out(plan: Plan, root: Path, dry_run: bool, out=sys.stdout) -> None:
    for warning in plan.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    for path, text, mode in plan.files:
        target = _under(root, path)
        if dry_run:
            print(f"### {target} (mode {mode:o})\n{text}", file=out)
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_text(text)
        tmp.chmod(mode)
        os.replace(tmp, target)
        print(f"wrote {target}", file=out)
    for cmd in plan.commands:
        line = shlex.join(cmd)
        if dry_run or root != Path("/"):
            print(f"{'would run' if dry_run else 'skipped (--root)'}: {line}", file=out)
            continue
        print(f"run: {line}", file=out)
        subprocess.run(cmd, check=True)


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="deploy/systemd/install", description=__doc__.split("\n\n")[0])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--dry-run", action="store_true", help="print the files and commands, change nothing")
    common.add_argument("--root", default="/", help="write the files under this folder and run no command")
    sub = parser.add_subparsers(dest="action", required=True)
    for role in ROLES:
        p = sub.add_parser(role, parents=[common], help=f"install {unit_name(role)}")
        p.add_argument("--config", required=True, help="the mission's YAML config (explorer serve --config)")
        p.add_argument("--set", action="append", help="override one config field, as the CLIs' --set")
        p.add_argument("--python", default=sys.executable, help="the interpreter with the package (default: this one)")
        p.add_argument("--start", action="store_true", help="start it now too (systemctl enable --now)")
        if role == "explorer":
            p.add_argument("--input", help="the recording `explorer serve` replays (rosbag2 or simulator output)")
            p.add_argument("--rate", type=float, default=1.0, help="replay speed (1 = real time)")
        else:
            p.add_argument("--id", help=f"this {role}'s id = its certificate's common name ({role}-1)")
            p.add_argument("--tls-dir", help="folder of ca.crt, ID.crt, ID.key (default: that of nodes.tls_root_ca)")
        if role == "inspector":
            p.add_argument("--connect", help="the Explorer's router or a relay, e.g. tls/10.0.0.1:7447")
        if role == "relay":
            p.add_argument("--explorer-key", help="the bundle-signing public key (default: nodes.signing_key's .pub)")
            p.add_argument("--upstream", help="the Explorer's (or the next relay's) router, e.g. tls/10.0.0.1:7447")
            p.add_argument("--listen", help="where Inspectors and downstream relays connect, e.g. tls/0.0.0.0:7448")
        p.set_defaults(role=role)
    u = sub.add_parser("uninstall", parents=[common], help="disable and remove a role's unit and files")
    u.add_argument("role", choices=ROLES)
    u.add_argument("--purge", action="store_true", help="also delete the role's state folder")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    root = Path(args.root).resolve()
    if not args.dry_run and root == Path("/") and os.geteuid() != 0:
        print("install: run as root (or with --dry-run, or --root DIR)", file=sys.stderr)
        return 2
    # sd_booted(): systemd is the init system only where /run/systemd/system exists. Refuse before
    # anything is written rather than leave a user and files behind a failed `systemctl enable`.
    if not args.dry_run and root == Path("/") and (shutil.which("systemctl") is None or not SYSTEMD_RUN.is_dir()):
        print(
            "install: systemd does not run this machine (no /run/systemd/system): see deploy/container/",
            file=sys.stderr,
        )
        return 2
    try:
        plan = uninstall_plan(args) if args.action == "uninstall" else install_plan(args)
    except InstallError as exc:
        print(f"install: {exc}", file=sys.stderr)
        return 2
    carry_out(plan, root, args.dry_run)
    return 0


if __name__ == "__main__":
    sys.exit(main())
