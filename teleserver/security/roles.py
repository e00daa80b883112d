"""Who may do what on the wire: one role per identity, and each role's Zenoh access-control rules.

The router enforces these (default: deny). `ingress` rules cover what a node sends to the router, `egress` rules
what the router delivers to it. Everyone may read the robot's keys (subscribe, receive publications, see
declarations and liveliness); writes are per role:

| role     | may publish / declare                                   | may query                          |
|----------|---------------------------------------------------------|------------------------------------|
| operator | operator/hand, heartbeat/*, token alive/operator/*      | control/request, recorder/request, |
|          |                                                         | scene/reset, scene/status          |
| policy   | policy/action, heartbeat/*, token alive/policy/*        | scene/status                       |
| viewer   | heartbeat/viewer-*, token alive/viewer/*                | scene/status                       |
| recorder | token alive/recorder/*                                  | scene/status                       |
| server   | twin/setpoint, robot/state, glove/haptics, camera/*,    | answers control, recorder and      |
|          | server/status; queryables control, recorder, scene/*    | scene queries                      |

So only an operator identity moves the robot, sends control requests or resets the simulated scene, only a policy identity publishes
actions, and viewers and recorders only read (a viewer's HOLD button gets no answer). Heartbeats are limited to
operators and policies (and a viewer's own `viewer-<pid>` ids) because a heartbeat keeps a client "not silent" in
the arbiter.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from teleserver.protocol.keys import Keys, validate_name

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


def read_rules(keys: Keys) -> tuple[Rule, ...]:
    """What every role may do: subscribe to the robot's keys and receive what matches, see declarations."""
    return (
        Rule("read.subscribe", ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"),
             ("ingress",), (keys.all,)),
        Rule("read.receive", ("put", "declare_subscriber", "declare_queryable", "liveliness_token", "reply"),
             ("egress",), (keys.all,)),
    )


def role_rules(role: Role, keys: Keys) -> tuple[Rule, ...]:
    """The rules a role gets besides read_rules (ids are prefixed with the role)."""
    p = keys.prefix
    token = Rule(f"{role}.token", ("liveliness_token",), ("ingress",), (f"{p}/alive/{role}/*",))
    status = Rule(f"{role}.scene_status", ("query",), ("ingress",), (keys.scene_status,))  # a read, like the rest
    if role == "operator":
        return (
            Rule("operator.publish", ("put",), ("ingress",), (keys.operator_hand, keys.heartbeat_any)),
            Rule("operator.request", ("query",), ("ingress",),
                 (keys.control, keys.recorder, keys.scene_reset, keys.scene_status)),
            token,
        )
    if role == "policy":
        return (Rule("policy.publish", ("put",), ("ingress",), (keys.policy_action, keys.heartbeat_any)), status, token)
    if role == "viewer":  # its heartbeats only under its own naming (viewer-<pid>): it cannot keep an operator alive
        return (Rule("viewer.heartbeat", ("put",), ("ingress",), (f"{p}/heartbeat/viewer-$*",)), status, token)
    if role == "recorder":
        return (status, token)
    if role == "server":
        return (
            Rule("server.publish", ("put",), ("ingress",),
                 (keys.setpoint, keys.robot_state, keys.haptics, keys.camera_any, keys.status)),
            Rule("server.serve", ("declare_queryable", "reply"), ("ingress",),
                 (keys.control, keys.recorder, keys.scene_reset, keys.scene_status)),
            Rule("server.requests", ("query",), ("egress",),
                 (keys.control, keys.recorder, keys.scene_reset, keys.scene_status)),
        )
    raise ValueError(f"unknown role {role!r}; valid: {', '.join(ROLES)}")
