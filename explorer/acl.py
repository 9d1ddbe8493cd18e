"""The Explorer router's access control, generated from the channel table's rights.

Each row of `explorer.channels` says what a role other than an Explorer may do on it
(`channels.Rights`: receive, and the one key it may put or declare a token on). Here those rights
become the Zenoh `access_control` section, one policy per certificate common name
(docs/security.md). A new role (a relay, a live-input bridge) is rights on the rows plus its names here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from explorer.channels import CHANNELS, Keys
from schema import codec, messages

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
_ASK_MESSAGES = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
# A role's own keys, by ACL message: the rule's id prefix (`own-<CN>`, `presence-<CN>`).
_OWN_RULE = {"put": "own", "liveliness_token": "presence", "queryable": "answer"}
_OWN_MESSAGES = {"put": ["put"], "liveliness_token": ["liveliness_token"], "queryable": ["declare_queryable", "reply"]}


def receivable(role: str) -> list[str]:
    """What a certificate of `role` may receive and ask for, in table order: each channel's
    scope, and for an advanced publisher's channel the scope's `@adv/**` twin (its cache and
    heartbeats) right after it."""
    scopes: list[str] = []
    for ch in CHANNELS:
        rights = ch.rights_of(role)
        if rights is None or not rights.receive:
            continue
        wanted = [rights.scope] + ([rights.scope + "/@adv/**"] if ch.qos.cache is not None else [])
        scopes += [s for s in wanted if s not in scopes]
    return sorted(
        scopes, key=lambda s: scopes.index(s.removesuffix("/@adv/**")) + (0.5 if s.endswith("/@adv/**") else 0)
    )


def check_ros_keys(ros_keys: Sequence[str]) -> list[str]:
    """The live-input keys (`nodes.ros_keys`' values) as ACL key expressions, checked: each is a
    plain key (no wildcard, no `@` chunk, no empty chunk), outside `persephone/`, since a bridge
    may put on every one of them and a key under `persephone/` would let it put Explorer data."""
    keys: list[str] = []
    for key in ros_keys:
        chunks = str(key).split("/")
        if not all(chunks) or any(c in key for c in "*$?#") or any(c.startswith("@") for c in chunks):
            raise ValueError(f"live-input key {key!r}: a plain key (no wildcard, no @ chunk, no empty chunk)")
        if chunks[0] == "persephone":
            raise ValueError(f"live-input key {key!r} lies under persephone/: the bridge could put Explorer data there")
        keys.append(key) if key not in keys else None
    return keys


def own_keys(role: str, common_name: str, ros_keys: Sequence[str] = ()) -> dict[str, list[str]]:
    """The key expressions a certificate of `role` with this common name may put or declare a
    token on, by ACL message type, in table order. A right on `{ros_key}` gives one key per
    live-input key in `ros_keys`."""
    own: dict[str, list[str]] = {}
    for ch in CHANNELS:
        rights = ch.rights_of(role)
        if rights is None or rights.own is None:
            continue
        expanded = (
            [rights.own.format(cn=common_name, ros_key=k) for k in ros_keys]
            if "{ros_key}" in rights.own
            else [rights.own.format(cn=common_name)]
        )
        keys = own.setdefault(rights.own_message, [])
        keys.extend(k for k in expanded if k not in keys)
    return {message: keys for message, keys in own.items() if keys}


def explorer_own_keys(name: str) -> list[str]:
    """The key expressions an Explorer certificate with this common name may send anything on:
    its own name's keys (its nodes' data, stats and handover) with their `@adv` twins, and its
    presence tokens."""
    return [f"persephone/*/{name}/**", f"persephone/*/{name}/**/@adv/**", f"persephone/*/alive/{name}/**"]


def _hears(role: str, name: str, ros_keys: Sequence[str]) -> list[dict[str, Any]]:
    """The egress rule of `Rights.hears`: what the router may forward to this name on its own
    keys (a bridge's publishers hear of the subscribers they write to), one rule per name."""
    messages: list[str] = []
    keys: list[str] = []
    for ch in CHANNELS:
        rights = ch.rights_of(role)
        if rights is None or not rights.hears or rights.own is None:
            continue
        messages += [m for m in rights.hears if m not in messages]
        own = (
            [rights.own.format(cn=name, ros_key=k) for k in ros_keys]
            if "{ros_key}" in rights.own
            else [rights.own.format(cn=name)]
        )
        keys += [k for k in own if k not in keys]
    if not keys:
        return []
    return [
        {"id": f"hears-{name}", "permission": "allow", "flows": ["egress"], "messages": messages, "key_exprs": keys}
    ]


def _role(role: str, names: Sequence[str], ros_keys: Sequence[str] = ()) -> tuple[list[dict], list[dict], list[dict]]:
    """The rules, subjects and policies of every certificate of `role`."""
    readable = receivable(role)
    rules: list[dict[str, Any]] = (
        [
            # What it may receive (the router forwards it): the handover, presence, stats answers.
            {
                "id": f"{role}-receive",
                "permission": "allow",
                "flows": ["egress"],
                "messages": _ALL_MESSAGES,
                "key_exprs": readable,
            },
            # What it may ask for: declarations of interest and queries (answered only by the Explorer).
            {
                "id": f"{role}-ask",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": _ASK_MESSAGES,
                "key_exprs": readable,
            },
        ]
        if readable
        else []  # a role that receives nothing (a bridge) gets no rule with an empty key list
    )
    # What every name of the role may send in on a channel itself (`Rights.send`: a relay's
    # re-published bundles, chunk answers, forwarded acks), one rule per channel.
    sends = []
    for ch in CHANNELS:
        rights = ch.rights_of(role)
        if rights is not None and rights.send:
            sends.append(
                {
                    "id": f"{role}-send-{ch.name}",
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": list(rights.send),
                    "key_exprs": [rights.scope] + ([rights.scope + "/@adv/**"] if ch.qos.cache is not None else []),
                }
            )
    rules += sends
    asks = [f"{role}-receive", f"{role}-ask"] if readable else []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for name in names:
        Keys("m").ack("explorer", name)  # a common name must be a valid key chunk: it becomes one in its own keys
        own = [
            {
                "id": f"{_OWN_RULE[message]}-{name}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": _OWN_MESSAGES[message],
                "key_exprs": keys,
            }
            for message, keys in own_keys(role, name, ros_keys).items()
        ]
        hears = _hears(role, name, ros_keys)
        rules += own + hears
        subjects.append({"id": f"{role} {name}", "cert_common_names": [name]})
        policies.append(
            {
                "id": f"{role} {name}",
                "rules": [*asks, *(r["id"] for r in sends), *(r["id"] for r in own + hears)],
                "subjects": [f"{role} {name}"],
            }
        )
    return rules, subjects, policies


def handover_acl(
    explorers: list[str],
    inspectors: list[str],
    others: Mapping[str, Sequence[str]] | None = None,
    ros_keys: Sequence[str] = (),
) -> dict[str, Any]:
    """The Explorer router's `access_control` section. Default deny. Each certificate common
    name in `explorers` (the Explorer's own nodes connect with its certificate) may receive and
    ask for anything under `persephone/`, but (schema 1.5, a fleet: docs/fleet.md) put, reply,
    declare a queryable or a token only under its own name: `persephone/*/<name>/**` (its data,
    stats and handover: `<name>/handover/...`) and its presence `persephone/*/alive/<name>/**`,
    so one Explorer's certificate cannot publish a bundle, serve a chunk or answer in another's
    name. Each name in `inspectors` gets the rows' `inspector` rights: it may read the handover
    (subscribe, query, receive) and put only its own acks (`<explorer>/handover/ack/<name>`) and
    presence (`alive/<name>/...`): no bundle, no chunk reply, no queryable, no ack in another
    Inspector's name. So an Inspector's id must be its certificate's common name, and an
    Explorer's robot id its own. `others`: more roles' names (role -> common names), each
    getting the rows' rights of its role. Any other peer, even with a certificate of the mission
    CA, gets nothing.

    `ros_keys`: the live-input keys (`nodes.ros_keys`' values, outside `persephone/`): the
    Explorer's identities may do anything on them too (perceive subscribes), and each name of
    role `bridge` in `others` may put on them and do nothing else (the `ros_input` row's rights):
    it reads nothing, puts no Persephone key, declares no token or queryable.

    Rules are from the router's side: `ingress` is what a peer sends it, `egress` what it
    forwards to a peer. Key chunks starting with `@` (the advanced publisher's cache and
    heartbeats under `.../@adv/...`) are verbatim: `**` does not cover them, so they are named."""
    if not explorers:
        raise ValueError("access control needs at least one Explorer identity")
    live = check_ros_keys(ros_keys)
    if (others or {}).get("bridge") and not live:
        raise ValueError("bridge identities put on the live-input keys: give ros_keys (nodes.ros_keys)")
    everything = ["persephone/**", "persephone/**/@adv/**"]
    rules: list[dict[str, Any]] = [
        # What the router forwards to an Explorer, and what it may ask for, anywhere.
        {
            "id": "explorer-receive",
            "permission": "allow",
            "flows": ["egress"],
            "messages": _ALL_MESSAGES,
            "key_exprs": [*everything, *live],
        },
        {
            "id": "explorer-ask",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": _ASK_MESSAGES,
            "key_exprs": everything,
        },
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for name in dict.fromkeys(explorers):
        Keys("m").bundle(name)  # a common name must be a valid key chunk: its keys start with it
        rules.append(
            {
                "id": f"explorer-own-{name}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": _ALL_MESSAGES,
                "key_exprs": explorer_own_keys(name) + live,
            }
        )
        subjects.append({"id": f"explorer {name}", "cert_common_names": [name]})
        policies.append(
            {
                "id": f"explorer {name}",
                "rules": ["explorer-receive", "explorer-ask", f"explorer-own-{name}"],
                "subjects": [f"explorer {name}"],
            }
        )
    for role, names in {"inspector": inspectors, **(others or {})}.items():
        role_rules, role_subjects, role_policies = _role(role, names, live)
        rules, subjects, policies = rules + role_rules, subjects + role_subjects, policies + role_policies
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# What a query from outside the Explorer may carry: a chunk query names its chunk in its key and
# carries no payload.
QUERY_BYTES = 4096


def size_filters() -> list[dict[str, Any]]:
    """The Explorer router's Zenoh `low_pass_filter` section, from the rows' rights: a put on a
    key a role other than an Explorer may put on (an Inspector's ack) is dropped by Zenoh itself
    above the bound of the row's message kind (`codec.kind_bound`), and a query on a queryable such
    a role may ask above `QUERY_BYTES`, before any of it reaches a node or is copied into Python.
    The nodes' own bounded decoding still applies below it (issue 20: an admitted Inspector's
    oversized acks cost the router their copies into Python otherwise)."""
    by_name = {m.__name__: m for m in messages.MESSAGE_TYPES.values()}
    puts: dict[int, list[str]] = {}
    queries: list[str] = []
    for ch in CHANNELS:
        for rights in ch.rights:
            if "{ros_key}" in (rights.own or ""):
                continue  # ROS 2 CDR, no schema kind: perceive's decoder refuses what does not parse
            put_keys = [rights.own.replace("{cn}", "*")] if rights.own_message == "put" and rights.own else []
            put_keys += [rights.scope] if "put" in rights.send else []
            if put_keys:
                # the largest of the row's kinds ("`SignedBundle` (a `HandoverBundle` when unsigned)")
                kinds = [by_name[w.strip("`(),")] for w in ch.message.split() if w.strip("`(),") in by_name]
                keys = puts.setdefault(max(codec.kind_bound(m).max_bytes for m in kinds), [])
                keys.extend(k for k in put_keys if k not in keys)
            if ch.pattern == "queryable" and rights.receive and ch.key is not None:
                key = "persephone/*/" + "/".join("*" if seg.startswith("<") else seg for seg in ch.key.segments())
                if key not in queries:
                    queries.append(key)
    filters = [
        {"id": f"put-bound-{size}", "flows": ["ingress"], "messages": ["put"], "key_exprs": keys, "size_limit": size}
        for size, keys in sorted(puts.items())
    ]
    if queries:
        filters.append(
            {
                "id": "query-bound",
                "flows": ["ingress"],
                "messages": ["query"],
                "key_exprs": queries,
                "size_limit": QUERY_BYTES,
            }
        )
    return filters
