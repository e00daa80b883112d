"""The multi-machine topology on loopback: `teleclient` -> `teleserver router` -> server, every node a Zenoh client
of the router (the commands of docs/deployment.md), with the server, then the router, restarted mid-run.

No fixed sleeps: the tests wait for set-points (counted in ticks), for the scripted hand's motion, and show "nothing
on the wire" while the client's heartbeats keep arriving through the router."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from teleproto.messages import Heartbeat
from teleserver.control.arbitration import ArbiterConfig
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleproto.session import TransportConfig, open_session

from test_security_e2e import RouterProcess
from test_teleop_e2e import SPAWN_WAIT_S, Recorder, free_port, wait_for

pytestmark = pytest.mark.realtime


def _server(router: str) -> TeleServer:
    cfg = ServerConfig(transport=TransportConfig(mode="client", connect=(router,)), publish_cameras=False,
                       arbiter=ArbiterConfig(silence_timeout_s=1.0), sim=SimDriverConfig(mode="realtime", cameras=()))
    return TeleServer(cfg, SimDriver(cfg.sim))


def _follows(server: TeleServer, rec: Recorder, client_id: str) -> None:
    """The scripted operator is in control of `server` and the set-point moves with it."""
    wait_for(lambda: server.arbiter.state[:2] == ("operator", client_id), SPAWN_WAIT_S, f"{client_id} to engage")
    t0 = rec.last_tick()
    rec.wait_ticks(60, after=t0, source="operator")  # set-points keep coming through the router

    def moved():
        pos = np.array([m.flange_position for m in rec.after_tick(t0) if m.source == "operator"])
        return len(pos) > 1 and np.ptp(pos, axis=0).max() > 0.005

    wait_for(moved, what="the scripted hand moving the twin")


class Beats:
    """A client's heartbeats, as the observer receives them through the router."""

    def __init__(self, session, keys, client_id: str) -> None:
        self.n = 0
        self._sub = session.declare_subscriber(keys.heartbeat(client_id), self._on)

    def _on(self, sample) -> None:
        Heartbeat.decode(sample.payload.to_bytes())
        self.n += 1

    def wait(self, k: int) -> None:
        n = self.n
        wait_for(lambda: self.n >= n + k, what=f"{k} more heartbeats through the router")

    def close(self) -> None:
        self._sub.undeclare()


class Topology:
    """A router on a fresh loopback port, a `teleclient` subprocess and an observer session, all Zenoh clients of
    it; `close()` returns the client's output."""

    def __init__(self, client_id: str) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router = RouterProcess("--listen", self.endpoint)
        self.client = subprocess.Popen([sys.executable, "-m", "clients.teleclient", "--mode", "client", "--connect",
                                        self.endpoint, "--client-id", client_id, "--quiet"],
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.observer = open_session(TransportConfig(mode="client", connect=(self.endpoint,)))

    def close(self) -> str:
        self.observer.close()
        self.client.terminate()
        out = self.client.communicate(timeout=10)[0]
        self.router.stop()
        return out


def test_client_router_server_with_the_server_restarted_mid_run():
    top = Topology("op-remote")
    try:
        first = _server(top.endpoint)
        rec = Recorder(top.observer, first.keys)
        beats = Beats(top.observer, first.keys, "op-remote")
        with ServerThread(first):
            _follows(first, rec, "op-remote")
        # The server is gone (a crash, a deploy): nothing on the wire; the client and the router keep running
        # (its heartbeats keep coming through the router).
        beats.wait(5)
        n = len(rec.setpoints)
        beats.wait(5)
        assert len(rec.setpoints) == n and top.client.poll() is None
        beats.close()
        second = _server(top.endpoint)  # a fresh server (new process state), same router
        with ServerThread(second):
            _follows(second, rec, "op-remote")  # the client engages again by itself and drives the new server
        rec.close()
    finally:
        out = top.close()
    assert "engage -> ok" in out


def test_the_router_restarted_mid_run_gives_control_back_to_the_operator():
    """The router restarts (a deploy, a crash) while the operator drives: every liveliness token vanishes at once,
    the server holds; when the new router is up, every node reconnects by itself and the operator drives again
    without being restarted (the vanished holder gave up control, so its client engaged again)."""
    top = Topology("op-r")
    try:
        server = _server(top.endpoint)
        with ServerThread(server):
            rec = Recorder(top.observer, server.keys)
            _follows(server, rec, "op-r")
            top.router.stop()
            wait_for(lambda: server.arbiter.state[0] == "hold", what="hold once the router is gone")
            assert "op-r" in server.arbiter.state[2]
            top.router = RouterProcess("--listen", top.endpoint)  # same endpoint: everyone reconnects by themselves
            _follows(server, rec, "op-r")
            reasons = [c.reason for c in server.arbiter.changes]
            assert sum("op-r engaged" in r for r in reasons) >= 2, reasons
            rec.close()
    finally:
        out = top.close()
    assert out.count("engage -> ok") >= 2, out
