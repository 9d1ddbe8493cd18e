"""One mission's processes on one machine, described in one place: the Explorer's (`explorer
serve`, or its nodes one by one: `explorer node handover|map|perceive`) and its Inspectors'
(`inspector listen`), each with its argv, extra environment, log file, Zenoh configuration file
and security files (mutual TLS, access control, signed bundles: docs/security.md). Everything
that starts a mission (the main job, `explorer serve`, bench/live.py, bench/scale.py, the
multi-process tests) builds its commands here and starts them with `Process.start` on an
`explorer.supervisor.Supervisor`.

Building a `Mission` and its processes does no I/O: `Security.make` runs make-certs and
`Process.start` starts the process.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from explorer.supervisor import Supervisor
from explorer.transport import local_endpoint

ROOT = Path(__file__).resolve().parents[1]
MAKE_CERTS = ROOT / "deploy" / "tls" / "make-certs"
EXPLORER_ZENOH = ROOT / "deploy" / "zenoh" / "explorer.json5"  # the committed two-machine configurations
INSPECTOR_ZENOH = ROOT / "deploy" / "zenoh" / "inspector.json5"
NODES = ("handover", "map", "perceive")  # the Explorer's processes, in start order: the router first


@dataclass(frozen=True)
class Process:
    """One OS process of a mission, as `Supervisor.start` takes it. `argv`: the command after
    `prefix` (a wrapper such as `nice -n 10` or `ip netns exec NS`); `env`: variables set over
    the inherited environment; `log`: stdout and stderr (None: inherited); `cwd`: None, this
    process's own."""

    name: str
    argv: tuple[str, ...]
    log: Path | None = None
    env: Mapping[str, str] = field(default_factory=dict)
    cwd: Path | None = None
    max_restarts: int = 0
    prefix: tuple[str, ...] = ()

    @property
    def cmd(self) -> list[str]:
        return [*self.prefix, *self.argv]

    def wrapped(self, *prefix: str) -> Process:
        """The same process run under `prefix` (outermost first)."""
        return replace(self, prefix=(*prefix, *self.prefix))

    def start(self, supervisor: Supervisor) -> subprocess.Popen:
        if self.log is not None:
            self.log.parent.mkdir(parents=True, exist_ok=True)
        return supervisor.start(
            self.name, self.cmd, log=self.log, max_restarts=self.max_restarts, cwd=self.cwd, env=dict(self.env)
        )


