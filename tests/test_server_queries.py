"""Every query key of the live server answers a bad payload with one reply and finalises the query (found from
outside: a bad record or scene request got its reply, then Zenoh's "Timeout" error after the client's whole
timeout, because the caught exception's traceback kept the query alive)."""

from __future__ import annotations

import socket

import pytest

from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleproto.messages import decode_any
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleproto.session import client_default, open_session, server_default


@pytest.fixture(scope="module")
def live():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = ServerConfig(transport=server_default(port), publish_cameras=False,
                       sim=SimDriverConfig(mode="realtime", cameras=()))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    with ServerThread(server):
        session = open_session(client_default(port))
        try:
            yield server, session
        finally:
            session.close()


@pytest.mark.parametrize("key", ["control", "recorder", "scene_status", "scene_reset"])
@pytest.mark.parametrize("payload", [b"\xc1", b"\x93\x01\x02\x03", b"", b"\x81\xa1v\x07"])
def test_a_bad_request_gets_one_reply_and_no_timeout(live, key, payload):
    server, session = live
    replies = list(session.get(getattr(server.keys, key)("fuzz-1"), payload=payload, timeout=10.0))
    ok = [r.ok for r in replies if r.ok is not None]
    errors = [r.err.payload.to_bytes() for r in replies if r.ok is None]
    assert errors == [] and len(ok) == 1, (errors, len(ok))  # a "Timeout" error would come after 10 s
    reply = decode_any(None, ok[0].payload.to_bytes())
    assert reply.ok is False and "invalid request" in reply.reason
