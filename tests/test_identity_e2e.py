"""Identity on the wire, on an unsecured loopback server (real Zenoh sessions): the issue's measurement was a valid
hand carrying the holder's client id, published from another session, moving the set-point 13 mm in one tick
(26 mm with a forged seq). With protocol version 2 such a hand comes on the impostor's own key (or a bare
version-1 key) and is dropped and counted; a version-1 client is told to upgrade in a reply it can read.

(What this cannot stop: without a router's access control the key itself is not authenticated, so an impostor
that publishes on the holder's own key is the holder. tests/test_security_e2e.py shows the router refusing that.)"""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
import zenoh

from teleproto.messages import ControlReply, ControlRequest, OperatorHand, RecordReply, RecordRequest

from test_teleop_e2e import P0, MovableSource, client, teleop, wait_following, wait_for

pytestmark = pytest.mark.realtime

BLOCK = zenoh.CongestionControl.BLOCK  # every forged message must arrive: the server must count each one


def _as_v1(payload: bytes) -> bytes:
    """A version-1 client's encoding of the same message (only `v` differs)."""
    return msgpack.packb(msgpack.unpackb(payload) | {"v": 1}, use_bin_type=True)


def test_an_impostor_with_the_holders_id_never_moves_the_set_point():
    with teleop() as (server, session, rec, port), client(port, MovableSource()):
        keys = server.keys
        wait_for(lambda: server.arbiter.state[1] == "operator-1", what="engage")
        wait_following(server)
        still = rec.wait_source("operator").flange_position.copy()
        tick0 = rec.last_tick()
        counted = lambda: server.status().counters.get("rejected.identity.operator_hand", 0)  # noqa: E731
        n0, sent = counted(), 0
        for i in range(60):  # a second of forged hands, 10 cm away and far ahead by seq (the pace of the stimulus)
            forged = OperatorHand(client_id="operator-1", operator_id="", engaged=True, frame="openxr",
                                  wrist_position=P0 + np.array([0.1, 0.0, 0.0]), wrist_quaternion=[0, 0, 0, 1],
                                  flexion=np.zeros(5), thumb_abduction=0.5, seq=10**9 + i).encode()
            for key in (keys.operator_hand("mallory"), "tele/xarm7/operator/hand"):
                session.put(key, forged, congestion_control=BLOCK)
                sent += 1
            time.sleep(1 / 60)
        wait_for(lambda: counted() - n0 >= sent, what="every forged hand counted")
        assert counted() - n0 == sent
        moved = [np.abs(m.flange_position - still).max() for m in rec.wait_ticks(30, after=tick0)]
        assert max(moved) < 1e-4, max(moved)  # the holder held still: so did the set-point
        assert server.arbiter.state[:2] == ("operator", "operator-1")


def test_forged_requests_are_refused_and_old_clients_are_told_to_upgrade():
    with teleop() as (server, session, rec, port), client(port, MovableSource()):
        keys = server.keys
        wait_for(lambda: server.arbiter.state[1] == "operator-1", what="engage")
        disengage = ControlRequest(client_id="operator-1", operator_id="", action="disengage")
        # A version-2 request claiming the holder's id from another key: refused, nothing changes.
        (r,) = [x for x in session.get(keys.control("mallory"), payload=disengage.encode(), timeout=2.0)
                if x.ok is not None]
        reply = ControlReply.decode(r.ok.payload.to_bytes())
        assert not reply.ok and "does not name" in reply.reason and str(r.ok.key_expr) == keys.control("mallory")
        assert server.arbiter.state[:2] == ("operator", "operator-1")
        # A wildcard key (it intersects every client's key, the holder's too) names nobody: refused as well.
        (r,) = [x for x in session.get("tele/xarm7/control/request/*", payload=disengage.encode(), timeout=2.0)
                if x.ok is not None]
        assert "does not name" in ControlReply.decode(r.ok.payload.to_bytes()).reason
        assert server.arbiter.state[:2] == ("operator", "operator-1")
        # A version-1 client (bare key, v = 1): a reply in version 1 that says to upgrade.
        (r,) = [x for x in session.get("tele/xarm7/control/request", payload=_as_v1(disengage.encode()),
                                       timeout=2.0) if x.ok is not None]
        old = msgpack.unpackb(r.ok.payload.to_bytes())
        assert old["v"] == 1 and old["ok"] is False and "upgrade the client" in old["reason"], old
        rec_req = RecordRequest(client_id="operator-1", action="status")
        (r,) = [x for x in session.get("tele/xarm7/recorder/request", payload=_as_v1(rec_req.encode()),
                                       timeout=2.0) if x.ok is not None]
        old = msgpack.unpackb(r.ok.payload.to_bytes())
        assert old["v"] == 1 and "upgrade the client" in old["reason"]
        # A version-2 record request on another client's key: refused as an identity mismatch.
        (r,) = [x for x in session.get(keys.recorder("mallory"), payload=rec_req.encode(), timeout=2.0)
                if x.ok is not None]
        assert "does not name" in RecordReply.decode(r.ok.payload.to_bytes()).reason
        c = server.status().counters
        assert c["rejected.identity.control"] == 2 and c["rejected.identity.record"] == 1
        assert c["rejected.control.VersionMismatch"] == 1 and c["rejected.record.VersionMismatch"] == 1
        assert server.arbiter.state[:2] == ("operator", "operator-1")
