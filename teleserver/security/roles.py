"""Who may do what on the wire: one role per identity, and each identity's Zenoh access-control rules.

The router enforces these (default: deny). `ingress` rules cover what a node sends to the router, `egress` rules
what the router delivers to it. Everyone may read the robot's keys (subscribe, receive publications, see
declarations and liveliness); writes are per role, and every write that acts goes to a key naming the sender's
client id (protocol version 2), which must be one of the identity's own: its name `N` or `N-<anything>`
(`alice`, `alice-1`, `alice-viewer-4711`). So the router refuses impersonation before the server sees it:

| role     | may publish / declare (own ids `N`, `N-*` only)          | may query (own ids only)              |
|----------|----------------------------------------------------------|---------------------------------------|
| operator | operator/hand/N, heartbeat/N, token alive/operator/N     | control/request/N, recorder/request/N,|
|          |                                                          | scene/reset/N, scene/status/N         |
| policy   | policy/action/N, heartbeat/N, token alive/policy/N       | scene/status/N                        |
| viewer   | heartbeat/N, token alive/viewer/N                        | scene/status/N                        |
| recorder | token alive/recorder/N                                   | scene/status/N                        |
| server   | twin/setpoint, robot/state, glove/haptics, camera/*,     | answers control, recorder and         |
|          | server/status; queryables control/request/**, ...        | scene queries                         |

So only an operator identity moves the robot, sends control requests or resets the simulated scene, and only as
itself; only a policy identity publishes actions, and only as itself; viewers and recorders only read (a viewer's
HOLD button gets no answer: the viewer says it is read-only). Heartbeats are limited to each identity's own ids
because a heartbeat keeps a client "not silent" in the arbiter. The server checks on its side that a message's
key and payload name the same client id (the control core), so the key's id is the authenticated one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from teleproto.keys import Keys, validate_name

Role = Literal["operator", "policy", "viewer", "recorder", "server"]
ROLES: tuple[Role, ...] = ("operator", "policy", "viewer", "recorder", "server")
Flow = Literal["ingress", "egress"]
# Zenoh 1.x access-control message kinds.
MESSAGES = ("put", "delete", "declare_subscriber", "declare_queryable", "query", "reply", "liveliness_token",
            "liveliness_query", "declare_liveliness_subscriber")


@dataclass(frozen=True)
class Rule:
    """One Zenoh ACL rule (permission allow/deny on `messages` in `flows` for keys in `key_exprs`)."""

    id: str
    messages: tuple[str, ...]
    flows: tuple[Flow, ...]
    key_exprs: tuple[str, ...]
    permission: Literal["allow", "deny"] = "allow"

    def __post_init__(self) -> None:
        bad = [m for m in self.messages if m not in MESSAGES]
        if bad or not self.messages:
            raise ValueError(f"rule {self.id}: unknown message kinds {bad}; valid: {', '.join(MESSAGES)}")
        if not self.flows or any(f not in ("ingress", "egress") for f in self.flows):
            raise ValueError(f"rule {self.id}: flows must be ingress and/or egress, got {self.flows}")
        if not self.key_exprs:
            raise ValueError(f"rule {self.id}: key_exprs must not be empty")
        if self.permission not in ("allow", "deny"):
            raise ValueError(f"rule {self.id}: permission must be allow or deny")

    def to_json(self) -> dict:
        return {"id": self.id, "permission": self.permission, "flows": list(self.flows),
                "messages": list(self.messages), "key_exprs": list(self.key_exprs)}


@dataclass(frozen=True)
class Identity:
    """A deployment member: `name` is its certificate's common name and its username; `role` what it may do."""

    name: str
    role: Role

    def __post_init__(self) -> None:
        validate_name(self.name, "identity name")
        if self.role not in ROLES:
            raise ValueError(f"role of {self.name!r} must be one of {', '.join(ROLES)}, got {self.role!r}")


