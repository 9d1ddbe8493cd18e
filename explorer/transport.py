"""Zenoh at the edge: one place for session flags, key expressions and safe decoding.

Every process opens its own session with `open_session(...)`. Shared memory is off by default:
between two machines it does nothing, and on one host it would hide what crosses the link.
Keys live under `persephone/<mission>/...` (docs/architecture.md lists them). With `TlsFiles`
every link is TLS with mutual authentication, and `handover_acl` is the router's access control
that ties what a peer may do to its certificate's common name (docs/security.md).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from schema import codec
from schema.errors import SchemaError
from schema.messages import Message

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]


@dataclass(frozen=True)
class TlsFiles:
    """One identity's PEM files, as deploy/tls/make-certs writes them: the mission CA that
    every certificate must chain to, this process's certificate and its private key."""

    root_ca: Path
    certificate: Path
    private_key: Path

    def check(self) -> None:
        for name in ("root_ca", "certificate", "private_key"):
            path = Path(getattr(self, name))
            if not path.is_file():
                raise FileNotFoundError(f"TLS {name.replace('_', ' ')} {path} does not exist (make it with deploy/tls/make-certs)")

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


# ACL message types (Zenoh 1.x access_control).
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def handover_acl(explorers: list[str], inspectors: list[str]) -> dict[str, Any]:
    """The Explorer router's `access_control` section. Default deny. Certificate common names in
    `explorers` may do anything under `persephone/` (the Explorer's own nodes connect with its
    certificate). Each name in `inspectors` may read the handover (subscribe, query, receive)
    and put only its own ack (`handover/ack/<name>`) and presence (`alive/<name>/...`): no
    bundle, no chunk reply, no queryable, no ack in another Inspector's name. So an Inspector's
    id must be its certificate's common name. Any other peer, even with a certificate of the
    mission CA, gets nothing.

    Rules are from the router's side: `ingress` is what a peer sends it, `egress` what it
    forwards to a peer. Key chunks starting with `@` (the advanced publisher's cache and
    heartbeats under `.../@adv/...`) are verbatim: `**` does not cover them, so they are named."""
    if not explorers:
        raise ValueError("access control needs at least one Explorer identity")
    ours = ["persephone/**", "persephone/**/@adv/**"]
    readable = ["persephone/*/handover/**", "persephone/*/handover/**/@adv/**", "persephone/*/alive/**", "persephone/*/*/stats/*"]
    rules: list[dict[str, Any]] = [
        {"id": "explorer", "permission": "allow", "flows": ["ingress", "egress"], "messages": _ALL_MESSAGES, "key_exprs": ours},
        # What an Inspector may receive: the handover, presence, stats answers.
        {"id": "inspector-receive", "permission": "allow", "flows": ["egress"], "messages": _ALL_MESSAGES, "key_exprs": readable},
        # What it may ask for: declarations of interest and queries (answered only by the Explorer).
        {"id": "inspector-ask", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"], "key_exprs": readable},
    ]
    subjects: list[dict[str, Any]] = [{"id": "explorers", "cert_common_names": list(explorers)}]
    policies: list[dict[str, Any]] = [{"id": "explorers", "rules": ["explorer"], "subjects": ["explorers"]}]
    for name in inspectors:
        Keys("m").ack(name)  # a common name must be a valid key chunk: it becomes one below
        rules.append({"id": f"own-{name}", "permission": "allow", "flows": ["ingress"], "messages": ["put"], "key_exprs": [f"persephone/*/handover/ack/{name}"]})
        rules.append({"id": f"presence-{name}", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"], "key_exprs": [f"persephone/*/alive/{name}/**"]})
        subjects.append({"id": f"inspector {name}", "cert_common_names": [name]})
        policies.append({"id": f"inspector {name}", "rules": ["inspector-receive", "inspector-ask", f"own-{name}", f"presence-{name}"], "subjects": [f"inspector {name}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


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
    (`handover_acl`); it needs `tls`, since it identifies peers by certificate."""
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


@dataclass(frozen=True)
class Keys:
    """Key expressions of one mission."""

    mission: str

    def _k(self, *parts: str) -> str:
        for p in parts:
            if not p or any(c in p for c in "/*$?#"):
                raise ValueError(f"key part {p!r} must be non-empty and free of / * $ ? #")
        return "/".join(("persephone", self.mission, *parts))

    def cloud(self, robot: str) -> str:
        return self._k(robot, "cloud")

    def odometry(self, robot: str) -> str:
        return self._k(robot, "odom")

    def scan_archive(self, robot: str, seq: int | None = None) -> str:
        """Perceive's archived scan `seq` (`.../<seq>/cloud` and `/odom`), all of them for None."""
        return self._k(robot, "scans") + ("/*" if seq is None else f"/{int(seq)}") + "/*"

    def map(self, robot: str) -> str:
        return self._k(robot, "map")

    def map_tiles(self, robot: str) -> str:
        """The map node's queryable: the current points of the tiles named in the query's
        payload (comma-separated `i_j_k`), or of every tile when it names none (`MapTiles`)."""
        return self._k(robot, "map", "tiles")

    def scene_graph(self, robot: str) -> str:
        return self._k(robot, "scene_graph")

    def bundle(self) -> str:
        return self._k("handover", "bundle")

    def chunk(self, content_hash: str) -> str:
        return self._k("handover", "chunk", content_hash)

    def chunks(self) -> str:
        return self._k("handover", "chunk") + "/*"

    def ack(self, inspector: str) -> str:
        return self._k("handover", "ack", inspector)

    def acks(self) -> str:
        return self._k("handover", "ack") + "/*"

    def stats(self, robot: str, node: str) -> str:
        return self._k(robot, "stats", node)

    def alive(self, robot: str, node: str) -> str:
        return self._k("alive", robot, node)

    def alive_all(self) -> str:
        return self._k("alive") + "/**"


@dataclass
class NodeStats:
    """Counters a node logs and serves on its stats key. Thread-safe: zenoh callbacks run on
    zenoh's threads."""

    node: str
    received: int = 0
    sent: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    max_lag_s: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def count_in(self, n_bytes: int, lag_s: float | None = None) -> None:
        with self._lock:
            self.received += 1
            self.bytes_in += n_bytes
            if lag_s is not None:
                self.max_lag_s = max(self.max_lag_s, lag_s)

    def count_out(self, n_bytes: int) -> None:
        with self._lock:
            self.sent += 1
            self.bytes_out += n_bytes

    def count_error(self, reason: str) -> None:
        with self._lock:
            self.errors[reason] = self.errors.get(reason, 0) + 1

    def as_dict(self) -> dict[str, Any]:
        with self._lock:
            return {
                "node": self.node, "received": self.received, "sent": self.sent, "bytes_in": self.bytes_in,
                "bytes_out": self.bytes_out, "errors": dict(self.errors), "max_lag_s": self.max_lag_s,
            }


def decode_counted(payload: bytes, expected: type[Message] | None, stats: NodeStats) -> codec.Decoded | None:
    """Decode one received payload; on any schema fault log it, count it under the error's
    type name and return None, so a hostile or broken message never stops the node."""
    try:
        decoded = codec.decode(payload, expected_kind=expected)
    except SchemaError as exc:
        stats.count_error(type(exc).__name__)
        log.warning("%s: dropped a message: %s: %s", stats.node, type(exc).__name__, exc)
        return None
    lag = time.time() - decoded.envelope.stamp_ns * 1e-9
    stats.count_in(len(payload), lag_s=max(lag, 0.0))
    return decoded
