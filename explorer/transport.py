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
from schema.limits import MAX_MESSAGE_BYTES
from schema.messages import Message
from schema.signing import check_private_file

log = logging.getLogger(__name__)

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


# ACL message types (Zenoh 1.x access_control).
_ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]


def handover_acl(
    explorers: list[str], inspectors: list[str], relays: list[str] | tuple[str, ...] = ()
) -> dict[str, Any]:
    """The Explorer router's `access_control` section. Default deny. Certificate common names in
    `explorers` may do anything under `persephone/` (the Explorer's own nodes connect with its
    certificate). Each name in `inspectors` may read the handover (subscribe, query, receive)
    and put only its own ack (`handover/ack/<name>`) and presence (`alive/<name>/...`): no
    bundle, no chunk reply, no queryable, no ack in another Inspector's name. So an Inspector's
    id must be its certificate's common name. Any other peer, even with a certificate of the
    mission CA, gets nothing.

    Rules are from the router's side: `ingress` is what a peer sends it, `egress` what it
    forwards to a peer. Key chunks starting with `@` (the advanced publisher's cache and
    heartbeats under `.../@adv/...`) are verbatim: `**` does not cover them, so they are named.

    What an Inspector may receive, ask for, put and declare comes from the channel table
    (`explorer.channels`, each channel's `InspectorRights`). Each name in `relays` (breadcrumb
    relays, docs/relay.md) gets the table's `RelayRights`: it receives the handover, acks,
    presence and stats, re-publishes bundles, answers chunk queries and puts acks in any
    Inspector's name (forwarded bytes the Explorer checks against their key), and declares
    only its own presence token and stats queryable. The same rules serve a relay's own
    router, where the upstream router (the Explorer or another relay) and the downstream
    relays and Inspectors connect."""
    if not explorers:
        raise ValueError("access control needs at least one Explorer identity")
    from explorer.channels import inspector_own, inspector_scopes  # the table's Inspector rights

    ours = ["persephone/**", "persephone/**/@adv/**"]
    readable = inspector_scopes()
    rules: list[dict[str, Any]] = [
        {
            "id": "explorer",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": _ALL_MESSAGES,
            "key_exprs": ours,
        },
        # What an Inspector may receive: the handover, presence, stats answers.
        {
            "id": "inspector-receive",
            "permission": "allow",
            "flows": ["egress"],
            "messages": _ALL_MESSAGES,
            "key_exprs": readable,
        },
        # What it may ask for: declarations of interest and queries (answered only by the Explorer).
        {
            "id": "inspector-ask",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": readable,
        },
    ]
    subjects: list[dict[str, Any]] = [{"id": "explorers", "cert_common_names": list(explorers)}]
    policies: list[dict[str, Any]] = [{"id": "explorers", "rules": ["explorer"], "subjects": ["explorers"]}]
    for name in inspectors:
        Keys("m").ack(name)  # a common name must be a valid key chunk: it becomes one below
        own = inspector_own(name)
        rules.append(
            {
                "id": f"own-{name}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put"],
                "key_exprs": [own["put"]],
            }
        )
        rules.append(
            {
                "id": f"presence-{name}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["liveliness_token"],
                "key_exprs": [own["liveliness_token"]],
            }
        )
        subjects.append({"id": f"inspector {name}", "cert_common_names": [name]})
        policies.append(
            {
                "id": f"inspector {name}",
                "rules": ["inspector-receive", "inspector-ask", f"own-{name}", f"presence-{name}"],
                "subjects": [f"inspector {name}"],
            }
        )
    if relays:
        from explorer.channels import relay_own, relay_rules, relay_scopes

        rules.append(
            {
                "id": "relay-receive",
                "permission": "allow",
                "flows": ["egress"],
                "messages": _ALL_MESSAGES,
                "key_exprs": relay_scopes(),
            }
        )
        for name, messages, key_exprs in relay_rules():
            rules.append(
                {
                    "id": f"relay-{name}",
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": messages,
                    "key_exprs": key_exprs,
                }
            )
        table_rules = ["relay-receive"] + [f"relay-{name}" for name, _, _ in relay_rules()]
    for name in relays:
        Keys("m").alive(name, "relay")  # a common name must be a valid key chunk
        own = relay_own(name)
        rules.append(
            {
                "id": f"relay-own-{name}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["liveliness_token", "declare_queryable", "reply"],
                "key_exprs": [own["liveliness_token"], own["stats"]],
            }
        )
        subjects.append({"id": f"relay {name}", "cert_common_names": [name]})
        policies.append(
            {"id": f"relay {name}", "rules": [*table_rules, f"relay-own-{name}"], "subjects": [f"relay {name}"]}
        )
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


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

    def alive_inspectors(self) -> str:
        """Every Inspector's presence token (`alive/<inspector>/inspector`)."""
        return self._k("alive") + "/*/inspector"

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
                "node": self.node,
                "received": self.received,
                "sent": self.sent,
                "bytes_in": self.bytes_in,
                "bytes_out": self.bytes_out,
                "errors": dict(self.errors),
                "max_lag_s": self.max_lag_s,
            }


