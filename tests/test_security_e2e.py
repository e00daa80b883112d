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

from clients.client import ClientConfig, TeleClient
from teleserver.control.arbitration import ArbiterConfig
from teleserver.control.client import request_control
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleproto.messages import ControlReply, ControlRequest, OperatorHand
from teleserver.security.ca import CertificateAuthority, CertSpec
from teleserver.security.deployment import DEFAULT_IDENTITIES, DeploymentSpec, create
from teleserver.security.limits import RateLimits
from teleserver.security.roles import Identity
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleproto.session import TransportConfig, TransportError, open_session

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
    # The default identities, plus a second operator (bob) and a second policy worker (policy2): insiders with
    # valid credentials who try to act as someone else.
    idents = (*DEFAULT_IDENTITIES, Identity("bob", "operator"), Identity("policy2", "policy"))
    dep = create(DeploymentSpec(port=port, listen_host="127.0.0.1", identities=idents), folder)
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
        wait_for(lambda: router.saw("DENIED query on tele/xarm7/control/request/op-viewer-role from viewer")
                 and router.saw("DENIED put on tele/xarm7/operator/hand/op-viewer-role from viewer"),
                 what="the router's denials")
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
    operator = TeleClient(ClientConfig(client_id="operator-right", print_hz=0, transport=tc("operator")),
                          src := MovableSource())
    anchors = server.status().counters.get("clutch.anchors", 0)
    with running(operator):
        wait_for(lambda: server.arbiter.state[1] == "operator-right", what="the operator to engage")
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
        self.upstream = bytearray()  # what the clients sent (the client -> router direction only)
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
                threading.Thread(target=self._pump, args=(a, b, a is down), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, from_client: bool) -> None:
        try:
            while data := src.recv(65536):
                with self._lock:
                    self.captured += data
                    if from_client:
                        self.upstream += data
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
        pub = s.declare_publisher("tele/xarm7/heartbeat/operator-capture-test")  # one of its own ids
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
    wait_for(lambda: router.saw("DENIED query on tele/xarm7/scene/reset/policy-1 from policy"),
             what="the reset denial")
    assert server.counters.snapshot().get("scene.resets", 0) == resets
    with open_session(tc("operator")) as op:
        reset = request_scene(op, server.keys, "operator-scene", "reset", 3, timeout_s=2 * WAIT_S)
        assert reset is not None and reset.ok and reset.seed == 3, reset
    assert server.counters.snapshot()["scene.resets"] == resets + 1


# ------------------------------------------------------------------------------- attacks (docs/deployment.md)
def _hand(client_id: str, seq: int, offset=(0.1, 0.0, 0.0)) -> bytes:
    return OperatorHand(client_id=client_id, operator_id="", engaged=True, frame="openxr",
                        wrist_position=P0 + np.asarray(offset), wrist_quaternion=[0, 0, 0, 1], flexion=np.zeros(5),
                        thumb_abduction=0.5, seq=seq).encode()


def _counter(server: TeleServer, name: str) -> int:
    return server.status().counters.get(name, 0)


def _through(session: zenoh.Session, server: TeleServer, key: str) -> None:
    """Everything `session` sent before on `key`'s stream has been handled by the server: an undecodable sentinel
    sent after it has been counted (one transport delivers in order). Re-sent until counted: the router's rate
    limit may drop one that follows another too closely."""
    name = "rejected.operator_hand.MalformedMessage"
    n0 = _counter(server, name)

    def counted() -> bool:
        if _counter(server, name) > n0:
            return True
        session.put(key, b"\xc1", congestion_control=zenoh.CongestionControl.BLOCK)
        return False

    wait_for(counted, what="the sentinel through the router")


