"""Zenoh at the edge: sessions and their configuration, nothing about streams.

Every process opens its own session with `open_session(...)`. Shared memory is off by default:
between two machines it does nothing, and on one host it would hide what crosses the link.
With `TlsFiles` every link is TLS with mutual authentication; `access_control` takes the
router's ACL (`explorer.acl.handover_acl`, docs/security.md). What travels on a session (keys,
QoS, identities) is the channel table's, `explorer.channels`; this module imports none of it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from schema.limits import MAX_MESSAGE_BYTES
from schema.signing import check_private_file

Mode = Literal["peer", "client", "router"]


@dataclass(frozen=True)
class TlsFiles:
    """One identity's PEM files, as deploy/tls/make-certs writes them: the mission CA that
    every certificate must chain to, this process's certificate and its private key."""

    root_ca: Path
    certificate: Path
    private_key: Path

    @classmethod
    def of(cls, nodes) -> TlsFiles | None:
        """The identity a `config.NodesConfig` names (its tls_* files), or None without TLS.
        Here, not in the config: the config is read by every layer and imports no transport."""
        if nodes.tls_root_ca is None:
            return None
        return cls(nodes.tls_root_ca, nodes.tls_certificate, nodes.tls_private_key)

    def check(self) -> None:
        for name in ("root_ca", "certificate", "private_key"):
            path = Path(getattr(self, name))
            if not path.is_file():
                raise FileNotFoundError(
                    f"TLS {name.replace('_', ' ')} {path} does not exist (make it with deploy/tls/make-certs)"
                )
        check_private_file(self.private_key)

    def common_name(self) -> str:
        """The certificate's subject common name: the identity the access control sees."""
        from cryptography import x509

        cert = x509.load_pem_x509_certificate(Path(self.certificate).read_bytes())
        names = cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)
        if not names:
            raise ValueError(f"{self.certificate} has no common name: the access control could not identify it")
        return str(names[0].value)


def local_endpoint(endpoint: str) -> str:
    """Where a process on the router's own machine connects: a listener on every interface
    (0.0.0.0, [::]) is reached on loopback, which the Explorer's certificate names."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if host in ("0.0.0.0", "[::]"):
        return f"{proto}/{'127.0.0.1' if host == '0.0.0.0' else '[::1]'}:{port}"
    return endpoint


# Zenoh's receive bound per message: the schema's ceiling plus room for Zenoh's own framing.
LINK_MAX_MESSAGE_BYTES = MAX_MESSAGE_BYTES + 1024 * 1024


def zenoh_config(
    mode: Mode = "peer",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    shared_memory: bool = False,
    multicast_scouting: bool = False,
    extra_json5: dict[str, Any] | None = None,
    tls: TlsFiles | None = None,
    access_control: dict[str, Any] | None = None,
    base: str | Path | None = None,
):
    """A `zenoh.Config` with the flags every Persephone process shares.

    `base`: a Zenoh JSON5 configuration file to start from (deploy/zenoh/explorer.json5 or
    inspector.json5): what it tunes and this function does not set (the link's lease and
    keep-alive, connect retry back-off, ...) applies; mode, endpoints, scouting, shared memory,
    timestamping, TLS and access control are then set from the arguments, so one file serves
    every process of a machine whatever its role.

    Multicast scouting is off unless asked for: in a mine the endpoints are known and explicit
    `connect`/`listen` keeps two robots from discovering unrelated sessions. With `tls`, every
    endpoint must be `tls/...`, only TLS links are admitted, both sides present a certificate
    of the mission CA (mTLS) and a connecting side checks the name it dialled against the
    listener's certificate. `access_control` is a Zenoh `access_control` section
    (`explorer.acl.handover_acl`); it needs `tls`, since it identifies peers by certificate."""
    import zenoh

    if access_control is not None and access_control.get("enabled") and tls is None:
        raise ValueError("access control identifies peers by TLS certificate: give tls too")
    if tls is not None:
        tls.check()
        plain = [e for e in (connect or []) + (listen or []) if not e.startswith("tls/")]
        if plain:
            raise ValueError(f"with TLS every endpoint must be tls/HOST:PORT, got {plain}")

    conf = zenoh.Config.from_file(str(base)) if base is not None else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(connect or []))
    conf.insert_json5("listen/endpoints", json.dumps(listen or []))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(shared_memory))
    # Advanced publishers' caches (late-joining Inspectors get the latest bundle) need timestamps.
    conf.insert_json5("timestamping/enabled", json.dumps(True))
    # Zenoh reassembles a message of up to this size before anything of ours sees it (its
    # default is 1 GiB): no legitimate message is larger than the schema's ceiling.
    conf.insert_json5("transport/link/rx/max_message_size", json.dumps(LINK_MAX_MESSAGE_BYTES))
    if tls is not None:
        files = {"root_ca_certificate": tls.root_ca}
        for side in ("listen", "connect"):  # the same identity whether this side listens or dials
            files[f"{side}_certificate"], files[f"{side}_private_key"] = tls.certificate, tls.private_key
        for key, path in files.items():
            conf.insert_json5(f"transport/link/tls/{key}", json.dumps(str(Path(path).resolve())))
        conf.insert_json5("transport/link/tls/enable_mtls", "true")
        conf.insert_json5("transport/link/tls/verify_name_on_connect", "true")
        # No plain-TCP fallback: a misconfigured endpoint fails instead of going out in clear.
        conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))
    if access_control is not None:
        conf.insert_json5("access_control", json.dumps(access_control))
    for key, value in (extra_json5 or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def open_session(**kwargs: Any):
    import zenoh

    return zenoh.open(zenoh_config(**kwargs))


def connect_retry(timeout_s: float | None = None, exit_on_failure: bool | None = None) -> dict[str, Any]:
    """`extra_json5` for a session that dials a router which may not be up yet (started later,
    restarting after a crash, across a link that is down): keep dialling for `timeout_s` seconds,
    None for ever. `exit_on_failure` (default: whether a `timeout_s` is given): `zenoh.open`
    fails once the time is up instead of opening a session that goes on trying in the back."""
    if exit_on_failure is None:
        exit_on_failure = timeout_s is not None
    return {
        "connect/exit_on_failure": exit_on_failure,
        "connect/timeout_ms": -1 if timeout_s is None else int(timeout_s * 1000),
    }


def init_log(default: str = "error") -> None:
    """Start Zenoh's own logging at `default` unless RUST_LOG says otherwise
    (RUST_LOG=zenoh_link_tls=warn shows refused TLS handshakes)."""
    import zenoh

    zenoh.init_log_from_env_or(default)
