"""Per-identity rate and size limits at the router: Zenoh's downsampling and low-pass (message size) interceptors,
so that a credentialed but misbehaving peer cannot flood the server or the robot's network.

Zenoh instantiates each interceptor per transport, i.e. per connected session, and a session belongs to one
authenticated identity: every limit below holds for each session on its own (an identity opening several
sessions gets each its own budget; `transport/unicast/max_sessions` bounds those). Downsampling keeps one clock
per rule: a message closer than 1/freq after the last one let through on that rule is dropped (no burst
allowance), so the rates are set well above what a well-behaved client sends (72-90 Hz hands, 15-50 Hz policy
chunks, 10 Hz heartbeats). Only what clients write is limited; the server's own streams (set-points, state,
cameras) are not.

Queries are size-limited but not downsampled: with Zenoh 1.10.2, once the downsampling interceptor has dropped
one query of a session, that session's later queries get no reply at all (measured: tests/test_security_e2e.py
would hang on the next control request), so a client that asked twice within the limit would lose control for
good. The server answers requests cheaply under its lock; their rate is bounded by what one session can send.
"""

from __future__ import annotations

from dataclasses import dataclass

from teleproto.keys import Keys
from teleproto.messages import MAX_BYTES


@dataclass(frozen=True)
class RateLimits:
    """Per session (one identity each), ingress at the router. hand_hz / policy_hz / heartbeat_hz: the most
    messages per second let through on operator/hand/*, policy/action/*, heartbeat/*; max_bytes: the largest
    payload (plus attachment) any client-written key carries, queries included (the protocol's own limit for
    every non-camera message)."""

    hand_hz: float = 250.0
    policy_hz: float = 250.0
    heartbeat_hz: float = 50.0
    max_bytes: int = MAX_BYTES

    def __post_init__(self) -> None:
        for name in ("hand_hz", "policy_hz", "heartbeat_hz"):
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
    return {
        "downsampling": [
            {"id": "clients.streams", "flows": ["ingress"], "messages": ["put", "delete"],
             "rules": [{"key_expr": keys.served(keys.operator_hand_any), "freq": limits.hand_hz},
                       {"key_expr": keys.served(keys.policy_action_any), "freq": limits.policy_hz},
                       {"key_expr": keys.heartbeat_any, "freq": limits.heartbeat_hz}]},
        ],
        "low_pass_filter": [
            {"id": "clients.size", "flows": ["ingress"], "messages": ["put", "delete", "query"],
             "key_exprs": list(client_keys(keys)), "size_limit": limits.max_bytes},
        ],
    }