def decode_counted(
    payload: bytes, expected: type[Message] | None, stats: NodeStats, key: str | None = None
) -> codec.Decoded | None:
    """Decode one received payload; on any schema fault log it, count it under the error's
    type name and return None, so a hostile or broken message never stops the node.

    With `key` (the sample's key expression), the identities the payload claims must be the
    ones the key names (`claim_mismatch`, the checks of `IDENTITY_RULES`): a message that
    claims another identity is logged, counted under the check's reason and dropped too."""
    try:
        decoded = codec.decode(payload, expected_kind=expected)
    except SchemaError as exc:
        stats.count_error(type(exc).__name__)
        log.warning("%s: dropped a message: %s: %s", stats.node, type(exc).__name__, exc)
        return None
    if key is not None:
        mismatch = claim_mismatch(key, decoded)
        if mismatch is not None:
            stats.count_error(mismatch[0])
            log.warning("%s: dropped a message on %s: %s: %s", stats.node, key, *mismatch)
            return None
    lag = time.time() - decoded.envelope.stamp_ns * 1e-9
    stats.count_in(len(payload), lag_s=max(lag, 0.0))
    return decoded


# --- Identities in keys ------------------------------------------------------------------------
# The router's access control can only look at a key (and the certificate of who sends on it);
# what a payload says about its sender it cannot see. So every receiver compares the identity a
# key names with the identities its payload claims, and drops a message whose claims differ:
# an Inspector allowed to put on `handover/ack/inspector-1` must not be able to ack as
# inspector-3 by writing that name inside. IDENTITY_RULES is the list docs/security.md shows
# (`render_identity_table`; tests/test_identity_binding.py keeps the two equal and proves every
# listed check refuses a forged message).

ROBOT_DATA = ("cloud", "odom", "map", "scene_graph")


@dataclass(frozen=True)
class KeyIdentity:
    """What a Persephone key says about who is on it. `kind`: a key of IDENTITY_RULES;
    `robot`: the robot or Inspector the key names (None where it names none: bundle, chunk);
    `node`: the node of a stats or presence key, the content hash of a chunk key."""

    kind: str
    mission: str
    robot: str | None = None
    node: str | None = None


def parse_key(key_expr: str) -> KeyIdentity:
    """The one parser of the identities in a key (the inverse of `Keys`); ValueError for a
    key that is no Persephone key."""
    parts = str(key_expr).split("/")
    if len(parts) < 3 or parts[0] != "persephone" or not all(parts):
        raise ValueError(f"{key_expr!r} is not a persephone/<mission>/... key")
    mission, rest = parts[1], parts[2:]
    if rest[0] == "handover":
        if rest[1:] == ["bundle"]:
            return KeyIdentity("bundle", mission)
        if len(rest) == 3 and rest[1] == "ack":
            return KeyIdentity("ack", mission, robot=rest[2])
        if len(rest) == 3 and rest[1] == "chunk":
            return KeyIdentity("chunk", mission, node=rest[2])
    elif rest[0] == "alive" and len(rest) == 3:
        return KeyIdentity("alive", mission, robot=rest[1], node=rest[2])
    elif len(rest) == 3 and rest[1] == "stats":
        return KeyIdentity("stats", mission, robot=rest[0], node=rest[2])
    elif len(rest) == 2 and rest[1] in ROBOT_DATA:
        return KeyIdentity("robot_data", mission, robot=rest[0])
    elif len(rest) == 4 and rest[1] == "scans" and rest[3] in ("cloud", "odom"):
        return KeyIdentity("robot_data", mission, robot=rest[0], node=rest[2])
    raise ValueError(f"{key_expr!r}: not a key kind Persephone uses")