def test_an_insider_cannot_act_as_the_holder_or_as_another_worker(deployment):
    """Identity bob (a valid operator certificate and password) tries to drive, stop and hold as the holder
    `operator-right`, and identity policy2 as the worker `policy-1`: the router denies what goes to keys not
    naming their own ids, the server drops what claims another id on their own keys; nothing moves."""
    dep, router, server, rec, tc = deployment
    keys, block = server.keys, zenoh.CongestionControl.BLOCK
    operator = TeleClient(ClientConfig(client_id="operator-right", print_hz=0, transport=tc("operator")),
                          MovableSource())
    anchors = server.status().counters.get("clutch.anchors", 0)
    with running(operator), open_session(tc("bob")) as bob, open_session(tc("policy2")) as pol2:
        wait_for(lambda: server.arbiter.state[1] == "operator-right", what="the operator to engage")
        wait_following(server, after=anchors)
        still = rec.wait_source("operator").flange_position.copy()
        tick0 = rec.last_tick()
        forged0 = _counter(server, "rejected.identity.operator_hand")
        for i in range(40):  # forged hands 10 cm away, far ahead by seq (the pace of the stimulus)
            bob.put(keys.operator_hand("operator-right"), _hand("operator-right", 10**9 + i), congestion_control=block)
            time.sleep(1 / 120)
            bob.put(keys.operator_hand("bob-1"), _hand("operator-right", 10**9 + i), congestion_control=block)
            time.sleep(1 / 120)
        # A forged stop / release from bob, on the holder's key and on its own.
        assert request_control(bob, keys, "operator-right", "disengage", timeout_s=2.0) is None  # denied
        (r,) = [x for x in bob.get(keys.control("bob"), payload=ControlRequest(
            client_id="operator-right", operator_id="", action="disengage").encode(), timeout=WAIT_S)
            if x.ok is not None]
        assert "does not name" in ControlReply.decode(r.ok.payload.to_bytes()).reason
        # Forged policy chunks: policy2 on policy-1's key (denied), bob on any policy key (denied: not a policy).
        pol2.put(keys.policy_action("policy-1"), b"\xc1", congestion_control=block)
        bob.put(keys.policy_action("bob"), b"\xc1", congestion_control=block)
        wait_for(lambda: router.saw("DENIED put on tele/xarm7/operator/hand/operator-right from bob")
                 and router.saw("DENIED query on tele/xarm7/control/request/operator-right from bob")
                 and router.saw("DENIED put on tele/xarm7/policy/action/policy-1 from policy2")
                 and router.saw("DENIED put on tele/xarm7/policy/action/bob from bob"), what="the router's denials")
        _through(bob, server, keys.operator_hand("bob-1"))
        assert _counter(server, "rejected.identity.operator_hand") - forged0 >= 1  # dropped by the server
        moved = [np.abs(m.flange_position - still).max() for m in rec.wait_ticks(30, after=tick0)]
        assert max(moved) < 1e-4, max(moved)
        assert server.arbiter.state[:2] == ("operator", "operator-right")
    assert not router.saw("DENIED", "from operator")


def test_a_credentialed_flood_is_cut_down_by_the_router(deployment):
    """bob floods its own hand key as fast as it can, then sends one oversized message: the router's rate
    limit (250 Hz per session) lets through a fraction, its size limit none of the oversized one."""
    dep, router, server, rec, tc = deployment
    keys, block, n = server.keys, zenoh.CongestionControl.BLOCK, 3000
    with open_session(tc("bob")) as bob:
        key = keys.operator_hand("bob-flood")
        _through(bob, server, key)
        got0 = _counter(server, "received.operator_hand") + _counter(server, "dropped.operator_hand.stale")
        payloads = [_hand("bob-flood", 10**6 + i) for i in range(n)]
        t0 = time.perf_counter()
        for p in payloads:
            bob.put(key, p, congestion_control=block)
        burst_s = time.perf_counter() - t0
        _through(bob, server, key)
        got = _counter(server, "received.operator_hand") + _counter(server, "dropped.operator_hand.stale") - got0
        print(f"flood: {n} hands in {burst_s * 1e3:.0f} ms ({n / burst_s:.0f}/s) from one session; {got} reached "
              f"the server ({got / burst_s:.0f}/s)")
        # The limiter's own bound (250 Hz over the burst, plus the link's queue draining after the last put), not
        # a guess at this machine's speed: at ~76 000 puts/s here it is a few dozen of the 3000.
        assert 1 <= got <= RateLimits().hand_hz * (burst_s + 0.5) + 1 and got < n, (got, burst_s)
        oversized0 = _counter(server, "rejected.operator_hand.OversizedMessage")
        bob.put(key, b"\x00" * (128 * 1024), congestion_control=block)
        _through(bob, server, key)
        assert _counter(server, "rejected.operator_hand.OversizedMessage") == oversized0  # dropped at the router


