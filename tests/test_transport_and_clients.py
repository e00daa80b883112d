"""Transport configuration, the latest-value slot, the client shim's sources, and clean shutdown of both commands.

No fixed sleeps before asserting what happens, no wall-clock bounds: the tests wait (generously) for it; what must
not happen is checked once the client's heartbeats show its loop has gone round enough times for it to have."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from clients.sources.scripted import ScriptedConfig, ScriptedSource
from clients.sources.udp import DatagramError, UdpSource, parse_datagram
from teleproto.messages import Heartbeat
from teleproto.session import TransportConfig, client_default, server_default, zenoh_config
from teleproto.slots import LatestSlot

from test_teleop_e2e import SPAWN_WAIT_S, free_port, teleop, wait_following, wait_for

pytestmark = pytest.mark.realtime


class Beats:
    """A client's heartbeats on the wire (each sent by its loop after that round's control checks)."""

    def __init__(self, session, keys, client_id: str) -> None:
        self.got: list[Heartbeat] = []
        self._sub = session.declare_subscriber(keys.heartbeat(client_id),
                                               lambda s: self.got.append(Heartbeat.decode(s.payload.to_bytes())))

    def after(self, t_ns: int) -> int:
        return sum(b.t_ns > t_ns for b in list(self.got))

    def close(self) -> None:
        self._sub.undeclare()


class Lines:
    """A child's output lines, read on a thread as they come."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._t = threading.Thread(target=lambda: self.lines.extend(proc.stdout), daemon=True)
        self._t.start()

    def wait(self, *words: str, timeout_s: float = SPAWN_WAIT_S) -> str:
        try:
            return wait_for(lambda: next((ln for ln in list(self.lines) if all(w in ln for w in words)), None),
                            timeout_s, f"a line with {words}")
        except AssertionError as e:
            if self.proc.poll() is None:  # still running but silent: every thread's stack (serve's SIGUSR1)
                self.proc.send_signal(signal.SIGUSR1)
                time.sleep(2.0)
            raise AssertionError(f"{e}; its last output:\n{''.join(self.lines[-80:])}") from None

    def text(self) -> str:
        self._t.join(10)
        return "".join(self.lines)


def get(conf, key: str):
    return json.loads(conf.get_json(key))


