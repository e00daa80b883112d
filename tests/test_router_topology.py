"""The multi-machine topology on loopback: `teleclient` -> `teleserver router` -> server, every node a Zenoh client
of the router (the commands of docs/deployment.md), with the server, then the router, restarted mid-run."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from teleserver.control.arbitration import ArbiterConfig
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleserver.transport.session import TransportConfig, open_session

from test_security_e2e import RouterProcess
from test_teleop_e2e import Recorder, free_port, wait_for

pytestmark = pytest.mark.realtime  # retried once on failure (tests/conftest.py)


def _server(router: str) -> TeleServer:
    cfg = ServerConfig(transport=TransportConfig(mode="client", connect=(router,)), publish_cameras=False,
                       arbiter=ArbiterConfig(silence_timeout_s=1.0), sim=SimDriverConfig(mode="realtime", cameras=()))
    return TeleServer(cfg, SimDriver(cfg.sim))


def _follows(server: TeleServer, rec: Recorder, client_id: str) -> None:
    """The scripted operator is in control of `server` and the set-point moves with it."""
    wait_for(lambda: server.arbiter.state[:2] == ("operator", client_id), 20, f"{client_id} to engage")
    t0 = time.monotonic()
    time.sleep(1.5)
    pos = np.array([m.flange_position for m in rec.setpoints_since(t0) if m.source == "operator"])
    assert len(pos) > 60, len(pos)  # set-points keep coming through the router
    assert np.ptp(pos, axis=0).max() > 0.005  # and the scripted hand moves the twin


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
        with ServerThread(first):
            _follows(first, rec, "op-remote")
        # The server is gone (a crash, a deploy): nothing on the wire; the client and the router keep running.
        time.sleep(0.5)
        t_gone = time.monotonic()
        time.sleep(0.5)
        assert not rec.setpoints_since(t_gone) and top.client.poll() is None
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
            wait_for(lambda: server.arbiter.state[0] == "hold", 10, "hold once the router is gone")
            assert "op-r" in server.arbiter.state[2]
            top.router = RouterProcess("--listen", top.endpoint)  # same endpoint: everyone reconnects by themselves
            _follows(server, rec, "op-r")
            reasons = [c.reason for c in server.arbiter.changes]
            assert sum("op-r engaged" in r for r in reasons) >= 2, reasons
            rec.close()
    finally:
        out = top.close()
    assert out.count("engage -> ok") >= 2, out
