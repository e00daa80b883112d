"""A secured deployment end to end on loopback: `teleserver router` (a subprocess) with mutual TLS, user/password
and access control from `teleserver certs init`, the server on the simulated robot and clients as Zenoh clients
of the router, each with its own identity. Checks that only the operator identity moves the robot, that the
router reports what it refused, and that TLS traffic is not readable on the wire.

No fixed sleeps: what a refused client does not get is checked once the router has reported the refusal and the
server has published enough (statuses, ticks) for an allowed client to have had it."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh

from clients.teleclient import ClientConfig, TeleClient
from teleserver.control.arbitration import ArbiterConfig
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.security.ca import CertificateAuthority, CertSpec
from teleserver.security.deployment import DeploymentSpec, create
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleserver.transport.session import TransportConfig, TransportError, open_session

from test_teleop_e2e import (P0, R_XR_TO_ROBOT, SPAWN_WAIT_S, WAIT_S, MovableSource, Recorder, free_port,
                             wait_following, wait_for)

pytestmark = pytest.mark.realtime


class RouterProcess:
    """`teleserver router` as a subprocess; its output lines are collected in `lines`."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "teleserver", "router", "--status-every", "0", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True)
        self._reader.start()
        try:
            wait_for(lambda: any("listening on" in ln for ln in self.lines) or self.proc.poll() is not None,
                     SPAWN_WAIT_S, "the router to start")
            assert self.proc.poll() is None, "".join(self.lines)
        except BaseException:  # never leave a router behind (it would outlive the test run)
            self.proc.kill()
            self.proc.wait(10)
            raise

    def saw(self, *words: str) -> bool:
        return any(all(w in ln for w in words) for ln in list(self.lines))

    def stop(self) -> str:
        self.proc.terminate()
        self.proc.wait(10)
        self._reader.join(5)
        return "".join(self.lines)


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    port = free_port()
    folder = tmp_path_factory.mktemp("deploy")
    dep = create(DeploymentSpec(port=port, listen_host="127.0.0.1"), folder)
    router = RouterProcess("--config", str(dep.router_config))
    tc = lambda name: TransportConfig(config_file=dep.config(name))  # noqa: E731
    cfg = ServerConfig(transport=tc("server"), publish_cameras=False, arbiter=ArbiterConfig(silence_timeout_s=1.0),
                       sim=SimDriverConfig(mode="realtime", cameras=()))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    try:
        with ServerThread(server):
            observer = open_session(tc("recorder"))  # a read-only identity watches the wire
            rec = Recorder(observer, server.keys)
            try:
                yield dep, router, server, rec, tc
            finally:
                rec.close()
                observer.close()
    finally:
        router.stop()


@contextmanager
def running(client: TeleClient):
    stop = threading.Event()
    t = threading.Thread(target=client.run, args=(stop,), daemon=True)
    t.start()
    try:
        yield client
    finally:
        stop.set()
        t.join(5)


def _move(src: MovableSource, delta_xr: np.ndarray, seconds: float = 1.0) -> None:
    """A smooth move of the hand (the pace of the stimulus: nothing is timed)."""
    for u in np.linspace(0.0, 1.0, int(60 * seconds)):
        src.position = P0 + (3 * u**2 - 2 * u**3) * delta_xr
        time.sleep(1 / 60)