@dataclass(frozen=True)
class IdentityCheck:
    """One comparison a receiver makes: `claimed` (in the payload) must equal `proven` (what
    the key names, or what the signature covers); a mismatch is counted under `reason`."""

    reason: str
    proven: str
    claimed: str


@dataclass(frozen=True)
class KeyRule:
    kind: str
    key: str
    payload: str
    acl_proves: str
    checks: tuple[IdentityCheck, ...]
    receivers: str


_MISSION = IdentityCheck("mission_mismatch", "`<mission>`", "envelope `mission_id`")
IDENTITY_RULES: dict[str, KeyRule] = {
    rule.kind: rule
    for rule in (
        KeyRule(
            "ack",
            "persephone/<mission>/handover/ack/<inspector>",
            "`Ack`",
            "the sender's certificate CN is `<inspector>` (rule `own-<CN>`), or an Explorer identity",
            (
                _MISSION,
                IdentityCheck("sender_mismatch", "`<inspector>`", "envelope `sender`"),
                IdentityCheck("ack_name_mismatch", "`<inspector>`", "`Ack.inspector_id`"),
                IdentityCheck("ack_mission_mismatch", "`<mission>`", "`Ack.mission_id`"),
            ),
            "`HandoverService._on_ack` (handover node)",
        ),
        KeyRule(
            "robot_data",
            "persephone/<mission>/<robot>/{cloud,odom,map,scene_graph}, .../<robot>/scans/<seq>/{cloud,odom}",
            "`AugmentedCloud`, `Odometry`, `MapCloud`, `SceneGraph`",
            "an Explorer identity (Inspectors may put none of them)",
            (_MISSION, IdentityCheck("sender_mismatch", "`<robot>`", "envelope `sender`")),
            "map node `on_cloud`/`on_odom`/`on_archived`, handover node `on_map`/`on_graph`",
        ),
        KeyRule(
            "stats",
            "persephone/<mission>/<robot>/stats/<node>",
            "JSON stats reply",
            "an Explorer identity (Inspectors may not declare a queryable or reply)",
            (IdentityCheck("stats_name_mismatch", "`<robot>`, `<node>`", "the reply's `robot`, `node`"),),
            "`read_stats` (serve's monitor, the main job, perceive's linger)",
        ),
        KeyRule(
            "alive",
            "persephone/<mission>/alive/<robot>/<node>",
            "liveliness token (no payload)",
            "the declarer's CN is `<robot>` (rule `presence-<CN>`), or an Explorer identity",
            (),
            "`wait_for_node` asks for the exact key; the handover node's `InspectorPresence` takes the Inspector id from the key "
            "(`parse_key`): the key is the whole claim, the ACL proves it",
        ),
        KeyRule(
            "bundle",
            "persephone/<mission>/handover/bundle",
            "`SignedBundle` (a `HandoverBundle` when unsigned)",
            "an Explorer identity (the key names no robot: the signature binds the Explorer)",
            (
                IdentityCheck("mission_mismatch", "`<mission>`", "outer and inner envelope `mission_id`"),
                IdentityCheck("wrong_mission", "`<mission>`", "`HandoverBundle.mission_id`"),
                IdentityCheck("sender_mismatch", "signed inner envelope `sender`", "outer envelope `sender`"),
                IdentityCheck("explorer_id_mismatch", "signed inner envelope `sender`", "`HandoverBundle.explorer_id`"),
                IdentityCheck(
                    "signer_mismatch",
                    "the Explorer the signing key belongs to (`inspector listen --explorer-id`)",
                    "signed `explorer_id`",
                ),
            ),
            "`InspectorReceiver.open_bundle`",
        ),
        KeyRule(
            "chunk",
            "persephone/<mission>/handover/chunk/<hash>",
            "`MapChunk` reply",
            "an Explorer identity (Inspectors may not reply)",
            (
                IdentityCheck(
                    "chunk_hash_mismatch", "`<hash>` (named by the signed bundle)", "`MapChunk.content_hash`"
                ),
                IdentityCheck("chunk_sender_mismatch", "the verified bundle's `explorer_id`", "envelope `sender`"),
            ),
            "`InspectorReceiver._fetch`",
        ),
    )
}