@dataclass(frozen=True)
class Security:
    """A secured mission's files, as deploy/tls/make-certs writes them into `folder`: the
    mission CA `ca.crt`, `<name>.crt`/`<name>.key` per identity (the certificate's common name
    is the identity the router's access control sees) and the Explorer's bundle-signing key
    `bundle-signing.key` (its public half `.pub` goes to every Inspector). `signed`: the
    Explorer signs its bundles and Inspectors accept only those (False: a partial setup, which
    its processes refuse at start unless the mission's `profile` is "lab",
    explorer/security_profile.py); `name_explorer`: an Inspector also refuses a bundle that
    names another Explorer than `explorer_id`."""

    folder: Path
    explorer_id: str = "explorer-1"
    inspector_ids: tuple[str, ...] = ("inspector-1",)
    signed: bool = True
    name_explorer: bool = True

    @classmethod
    def make(cls, folder: Path, explorer_id: str = "explorer-1", inspector_ids: Iterable[str] = ("inspector-1",)):
        """Make the identities and the signing key in `folder` (an existing CA there is reused).
        Raises RuntimeError with make-certs' error output if it fails."""
        folder = Path(folder).resolve()
        inspectors = tuple(inspector_ids)
        made = subprocess.run(
            [
                str(MAKE_CERTS),
                str(folder),
                "--explorer",
                explorer_id,
                *(a for i in inspectors for a in ("--inspector", i)),
            ],
            capture_output=True,
            text=True,
        )
        if made.returncode != 0:
            raise RuntimeError(f"deploy/tls/make-certs failed ({made.returncode}):\n{made.stderr[-2000:]}")
        return cls(folder, explorer_id, inspectors)

    @classmethod
    def of_nodes(cls, nodes, explorer_id: str) -> Security | None:
        """The files a secured `config.NodesConfig` names (its TLS files in one make-certs
        folder), or None when it is not secured."""
        if nodes.tls_root_ca is None:
            return None
        folder = Path(nodes.tls_root_ca).parent
        return cls(folder, explorer_id, tuple(nodes.inspector_identities), signed=nodes.signing_key is not None)

    @property
    def root_ca(self) -> Path:
        return self.folder / "ca.crt"

    def certificate(self, name: str) -> Path:
        return self.folder / f"{name}.crt"

    def private_key(self, name: str) -> Path:
        return self.folder / f"{name}.key"

    @property
    def signing_key(self) -> Path:
        return self.folder / "bundle-signing.key"

    def nodes_settings(self) -> dict[str, Any]:
        """The Explorer's `nodes` config fields for these files (config.NodesConfig)."""
        settings: dict[str, Any] = {
            "tls_root_ca": self.root_ca,
            "tls_certificate": self.certificate(self.explorer_id),
            "tls_private_key": self.private_key(self.explorer_id),
            "access_control": True,
            "explorer_identities": [self.explorer_id],
            "inspector_identities": list(self.inspector_ids),
        }
        if self.signed:
            settings["signing_key"] = self.signing_key
        return settings

    def explorer_overrides(self) -> list[str]:
        """`nodes_settings` as `--set` items."""
        out = []
        for key, value in self.nodes_settings().items():
            if isinstance(value, list):
                value = "[" + ",".join(value) + "]"
            elif isinstance(value, bool):
                value = str(value).lower()
            out.append(f"nodes.{key}={value}")
        return out

    def inspector_args(self, inspector_id: str) -> list[str]:
        """`inspector listen` options for the Inspector `inspector_id`."""
        args = [
            "--tls-ca",
            str(self.root_ca),
            "--tls-cert",
            str(self.certificate(inspector_id)),
            "--tls-key",
            str(self.private_key(inspector_id)),
        ]
        if self.signed:
            args += ["--explorer-key", str(self.signing_key.with_suffix(".pub"))]
            if self.name_explorer:
                args += ["--explorer-id", self.explorer_id]
        return args


def _sets(items: Iterable[str]) -> list[str]:
    return [a for item in items for a in ("--set", item)]


