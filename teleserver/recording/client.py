"""Asking a running server's recorder to start, stop or label an episode (any Zenoh session)."""

from __future__ import annotations

import zenoh

from teleproto.keys import Keys
from teleproto.messages import RecordReply, RecordRequest
from teleproto.query import first_reply


def request_record(session: zenoh.Session, keys: Keys, client_id: str, action: str, *, label: str | None = None,
                   operator_id: str = "", notes: str = "", task: str = "pick_place",
                   operator_group: str | None = None, haptics: str | None = None,
                   timeout_s: float = 5.0) -> RecordReply | None:
    """The server's reply, or None when no server answered within `timeout_s`. `haptics` "on" / "off" switches the
    glove feedback before the action; `operator_group` goes into a started episode's metadata."""
    req = RecordRequest(client_id=client_id, action=action, label=label, operator_id=operator_id, notes=notes,
                        task=task, operator_group=operator_group, haptics=haptics)
    return first_reply(session, keys.recorder(client_id), req, RecordReply, timeout_s)
