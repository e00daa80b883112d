"""A request / reply over a Zenoh query: the first decodable answer of a server's queryable."""

from __future__ import annotations

from typing import TypeVar

import zenoh

from teleproto.messages import Message, ProtocolError

M = TypeVar("M", bound=Message)


def first_reply(session: zenoh.Session, key: str, request: Message, reply_type: type[M],
                timeout_s: float) -> M | None:
    """Send `request` as a query on `key`; the first reply that decodes as `reply_type`, or None when none came
    within `timeout_s` (error replies and undecodable ones are skipped)."""
    for reply in session.get(key, payload=request.encode(), timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            return reply_type.decode(reply.ok.payload.to_bytes())
        except ProtocolError:
            continue
    return None