@dataclass(frozen=True)
class Mission:
    """One mission on one machine. `endpoint`: the Explorer's router (the handover node listens
    on it, every other process connects to it); `state`: the Explorer's state folder;
    `config_file` and `overrides`: the YAML config and `--set` items of every Explorer process
    (`explorer_zenoh`: the Zenoh file they start from, as `nodes.zenoh_config`); `security`:
    mutual TLS, access control and signed bundles for every process; `profile`: the security
    profile every process is started under, `--secure` or `--insecure` (lab) on its command line
    (None: neither, the process infers it: explorer/security_profile.py); `logs`: a process's log
    is `logs/<name>.log` (None: inherited); `env`: variables set for every process; `cwd`: where
    they run (None: here; relative paths above are then read from here)."""

    mission_id: str
    endpoint: str
    state: Path
    config_file: Path | None = None
    overrides: tuple[str, ...] = ()
    explorer_zenoh: Path | None = None
    security: Security | None = None
    profile: Literal["secure", "lab"] | None = None
    logs: Path | None = None
    env: Mapping[str, str] = field(default_factory=dict)
    cwd: Path | None = None
    python: str = sys.executable

    @classmethod
    def of_config(cls, config, config_file: Path | None = None, overrides: Iterable[str] = (), **kwargs) -> Mission:
        """The mission a loaded `config.MissionConfig` runs (as `explorer serve` was given it:
        `config_file` and `overrides` are handed on to its nodes unchanged)."""
        nodes = config.nodes
        return cls(config.mission_id, nodes.endpoint, Path(nodes.state_dir), config_file, tuple(overrides), **kwargs)

    def profile_args(self) -> list[str]:
        """`--secure`, `--insecure` or nothing, as `profile` says."""
        return {"secure": ["--secure"], "lab": ["--insecure"], None: []}[self.profile]

    def _process(self, name: str, argv: list[str], **kwargs) -> Process:
        log = self.logs / f"{name}.log" if self.logs is not None else None
        return Process(name, tuple(argv), log=log, env=dict(self.env), cwd=self.cwd, **kwargs)

    def explorer_args(self) -> list[str]:
        """The options every Explorer process takes: endpoint, state, mission, config, sets."""
        args = ["--endpoint", self.endpoint, "--state", str(self.state), "--mission", self.mission_id]
        if self.config_file is not None:
            args += ["--config", str(self.config_file)]
        sets = list(self.overrides)
        if self.explorer_zenoh is not None:
            sets.append(f"nodes.zenoh_config={self.explorer_zenoh}")
        if self.security is not None:
            sets += self.security.explorer_overrides()
        return args + self.profile_args() + _sets(sets)

    def node(
        self,
        node: str,
        *extra: str,
        recording: Path | None = None,
        rate: float | None = None,
        max_restarts: int = 0,
        name: str | None = None,
    ) -> Process:
        """`explorer node NODE`; perceive replays `recording` at `rate` (or give `--live` ... in
        `extra`, which goes last)."""
        argv = [self.python, "-m", "explorer", "node", node, *self.explorer_args()]
        if recording is not None:
            argv += ["--input", str(recording)]
        if rate is not None:
            argv += ["--rate", str(rate)]
        return self._process(name or node, [*argv, *extra], max_restarts=max_restarts)

    def nodes(self, recording: Path, rate: float, max_restarts: int = 0) -> list[Process]:
        """The Explorer's three processes in start order (`NODES`), perceive replaying `recording`."""
        return [
            self.node(
                n,
                recording=recording if n == "perceive" else None,
                rate=rate if n == "perceive" else None,
                max_restarts=max_restarts,
            )
            for n in NODES
        ]

    def serve(
        self,
        recording: Path,
        rate: float,
        exit_when_acked: str | None = None,
        timeout_s: float | None = None,
        name: str = "serve",
    ) -> Process:
        """`explorer serve`: the three nodes under serve's own supervisor; `exit_when_acked`: an
        Inspector id, ids separated by commas, or `all`."""
        argv = [self.python, "-m", "explorer", "serve", "--input", str(recording), "--rate", repr(rate)]
        argv += self.explorer_args()
        if exit_when_acked is not None:
            argv += ["--exit-when-acked", exit_when_acked]
        if timeout_s is not None:
            argv += ["--timeout", repr(timeout_s)]
        return self._process(name, argv)

    def inspector(
        self,
        out: Path,
        inspector_id: str | None = None,
        *extra: str,
        eta_m: float | None = None,
        zenoh_config: Path | None = None,
        overrides: Iterable[str] = (),
        exit_after_version: int | None = None,
        name: str | None = None,
        connect: str | None = None,
    ) -> Process:
        """`inspector listen` into `out` as `inspector_id` (None: the CLI's default,
        inspector-1), connecting to the Explorer's router (on this machine: a listener on every
        interface is dialled on loopback), or to `connect` (a breadcrumb relay's endpoint,
        docs/relay.md). `extra` goes last."""
        endpoint = connect if connect is not None else local_endpoint(self.endpoint)
        argv = [self.python, "-m", "inspector_stub", "listen", "--connect", endpoint]
        argv += ["--mission", self.mission_id, "--out", str(out)]
        if inspector_id is not None:
            argv += ["--id", inspector_id]
        if eta_m is not None:
            argv += ["--eta", repr(eta_m)]
        if zenoh_config is not None:
            argv += ["--zenoh-config", str(zenoh_config)]
        if self.security is not None:
            argv += self.security.inspector_args(inspector_id or "inspector-1")
        argv += self.profile_args()
        if exit_after_version is not None:
            argv += ["--exit-after-version", str(exit_after_version)]
        argv += _sets(overrides)
        return self._process(name or "inspector", [*argv, *extra])


def commands_text(processes: Iterable[Process]) -> str:
    """One line per process, its full command (what a run folder's logs/commands.txt holds)."""
    return "".join(" ".join(p.cmd) + "\n" for p in processes)