def test_only_the_operator_identity_moves_the_robot_and_the_router_reports_refusals(deployment, tmp_path):
    dep, router, server, rec, tc = deployment
    delta = np.array([0.05, -0.03, -0.05])
    hands = lambda: server.status().counters.get("received.operator_hand", 0)  # noqa: E731
    # 1) The viewer identity (valid certificate and password, wrong role) acting as an operator: nothing of its
    #    reaches the server, its engage query gets no answer, the robot holds still.
    still = rec.last_setpoint().q.copy()
    t0, hands0 = rec.last_tick(), hands()
    intruder = TeleClient(ClientConfig(client_id="op-viewer-role", print_hz=0, retry_s=0.3, transport=tc("viewer")),
                          src := MovableSource())
    with running(intruder):
        _move(src, delta)
        wait_for(lambda: router.saw("DENIED query on tele/xarm7/control/request from viewer")
                 and router.saw("DENIED put on tele/xarm7/operator/hand from viewer"), what="the router's denials")
        wait_for(lambda: intruder.stats.last_status is not None, what="a status read by the viewer identity")
        assert not intruder.engaged_control and intruder.stats.last_reply is None  # ...but gets no control
    assert server.arbiter.state[0] == "hold"
    assert hands() == hands0  # not one hand message got through
    moved = [np.abs(m.q - still).max() for m in rec.wait_ticks(30, after=t0)]
    assert max(moved) < 1e-9

    # 2) A certificate whose name is not its user name (operator's password, an "intruder" certificate from the
    #    same CA): it matches no identity of the rules, so everything it sends is denied.
    ca = CertificateAuthority.load(dep.folder / "ca")
    rogue = ca.issue(CertSpec("intruder"), tmp_path)
    conf = json.loads(dep.config("operator").read_text().split("\n", 2)[2])  # after the comment header
    conf["transport"]["link"]["tls"].update(connect_certificate=str(rogue.certificate),
                                            connect_private_key=str(rogue.private_key))
    (tmp_path / "mismatch.json5").write_text(json.dumps(conf))
    mismatch = TeleClient(ClientConfig(client_id="op-mismatch", print_hz=0, retry_s=0.3,
                                       transport=TransportConfig(config_file=tmp_path / "mismatch.json5")),
                          MovableSource())
    hands0 = hands()
    with running(mismatch):
        wait_for(lambda: router.saw("matches no identity"), what="the unmatched-identity report")
        n_status = len(rec.status)
        wait_for(lambda: len(rec.status) >= n_status + 2, what="two more statuses published (readers got them)")
        assert not mismatch.engaged_control and mismatch.stats.last_status is None  # not even reads
    assert hands() == hands0 and server.arbiter.state[0] == "hold"

    # 3) The operator identity engages and moves the robot.
    operator = TeleClient(ClientConfig(client_id="op-right", print_hz=0, transport=tc("operator")),
                          src := MovableSource())
    anchors = server.status().counters.get("clutch.anchors", 0)
    with running(operator):
        wait_for(lambda: server.arbiter.state[1] == "op-right", what="the operator to engage")
        wait_following(server, after=anchors)
        anchor = rec.wait_source("operator").flange_position.copy()
        _move(src, delta)
        wait_for(lambda: np.linalg.norm(rec.last_setpoint().flange_position - (anchor + R_XR_TO_ROBOT @ delta))
                 < 2e-3, what="the set-point on the moved hand")
        wait_for(lambda: operator.stats.haptics > 0, what="haptics at the operator")
    assert not router.saw("DENIED", "from operator")  # the right identity was never refused anything


def _attempt(conf: dict, path: Path) -> zenoh.Session | None:
    path.write_text(json.dumps(conf))
    try:
        return zenoh.open(zenoh.Config.from_file(str(path)))
    except zenoh.ZError:
        return None


def test_clients_without_credentials_or_with_a_foreign_certificate_cannot_connect(deployment, tmp_path):
    dep, router, server, rec, tc = deployment
    base = json.loads(dep.config("operator").read_text().split("\n", 2)[2])
    other = CertificateAuthority.create(tmp_path / "other-ca")
    foreign = other.issue(CertSpec("operator"), tmp_path / "other-ca")  # the right name, signed by another CA

    def variant(edit) -> dict:
        conf = json.loads(json.dumps(base))
        edit(conf)
        return conf

    def tls(conf: dict) -> dict:
        return conf["transport"]["link"]["tls"]

    cases = {
        "no user/password": lambda c: c["transport"].pop("auth"),
        "wrong user/password": lambda c: c["transport"]["auth"]["usrpwd"].update(password="guess"),
        "no client certificate": lambda c: (tls(c).update(enable_mtls=False),
                                            [tls(c).pop(k) for k in ("connect_certificate", "connect_private_key")]),
        "not signed by this deployment's CA": lambda c: tls(c).update(
            connect_certificate=str(foreign.certificate), connect_private_key=str(foreign.private_key)),
        "not TLS": lambda c: (c["connect"].update(endpoints=[f"tcp/127.0.0.1:{dep.spec.port}"]),
                              c["transport"]["link"].pop("tls")),
    }
    for why, edit in cases.items():
        session = _attempt(variant(edit), tmp_path / "attempt.json5")
        if session is not None:
            session.close()
            pytest.fail(f"a client with {why} could connect")
        wait_for(lambda: router.saw("REFUSED a connection", why), what=f"the router's report of {why!r}")
    with pytest.raises(TransportError, match="refuses wrong certificates"):  # what a client command reports
        open_session(TransportConfig(config_file=tmp_path / "attempt.json5"))
    ok = _attempt(base, tmp_path / "ok.json5")  # the unmodified operator config connects
    assert ok is not None
    ok.close()