def test_a_replayed_capture_of_an_operators_tls_session_is_refused(deployment):
    """The bytes an operator's session sent through a relay, sent again to the router: TLS refuses them (a new
    handshake, other keys), so not one captured message reaches the server twice."""
    dep, router, server, rec, tc = deployment
    marker = b"replayed-capture-4d1e"
    proxy = CaptureProxy(dep.spec.port)
    receiver = open_session(tc("server"))
    try:
        n = _send_through(f"tls/localhost:{proxy.port}", zenoh.Config.from_file(str(dep.config("operator"))),
                          receiver, marker)
        assert n > 0
        captured = bytes(proxy.upstream)
        got: list[bytes] = []
        sub = receiver.declare_subscriber("tele/xarm7/heartbeat/*", lambda s: got.append(s.payload.to_bytes()))
        with socket.create_connection(("127.0.0.1", dep.spec.port), timeout=WAIT_S) as raw:
            try:
                raw.sendall(captured)
                while raw.recv(65536):  # until the router hangs up
                    pass
            except OSError:
                pass  # reset by the router: refused as well
        sub.undeclare()
        assert not any(marker in g for g in got)
        assert router.proc.poll() is None  # and the router goes on
    finally:
        receiver.close()
        proxy.close()


def test_the_viewer_is_read_only_with_a_viewer_identity_and_acts_with_an_operator_one(deployment):
    """docs/viewer.md: in a secured deployment the viewer says it is read-only and disables its buttons (the router
    would refuse its requests); with an operator identity of its own its HOLD works."""
    import argparse

    from teleserver.viewer.app import Viewer
    from teleserver.viewer.live import LiveSource
    from teleserver.viewer.main import config_from_args

    dep, router, server, rec, tc = deployment

    def viewer_config(identity: str):
        args = argparse.Namespace(viewer_host="127.0.0.1", viewer_port=0, no_cameras=True, client_id=None)
        return config_from_args(args, tc(identity))

    ro = viewer_config("viewer")
    assert ro.identity == ("viewer", "viewer") and ro.read_only and ro.client_id.startswith("viewer-")
    with Viewer(ro, LiveSource(ro)) as v:
        assert all(h.disabled for h in (v.panels.hold, v.panels.release, v.panels.disengage))
        assert not any(g.visible for g in (v.panels.source, v.panels.episode, v.panels.label))  # groups: hidden
        assert "read-only" in v.panels.read_only_note.content
        assert v.control("hold") is None and "not sent" in v.panels.control_reply.content
    with pytest.raises(ValueError, match="own ids"):  # a client id the router would refuse, said at once
        config_from_args(argparse.Namespace(viewer_host="127.0.0.1", viewer_port=0, no_cameras=True,
                                            client_id="someone-else"), tc("viewer"))
    rw = viewer_config("bob")  # an operator identity: the viewer acts, as bob-<pid>
    assert not rw.read_only and rw.client_id.startswith("bob-")
    with Viewer(rw, LiveSource(rw)) as v:
        assert not v.panels.hold.disabled and v.panels.read_only_note is None
        reply = wait_for(lambda: v.control("hold"), what="the viewer's HOLD answered")
        assert reply.ok and server.arbiter.state[0] == "hold"
        assert v.control("release_hold") is not None
