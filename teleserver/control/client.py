"""Asking a running server's arbiter for a change of control, and reading its status (any Zenoh session).

Used by `teleclient` (engage / disengage) and by `teleserver control` (hand control to the policy and take it back,
hold, release), so a terminal next to the operator can switch sources while the operator's client keeps running.
"""

from __future__ import annotations

import threading

import zenoh

from teleproto.keys import Keys
from teleproto.messages import ControlReply, ControlRequest, ProtocolError, ServerStatus
from teleproto.query import first_reply

# `teleserver control` verbs -> (ControlRequest action, source)
VERBS: dict[str, tuple[str, str | None]] = {
    "policy": ("set_source", "policy"),
    "operator": ("set_source", "operator"),
    "hold": ("hold", None),
    "release": ("release_hold", None),
    "disengage": ("disengage", None),
}


def request_control(session: zenoh.Session, keys: Keys, client_id: str, action: str, source: str | None = None,
                    operator_id: str = "", timeout_s: float = 2.0) -> ControlReply | None:
    """The server's reply, or None when no server answered within `timeout_s` (an undecodable reply is skipped)."""
    req = ControlRequest(client_id=client_id, operator_id=operator_id, action=action, source=source)
    return first_reply(session, keys.control(client_id), req, ControlReply, timeout_s)


def read_status(session: zenoh.Session, keys: Keys, timeout_s: float = 3.0) -> ServerStatus | None:
    """The next status the server publishes (1 Hz), or None within `timeout_s`."""
    got: list[ServerStatus] = []
    done = threading.Event()

    def on_status(sample: zenoh.Sample) -> None:
        try:
            got.append(ServerStatus.decode(sample.payload.to_bytes()))
            done.set()
        except ProtocolError:
            pass

    sub = session.declare_subscriber(keys.status, on_status)
    try:
        done.wait(timeout_s)
    finally:
        sub.undeclare()
    return got[0] if got else None