class CaptureProxy:
    """A loopback TCP relay to `upstream_port` that keeps every byte it relays (both directions) in `captured`."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self.captured = bytearray()
        self._lock = threading.Lock()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._socks: list[socket.socket] = [self._listener]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                down, _ = self._listener.accept()
            except OSError:
                return
            up = socket.create_connection(("127.0.0.1", self.upstream_port))
            self._socks += [down, up]
            for a, b in ((down, up), (up, down)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                with self._lock:
                    self.captured += data
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def close(self) -> None:
        for s in self._socks:
            s.close()


def _send_through(proxy_endpoint: str, conf: zenoh.Config, receiver: zenoh.Session, marker: bytes) -> int:
    """Publish `marker` on a key from a session that dials `proxy_endpoint` until `receiver` has 20 copies (or a
    generous time has passed); how many copies it got."""
    got: list[bytes] = []
    sub = receiver.declare_subscriber("tele/xarm7/heartbeat/*", lambda s: got.append(s.payload.to_bytes()))
    conf.insert_json5("connect/endpoints", json.dumps([proxy_endpoint]))
    with zenoh.open(conf) as s:
        pub = s.declare_publisher("tele/xarm7/heartbeat/capture-test")
        end = time.monotonic() + WAIT_S
        while len(got) < 20 and time.monotonic() < end:
            pub.put(marker)
            time.sleep(0.005)
        pub.undeclare()
    sub.undeclare()
    return sum(marker in g for g in got)


def test_tls_traffic_is_not_readable_on_the_wire(deployment):
    dep, router, server, rec, tc = deployment
    marker = b"secret-operator-target-7f3a9c"
    # TLS: through a relay in front of the secured router; the server identity receives what the operator sends.
    tls_proxy = CaptureProxy(dep.spec.port)
    receiver = open_session(tc("server"))
    try:
        n = _send_through(f"tls/localhost:{tls_proxy.port}", zenoh.Config.from_file(str(dep.config("operator"))),
                          receiver, marker)
    finally:
        receiver.close()
        tls_proxy.close()
    assert n > 0, "nothing went through the TLS relay"
    assert len(tls_proxy.captured) > 1000 and marker not in tls_proxy.captured
    # The same over plain TCP (an unsecured router): the payload is right there in the captured bytes.
    port = free_port()
    plain = zenoh.Config()
    for key, value in (("mode", "router"), ("listen/endpoints", [f"tcp/127.0.0.1:{port}"]),
                       ("scouting/multicast/enabled", False)):
        plain.insert_json5(key, json.dumps(value))
    with zenoh.open(plain) as plain_router:
        tcp_proxy = CaptureProxy(port)
        client = zenoh.Config()
        client.insert_json5("mode", '"client"')
        client.insert_json5("scouting/multicast/enabled", "false")
        try:
            n = _send_through(f"tcp/127.0.0.1:{tcp_proxy.port}", client, plain_router, marker)
        finally:
            tcp_proxy.close()
    assert n > 0 and marker in tcp_proxy.captured


def test_scene_status_is_open_to_every_role_and_resets_to_operators_only(deployment):
    """`policy serve --scripted` reads the simulation's scene as a policy identity; only an operator resets it."""
    from teleserver.sim.client import request_scene

    dep, router, server, rec, tc = deployment
    resets = server.counters.snapshot().get("scene.resets", 0)
    with open_session(tc("policy")) as pol:
        status = request_scene(pol, server.keys, "policy-1", "status", timeout_s=WAIT_S)
        assert status is not None and status.ok and status.action == "status"
        assert request_scene(pol, server.keys, "policy-1", "reset", 3, timeout_s=2.0) is None  # denied: no answer
    wait_for(lambda: router.saw("DENIED query on tele/xarm7/scene/reset from policy"), what="the reset denial")
    assert server.counters.snapshot().get("scene.resets", 0) == resets
    with open_session(tc("operator")) as op:
        reset = request_scene(op, server.keys, "op-scene", "reset", 3, timeout_s=2 * WAIT_S)
        assert reset is not None and reset.ok and reset.seed == 3, reset
    assert server.counters.snapshot()["scene.resets"] == resets + 1
