"""The multi-machine topology on loopback: `teleclient` -> `teleserver router` -> server, every node a Zenoh client
of the router (the commands of docs/deployment.md), with the server, then the router, restarted mid-run."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np

from teleserver.control.arbitration import ArbiterConfig
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleserver.transport.session import TransportConfig, open_session

from test_security_e2e import RouterProcess
from test_teleop_e2e import Recorder, free_port, wait_for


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


def test_client_router_server_with_the_server_restarted_mid_run():
    port = free_port()
    router = RouterProcess("--listen", f"tcp/127.0.0.1:{port}")
    endpoint = f"tcp/127.0.0.1:{port}"
    client = subprocess.Popen([sys.executable, "-m", "clients.teleclient", "--mode", "client", "--connect", endpoint,
                               "--client-id", "op-remote", "--quiet"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    observer = open_session(TransportConfig(mode="client", connect=(endpoint,)))
    try:
        first = _server(endpoint)
        rec = Recorder(observer, first.keys)
        with ServerThread(first):
            _follows(first, rec, "op-remote")
        # The server is gone (a crash, a deploy): nothing on the wire; the client and the router keep running.
        time.sleep(0.5)
        t_gone = time.monotonic()
        time.sleep(0.5)
        assert not rec.setpoints_since(t_gone) and client.poll() is None
        second = _server(endpoint)  # a fresh server (new process state), same router
        with ServerThread(second):
            _follows(second, rec, "op-remote")  # the client engages again by itself and drives the new server
        rec.close()
    finally:
        observer.close()
        client.terminate()
        out = client.communicate(timeout=10)[0]
        router.stop()
    assert "engage -> ok" in out


def test_the_router_restarted_mid_run_gives_control_back_to_the_operator():
    """The router restarts (a deploy, a crash) while the operator drives: every liveliness token vanishes at once,
    the server holds; when the new router is up, every node reconnects by itself and the operator drives again
    without being restarted (the vanished holder gave up control, so its client engaged again)."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = RouterProcess("--listen", endpoint)
    client = subprocess.Popen([sys.executable, "-m", "clients.teleclient", "--mode", "client", "--connect", endpoint,
                               "--client-id", "op-r", "--quiet"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    observer = open_session(TransportConfig(mode="client", connect=(endpoint,)))
    server = _server(endpoint)
    try:
        with ServerThread(server):
            rec = Recorder(observer, server.keys)
            _follows(server, rec, "op-r")
            router.stop()
            wait_for(lambda: server.arbiter.state[0] == "hold", 10, "hold once the router is gone")
            assert "op-r" in server.arbiter.state[2]
            router = RouterProcess("--listen", endpoint)  # same endpoint: everyone reconnects by themselves
            _follows(server, rec, "op-r")
            reasons = [c.reason for c in server.arbiter.changes]
            assert sum("op-r engaged" in r for r in reasons) >= 2, reasons
            rec.close()
    finally:
        observer.close()
        client.terminate()
        out = client.communicate(timeout=10)[0]
        router.stop()
    assert out.count("engage -> ok") >= 2, out