def claim_mismatch(key_expr: str, decoded: codec.Decoded) -> tuple[str, str] | None:
    """(reason, detail) when `decoded`, received on `key_expr`, claims an identity other than
    the one the key names (the key-vs-payload checks of IDENTITY_RULES), else None."""
    try:
        key = parse_key(key_expr)
    except ValueError as exc:
        return "unknown_key", str(exc)
    env, msg = decoded.envelope, decoded.message
    if env.mission_id != key.mission:
        return "mission_mismatch", f"envelope mission {env.mission_id!r}, key mission {key.mission!r}"
    if key.kind in ("ack", "robot_data") and env.sender != key.robot:
        return "sender_mismatch", f"envelope sender {env.sender!r}, key names {key.robot!r}"
    if key.kind == "ack":
        if getattr(msg, "inspector_id", None) != key.robot:
            return (
                "ack_name_mismatch",
                f"ack in the name of {getattr(msg, 'inspector_id', None)!r} on {key.robot!r}'s key",
            )
        if getattr(msg, "mission_id", None) != key.mission:
            return (
                "ack_mission_mismatch",
                f"ack for mission {getattr(msg, 'mission_id', None)!r} on mission {key.mission!r}'s key",
            )
    return None


def read_stats(reply_sample, stats: NodeStats | None = None) -> dict[str, Any] | None:
    """A stats reply (`Keys.stats`) -> its counters, or None (logged, counted in `stats` when
    given) when it is not JSON or names another robot or node than its key."""
    key = str(reply_sample.key_expr)
    try:
        parsed = parse_key(key)
        body = json.loads(reply_sample.payload.to_bytes())
        if parsed.kind != "stats" or not isinstance(body, dict):
            raise ValueError(f"{key} is not a stats key or the reply is not a JSON object")
    except ValueError as exc:
        if stats is not None:
            stats.count_error("bad_stats_reply")
        log.warning("dropped a stats reply: %s", exc)
        return None
    if (body.get("robot"), body.get("node")) != (parsed.robot, parsed.node):
        if stats is not None:
            stats.count_error("stats_name_mismatch")
        log.warning("dropped a stats reply on %s: it names robot %r node %r", key, body.get("robot"), body.get("node"))
        return None
    return body


def render_identity_table() -> str:
    """The markdown table of docs/security.md section 'Identities in keys'."""
    lines = [
        "| key | payload | the router's ACL proves | the receiver checks (counted as) | receiver |",
        "|---|---|---|---|---|",
    ]
    for rule in IDENTITY_RULES.values():
        checks = (
            "; ".join(f"{c.claimed} = {c.proven} (`{c.reason}`)" for c in rule.checks)
            or "nothing in a payload to compare"
        )
        lines.append(f"| `{rule.key}` | {rule.payload} | {rule.acl_proves} | {checks} | {rule.receivers} |")
    return "\n".join(lines) + "\n"


SECURITY_DOC = Path(__file__).parents[1] / "docs" / "security.md"
TABLE_START, TABLE_END = (
    "<!-- identity-table:start (python -m explorer.transport) -->\n",
    "<!-- identity-table:end -->\n",
)


def security_doc_with_table(text: str) -> str:
    """docs/security.md's text with the identity table between its markers regenerated."""
    head, start, rest = text.partition(TABLE_START)
    _, end, tail = rest.partition(TABLE_END)
    if not start or not end:
        raise ValueError(f"{SECURITY_DOC} lacks the identity-table markers")
    return head + start + render_identity_table() + end + tail


if __name__ == "__main__":  # regenerate the table in docs/security.md
    SECURITY_DOC.write_text(security_doc_with_table(SECURITY_DOC.read_text()))
