"""Per-identity rate and size limits at the router: Zenoh's downsampling and low-pass (message size) interceptors,
so that a credentialed but misbehaving peer cannot flood the server or the robot's network.

Zenoh instantiates each interceptor per transport, i.e. per connected session, and a session belongs to one
authenticated identity: every limit below holds for each session on its own (an identity opening several
sessions gets each its own budget; `transport/unicast/max_sessions` bounds those). Downsampling keeps one clock
per rule: a message closer than 1/freq after the last one let through on that rule is dropped (no burst
allowance), so the rates are set well above what a well-behaved client sends (72-90 Hz hands, 15-50 Hz policy
chunks, 10 Hz heartbeats, requests on demand). Only what clients write is limited; the server's own streams
(set-points, state, cameras) are not.
"""

from __future__ import annotations

from dataclasses import dataclass

from teleserver.protocol.keys import Keys
from teleserver.protocol.messages import MAX_BYTES


@dataclass(frozen=True)
class RateLimits:
    """Per session (one identity each), ingress at the router. hand_hz / policy_hz / heartbeat_hz: the most
    messages per second let through on operator/hand/*, policy/action/*, heartbeat/*; request_hz: the most
    control / recorder / scene queries per second (all four together); max_bytes: the largest payload (plus
    attachment) any client-written key carries (the protocol's own limit for every non-camera message)."""

    hand_hz: float = 250.0
    policy_hz: float = 250.0
    heartbeat_hz: float = 50.0
    request_hz: float = 50.0
    max_bytes: int = MAX_BYTES

    def __post_init__(self) -> None:
        for name in ("hand_hz", "policy_hz", "heartbeat_hz", "request_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v <= 100_000):
                raise ValueError(f"{name} must be in (0, 100000] Hz, got {v!r}")
        if not (isinstance(self.max_bytes, int) and 256 <= self.max_bytes <= 1 << 24):
            raise ValueError(f"max_bytes must be an int in [256, {1 << 24}], got {self.max_bytes!r}")


def client_keys(keys: Keys) -> tuple[str, ...]:
    """Every key expression a client (not the server) writes."""
    return (keys.served(keys.operator_hand_any), keys.served(keys.policy_action_any), keys.heartbeat_any,
            keys.served(keys.control_any), keys.served(keys.recorder_any), keys.served(keys.scene_reset_any),
            keys.served(keys.scene_status_any))


def interceptors(limits: RateLimits, keys: Keys) -> dict:
    """The router config's `downsampling` and `low_pass_filter` sections (Zenoh 1.x)."""
    requests = [{"key_expr": keys.served(a), "freq": limits.request_hz}
                for a in (keys.control_any, keys.recorder_any, keys.scene_reset_any, keys.scene_status_any)]
    return {
        "downsampling": [
            {"id": "clients.streams", "flows": ["ingress"], "messages": ["put", "delete"],
             "rules": [{"key_expr": keys.served(keys.operator_hand_any), "freq": limits.hand_hz},
                       {"key_expr": keys.served(keys.policy_action_any), "freq": limits.policy_hz},
                       {"key_expr": keys.heartbeat_any, "freq": limits.heartbeat_hz}]},
            {"id": "clients.requests", "flows": ["ingress"], "messages": ["query"], "rules": requests},
        ],
        "low_pass_filter": [
            {"id": "clients.size", "flows": ["ingress"], "messages": ["put", "delete", "query"],
             "key_exprs": list(client_keys(keys)), "size_limit": limits.max_bytes},
        ],
    }