def own_ids(name: str) -> tuple[str, str]:
    """The key chunks an identity may name as its client id: its name, or its name and a dash and anything
    (`alice`, `alice-1`, `alice-viewer-4711`)."""
    validate_name(name, "identity name")
    return (name, f"{name}-$*")


def may_speak_as(name: str, client_id: str) -> bool:
    """True when identity `name` may use `client_id` (own_ids in Python)."""
    return client_id == name or client_id.startswith(f"{name}-")


def check_names(names: list[str]) -> None:
    """Identity names must be unique and none may be another's prefix followed by a dash (`alice` would then
    speak as `alice-bob`); raises ValueError naming the pair."""
    if len(set(names)) != len(names):
        raise ValueError(f"identity names must be unique, got {names}")
    for a in names:
        for b in names:
            if a != b and b.startswith(f"{a}-"):
                raise ValueError(f"identity {b!r} starts with {a!r} and a dash: {a!r} could then act as {b!r} "
                                 "(every identity may use the client ids <name> and <name>-*); rename one")


def _own(base: str, name: str) -> tuple[str, ...]:
    return tuple(f"{base}/{chunk}" for chunk in own_ids(name))


def read_rules(keys: Keys) -> tuple[Rule, ...]:
    """What every identity may do: subscribe to the robot's keys and receive what matches, see declarations."""
    return (
        Rule("read.subscribe", ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"),
             ("ingress",), (keys.all,)),
        Rule("read.receive", ("put", "declare_subscriber", "declare_queryable", "liveliness_token", "reply"),
             ("egress",), (keys.all,)),
    )


def identity_rules(ident: Identity, keys: Keys) -> tuple[Rule, ...]:
    """The rules an identity gets besides read_rules (ids are prefixed with its name): its role's writes, each
    only on the keys naming one of its own client ids (own_ids)."""
    p, n, role = keys.prefix, ident.name, ident.role
    base = lambda any_key: any_key.removesuffix("/*")  # noqa: E731  (`<base>/*` -> `<base>`)
    # Its role's presence token, and a viewer's (any identity may watch in the browser viewer, read-only or not).
    tokens = _own(f"{p}/alive/{role}", n) + (_own(f"{p}/alive/viewer", n) if role not in ("viewer", "server") else ())
    token = Rule(f"{n}.token", ("liveliness_token",), ("ingress",), tokens)
    beat = _own(base(keys.heartbeat_any), n)
    status = Rule(f"{n}.scene_status", ("query",), ("ingress",), _own(base(keys.scene_status_any), n))  # a read
    if role == "operator":
        return (
            Rule(f"{n}.publish", ("put",), ("ingress",), _own(base(keys.operator_hand_any), n) + beat),
            Rule(f"{n}.request", ("query",), ("ingress",),
                 tuple(k for a in (keys.control_any, keys.recorder_any, keys.scene_reset_any, keys.scene_status_any)
                       for k in _own(base(a), n))),
            token,
        )
    if role == "policy":
        return (Rule(f"{n}.publish", ("put",), ("ingress",), _own(base(keys.policy_action_any), n) + beat), status,
                token)
    if role == "viewer":  # heartbeats under its own ids only: it cannot keep an operator alive
        return (Rule(f"{n}.heartbeat", ("put",), ("ingress",), beat), status, token)
    if role == "recorder":
        return (status, token)
    if role == "server":
        served = tuple(keys.served(a) for a in (keys.control_any, keys.recorder_any, keys.scene_reset_any,
                                                 keys.scene_status_any))
        return (
            Rule(f"{n}.publish", ("put",), ("ingress",),
                 (keys.setpoint, keys.robot_state, keys.haptics, keys.camera_any, keys.status)),
            Rule(f"{n}.serve", ("declare_queryable", "reply"), ("ingress",), served),
            Rule(f"{n}.requests", ("query",), ("egress",), served),
        )
    raise ValueError(f"unknown role {role!r}; valid: {', '.join(ROLES)}")