def test_default_transport_stays_on_loopback_without_scouting():
    conf = zenoh_config(server_default(7447))
    assert get(conf, "mode") == "peer"
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(conf, "connect/endpoints") == []
    assert get(conf, "scouting/multicast/enabled") is False
    c = zenoh_config(client_default(7447))
    assert get(c, "connect/endpoints") == ["tcp/127.0.0.1:7447"] and get(c, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(c, "transport/link/tx/lease") == 2000


def test_a_zenoh_configuration_file_is_loaded_and_options_apply_on_top(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7999"] }, '
                    'transport: { link: { tx: { lease: 3000 } } } }')
    conf = zenoh_config(TransportConfig(config_file=path))
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7999"] and get(conf, "transport/link/tx/lease") == 3000
    assert get(conf, "scouting/multicast/enabled") is False  # our safe default still applies
    conf = zenoh_config(TransportConfig(config_file=path, connect=("tcp/127.0.0.1:7000",)))
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7000"]
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7999"]  # kept from the file


def test_transport_config_rejects_nonsense():
    with pytest.raises(ValueError, match="proto/address:port"):
        TransportConfig(listen=("127.0.0.1:7447",))
    with pytest.raises(ValueError, match="client mode needs"):
        TransportConfig(mode="client")
    with pytest.raises(ValueError, match="mode"):
        TransportConfig(mode="broker")  # type: ignore[arg-type]


def test_latest_slot_keeps_the_newest_and_counts_superseded():
    slot: LatestSlot[int] = LatestSlot()
    assert slot.take_new() is None
    for v in range(5):
        slot.put(v)
    item = slot.take_new()
    assert item is not None and item.value == 4 and item.count == 5
    assert slot.superseded == 4 and slot.take_new() is None
    threads = [threading.Thread(target=lambda: [slot.put(i) for i in range(1000)]) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert slot.count == 4005


def test_scripted_source_is_repeatable_per_seed_and_smooth():
    a, b, c = (ScriptedSource(ScriptedConfig(seed=s)) for s in (1, 1, 2))
    ts = np.linspace(0, a.period, 400)
    pa = np.array([a.sample(t).wrist_position for t in ts])
    pb = np.array([b.sample(t).wrist_position for t in ts])
    pc = np.array([c.sample(t).wrist_position for t in ts])
    np.testing.assert_array_equal(pa, pb)
    assert np.abs(pa - pc).max() > 1e-3
    speed = np.linalg.norm(np.diff(pa, axis=0), axis=1) / np.diff(ts)
    assert speed.max() < 0.5  # m/s: a calm operator
    assert max(a.sample(t).flexion[1] for t in ts) > 0.5  # it grasps


def _datagram(**kw) -> bytes:
    d = {"wrist_position": [0.0, 1.1, -0.35], "wrist_quaternion": [0, 0, 0, 1], "flexion": [0.1, 0.2, 0.3, 0.4, 0.5],
         "thumb_abduction": 0.5, "engaged": True}
    d.update(kw)
    return json.dumps(d).encode()


@pytest.mark.parametrize("bad, match", [
    (b"\xff\xfe", "UTF-8 JSON"), (b"[1, 2]", "JSON object"), (_datagram(flexion=[0.1] * 4), "flexion"),
    (_datagram(wrist_position=[0, "x", 0]), "wrist_position"), (_datagram(engaged="yes"), "engaged"),
    (_datagram(frame="unity"), "frame"), (b" " * 5000, "exceeds"),
    (b'{"wrist_position": [NaN, 0, 0], "wrist_quaternion": [0,0,0,1], "flexion": [0,0,0,0,0]}', "finite"),
])
def test_udp_datagrams_are_validated(bad, match):
    with pytest.raises(DatagramError, match=match):
        parse_datagram(bad)


def test_udp_source_receives_rejects_and_expires():
    src = UdpSource("127.0.0.1", 0, max_age_s=0.3)
    try:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.sendto(b"garbage", src.address)
        wait_for(lambda: src.rejected == 1, what="the garbage rejected")
        # (sent again while waiting: a sample older than max_age_s is not given, and a stalled test may be late)
        s = wait_for(lambda: (tx.sendto(_datagram(flexion=[2, 0, 0, 0, 0]), src.address), time.sleep(0.01),
                              src.sample(0.0))[2], what="a sample")
        assert s.flexion[0] == 1.0 and s.t_ns is not None  # clipped to [0, 1], stamped on arrival
        assert src.rejected == 1 and "JSON" in src.last_error
        time.sleep(0.4)  # (at least 0.4 s, however the machine runs: longer than max_age_s)
        assert src.sample(0.0) is None  # a silent app is not republished
    finally:
        src.close()


def test_a_udp_fed_client_drives_the_robot():
    with teleop() as (server, session, rec, port):
        udp_port = free_port()
        proc = subprocess.Popen([sys.executable, "-m", "clients.teleclient", "--source", "udp", "--udp-bind",
                                 f"127.0.0.1:{udp_port}", "--port", str(port), "--quiet", "--client-id", "unity"],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=ctrl_c_works)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stop = threading.Event()
        pos = [0.0, 1.1, -0.35]

        def feed() -> None:
            while not stop.is_set():
                tx.sendto(_datagram(wrist_position=pos), ("127.0.0.1", udp_port))
                time.sleep(1 / 60)

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        try:
            wait_for(lambda: server.arbiter.state[1] == "unity", timeout_s=SPAWN_WAIT_S, what="unity engaged")
            wait_following(server)
            z0 = rec.wait_source("operator").flange_position[2]  # (the clutch anchors at the set-point)
            pos[1] = 1.14  # hand up 4 cm (OpenXR +Y) -> robot up 4 cm
            wait_for(lambda: abs(rec.last_setpoint().flange_position[2] - (z0 + 0.04)) < 2e-3, what="4 cm up")
        finally:
            stop.set()
            feeder.join(2)
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=SPAWN_WAIT_S)
        assert proc.returncode == 0, out
        wait_for(lambda: server.arbiter.state[1] is None, what="disengaged on exit")


def ctrl_c_works() -> None:
    """In the child, before exec: SIGINT back to its default, as in a terminal. A test run started in the
    background (`nohup ... &`) passes SIGINT on ignored, and a process that ignores it never sees the Ctrl-C
    that these tests send."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_serve_and_teleclient_stop_cleanly_on_ctrl_c():
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "teleserver", "serve", "--no-cameras", "--port", str(port),
                               "--print-every", "1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              preexec_fn=ctrl_c_works)
    try:
        server_out = Lines(server)
        server_out.wait("serving robot")
        server.send_signal(signal.SIGUSR1)  # a stack dump of every thread, for a server that goes silent; it goes on
        server_out.wait("(most recent call first)")
        client = subprocess.Popen([sys.executable, "-m", "clients.teleclient", "--port", str(port)],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=ctrl_c_works)
        client_out = Lines(client)
        try:
            assert "engage -> ok" in client_out.wait("engage ->")
            server_out.wait("source=operator holder=operator-1")  # it is driven before stopping
        finally:
            client.send_signal(signal.SIGINT)
            client.wait(SPAWN_WAIT_S)
        assert client.returncode == 0, client_out.text()
        server.send_signal(signal.SIGINT)
        server.wait(SPAWN_WAIT_S)  # (a generous bound: stopping takes well under a second when the machine is idle)
        out = server_out.text()
        assert server.returncode == 0 and "teleserver: stopped" in out, out
    finally:
        server.kill()


def test_the_client_asks_for_control_only_while_its_source_gives_hands():
    """A source without a hand yet (a WebXR page not connected) must not hold control; after idle_release_s without
    a hand the client gives control back (another operator or the policy may take it), and asks again with the
    next hand."""
    from clients.client import ClientConfig, TeleClient
    from test_teleop_e2e import MovableSource

    with teleop() as (server, session, rec, port):
        src = MovableSource()
        src.silent = True
        c = TeleClient(ClientConfig(client_id="op-idle", print_hz=0, idle_release_s=1.0,
                                    transport=client_default(port)), src)
        beats = Beats(session, server.keys, "op-idle")
        stop = threading.Event()
        th = threading.Thread(target=c.run, args=(stop,), daemon=True)
        th.start()
        try:
            # Connected, heartbeating, no hand: 5 rounds of its loop (a heartbeat each) have not asked for control.
            wait_for(lambda: beats.after(0) >= 5, what="op-idle's heartbeats")
            assert server.arbiter.state[:2] == ("hold", None) and not c.engaged_control
            src.silent = False  # the page connects
            wait_for(lambda: server.arbiter.state[:2] == ("operator", "op-idle"), what="engaged")
            # A status published before the engage reply must not make the client engage again: wait until three
            # statuses have come since and the client's newest says it holds control, then for the client's loop
            # to run past its retry_s (1 s) after that (heartbeats stamped 1.5 s later), as a re-engage would.
            n0 = len(rec.status)
            wait_for(lambda: len(rec.status) >= n0 + 3 and (st := c.stats.last_status) is not None
                     and st.holder == "op-idle", what="three statuses since the engage")
            t = time.time_ns()
            wait_for(lambda: beats.after(t + int(1.5e9)) >= 2, what="op-idle's loop 1.5 s on")
            assert sum("op-idle engaged" in c.reason for c in server.arbiter.changes) == 1, server.arbiter.changes
            src.silent = True  # the page closes
            wait_for(lambda: server.arbiter.state[:2] == ("hold", None),
                     what=f"control given back {list(server.arbiter.changes)}")
            assert "op-idle disengaged" in server.arbiter.state[2]
            src.silent = False  # back
            wait_for(lambda: server.arbiter.state[:2] == ("operator", "op-idle"), what="engaged again")
        finally:
            stop.set()
            th.join(10)
            beats.close()
    with pytest.raises(ValueError, match="idle_release_s"):
        ClientConfig(idle_release_s=-1)


def test_rust_log_shows_zenohs_own_log_and_nothing_without_it():
    """zenoh-python prints Zenoh's log only once asked: open_session asks when RUST_LOG is set (how a user
    diagnoses a link), and leaves the output alone otherwise."""
    import os

    code = ("import socket\nfrom teleproto.session import TransportConfig, open_session\n"
            "s = socket.socket(); s.bind(('127.0.0.1', 0)); port = s.getsockname()[1]; s.close()\n"
            "open_session(TransportConfig(listen=(f'tcp/127.0.0.1:{port}',), connect=())).close()\n")
    env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    loud = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          env=env | {"RUST_LOG": "zenoh=info"})
    assert quiet.returncode == 0 and loud.returncode == 0, (quiet.stderr, loud.stderr)
    assert "Using ZID" not in quiet.stdout + quiet.stderr and "Using ZID" in loud.stdout + loud.stderr, loud.stdout
