"""The userspace UDP / TCP fault proxies (loopback only) and the netns + netem path (skipped without netem)."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from teleserver.faults import ProxyProcess
from teleserver.faults.netns import NetemLink, NetnsPair, namespaces_available, netem_available
from teleserver.faults.shaper import ShaperConfig
from teleserver.faults.tcp_proxy import TcpLink, TcpProxy, parse_tcp_link
from teleserver.faults.udp_proxy import UdpProxy

pytestmark = pytest.mark.realtime  # retried once on failure (tests/conftest.py)


def udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class UdpEcho:
    """Echoes each datagram back; records (arrival time, payload, source address)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.got: list[tuple[float, bytes, tuple[str, int]]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            self.got.append((time.monotonic(), data, addr))
            self.sock.sendto(data, addr)

    def close(self) -> None:
        self._stop.set()
        self._t.join(1)
        self.sock.close()


def client_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.05)
    return s


def drain(sock: socket.socket, seconds: float) -> list[tuple[float, bytes]]:
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            out.append((time.monotonic(), sock.recv(65535)))
        except socket.timeout:
            pass
    return out


# --------------------------------------------------------------------------------------------------- UDP
def test_udp_proxy_delays_both_ways_and_keeps_one_upstream_socket_per_client():
    echo = UdpEcho()
    try:
        with UdpProxy(echo.port, up=ShaperConfig(delay_ms=30), down=ShaperConfig(delay_ms=20)) as px:
            a, b = client_socket(), client_socket()
            t0 = time.monotonic()
            a.sendto(b"from-a", ("127.0.0.1", px.port))
            b.sendto(b"from-b", ("127.0.0.1", px.port))
            (ta, da), = drain(a, 0.3)
            (tb, db), = drain(b, 0.1)
            assert (da, db) == (b"from-a", b"from-b")
            assert ta - t0 >= 0.049  # 30 ms up + 20 ms down
            arrival_a = next(t for t, d, _ in echo.got if d == b"from-a")
            assert arrival_a - t0 >= 0.029
            sources = {addr for _, _, addr in echo.got}
            assert len(sources) == 2 and all(s[1] != px.port for s in sources)  # one upstream socket each
            c = px.counters()
            assert c["clients"] == 2 and c["up"]["sent"] == 2 and c["down"]["sent"] == 2
            assert c["up"]["delayed_max_ms"] >= 29
            a.close()
            b.close()
    finally:
        echo.close()


def test_udp_proxy_loss_duplication_reordering_are_seeded_packet_faults():
    echo = UdpEcho()
    try:
        up = ShaperConfig(delay_ms=5, loss=0.2, duplicate=0.1, reorder=0.1, reorder_ms=15, seed=11)
        with UdpProxy(echo.port, up=up) as px:
            s = client_socket()
            for k in range(400):
                s.sendto(b"%04d" % k, ("127.0.0.1", px.port))
                time.sleep(0.002)
            drain(s, 0.4)
            seqs = [int(d) for _, d, _ in echo.got]
            c = px.counters()["up"]
            assert c["received"] == 400
            assert c["dropped"] == 400 - len(set(seqs))
            assert 0.12 < c["dropped"] / 400 < 0.28
            assert c["duplicated"] == len(seqs) - len(set(seqs)) > 10
            assert c["reordered"] > 10 and sum(1 for x, y in zip(seqs, seqs[1:]) if y < x) > 5
            s.close()
        # The same seed gives the same losses.
        echo.got.clear()
        with UdpProxy(echo.port, up=up) as px:
            s = client_socket()
            for k in range(400):
                s.sendto(b"%04d" % k, ("127.0.0.1", px.port))
                time.sleep(0.002)
            drain(s, 0.4)
            assert px.counters()["up"]["dropped"] == c["dropped"]
            s.close()
    finally:
        echo.close()


def test_udp_proxy_blackhole_and_loopback_only():
    echo = UdpEcho()
    try:
        with UdpProxy(echo.port) as px:
            s = client_socket()
            px.blackhole(True)
            s.sendto(b"x", ("127.0.0.1", px.port))
            assert drain(s, 0.2) == []
            px.blackhole(False)
            s.sendto(b"y", ("127.0.0.1", px.port))
            assert [d for _, d in drain(s, 0.3)] == [b"y"]
            assert px.counters()["up"]["dropped"] == 1
            s.close()
    finally:
        echo.close()
    for host in ("0.0.0.0", "192.0.2.1", "localhost"):
        with pytest.raises(ValueError, match="loopback"):
            UdpProxy(9, host=host)


def _zenoh(listen: list[str], connect: list[str], **extra: str) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", "false")
    for k, v in extra.items():
        c.insert_json5(k, v)
    return zenoh.open(c)


def test_zenoh_peers_talk_over_udp_unicast_through_the_proxy_process():
    """Zenoh 1.x peers over `udp/127.0.0.1:PORT`: pub/sub and queries through a proxy in its own process, the
    proxy's delay visible in the round trip, its loss visible as lost samples."""
    port = udp_port()
    with ProxyProcess("udp", port, up="20ms", down="20ms") as px, \
            _zenoh([f"udp/127.0.0.1:{port}"], []) as server:
        got: list[float] = []
        server.declare_subscriber("t/data", lambda s: got.append(time.monotonic()))
        server.declare_queryable("t/ping", lambda q: q.reply("t/ping", b"pong"))
        with _zenoh([], [f"udp/127.0.0.1:{px.port}"]) as client:
            from test_teleop_e2e import wait_for

            wait_for(lambda: list(client.info.peers_zid()), timeout_s=15, what="the UDP session")
            time.sleep(0.3)
            t0 = time.monotonic()
            replies = list(client.get("t/ping", timeout=2.0))
            rtt = time.monotonic() - t0
            assert replies and replies[0].ok.payload.to_bytes() == b"pong"
            assert rtt >= 0.039
            px.configure(up="loss=30%")
            for _ in range(300):
                client.put("t/data", b"x")
                time.sleep(0.004)
            time.sleep(0.3)
            c = px.counters()
            assert c["up"]["dropped"] > 0 and c["clients"] == 1
            assert 0.5 < len(got) / 300 < 0.9  # one put per datagram at this pace: ~30 % lost
            px.blackhole(True)
            n = len(got)
            for _ in range(50):
                client.put("t/data", b"x")
            time.sleep(0.2)
            assert len(got) == n
            with pytest.raises(RuntimeError, match="unknown command"):
                px.command("explode")


def test_zenoh_multilink_keeps_declarations_on_tcp_and_best_effort_data_on_lossy_udp():
    """Zenoh has no retransmission on UDP: over a UDP-only link a lost declaration is lost for good (a
    subscriber that never gets data). With two links (TCP + `udp/...?rel=0`, max_links 2) declarations go over
    TCP and best-effort publications over UDP: every subscription works and the UDP loss shows as sample loss."""
    tport, uport = tcp_port(), udp_port()
    with ProxyProcess("udp", uport) as px, \
            _zenoh([f"tcp/127.0.0.1:{tport}", f"udp/127.0.0.1:{uport}"], [], **{"transport/unicast/max_links": "2"}) \
            as server:
        got: dict[int, int] = {}
        for i in range(20):
            server.declare_subscriber(f"t/k{i}", lambda s, i=i: got.__setitem__(i, got.get(i, 0) + 1))
        with _zenoh([], [f"tcp/127.0.0.1:{tport}", f"udp/127.0.0.1:{px.port}?rel=0"],
                    **{"transport/unicast/max_links": "2"}) as client:
            time.sleep(1.5)
            assert px.counters()["up"]["sent"] > 0  # the UDP link is up
            px.configure(up="loss=50%", down="loss=50%")
            pubs = [client.declare_publisher(f"t/k{i}", reliability=zenoh.Reliability.BEST_EFFORT) for i in range(20)]
            time.sleep(0.5)
            for _ in range(40):
                for p in pubs:
                    p.put(b"x")
                time.sleep(0.01)
            time.sleep(0.5)
            assert len(got) == 20  # every declaration arrived (over TCP)
            assert 0.2 < sum(got.values()) / 800 < 0.8  # the data went over the lossy UDP link
            assert px.counters()["up"]["dropped"] > 0


# --------------------------------------------------------------------------------------------------- TCP
class TcpEcho:
    def __init__(self) -> None:
        self.srv = socket.socket()
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen()
        self.port = self.srv.getsockname()[1]
        self.conns: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                c, _ = self.srv.accept()
            except OSError:
                return
            self.conns.append(c)
            threading.Thread(target=self._echo, args=(c,), daemon=True).start()

    @staticmethod
    def _echo(c: socket.socket) -> None:
        try:
            while data := c.recv(65536):
                c.sendall(data)
        except OSError:
            pass

    def close(self) -> None:
        self.srv.close()
        for c in self.conns:
            c.close()


def recv_exactly(s: socket.socket, n: int, timeout_s: float = 10.0) -> bytes:
    s.settimeout(timeout_s)
    buf = b""
    while len(buf) < n:
        part = s.recv(n - len(buf))
        if not part:
            break
        buf += part
    return buf


def test_tcp_proxy_delay_throttle_stall_cut_refuse():
    echo = TcpEcho()
    try:
        with TcpProxy(echo.port, up=TcpLink(delay_ms=40), down=TcpLink(delay_ms=10)) as px:
            s = socket.create_connection(("127.0.0.1", px.port))
            t0 = time.monotonic()
            s.sendall(b"ping")
            assert recv_exactly(s, 4) == b"ping"
            assert time.monotonic() - t0 >= 0.049
            # Throttle: 40 kB at 100 kB/s takes >= 0.4 s.
            px.configure(up=TcpLink(rate_bps=100_000), down=TcpLink())
            t0 = time.monotonic()
            s.sendall(b"z" * 40_000)
            assert recv_exactly(s, 40_000) == b"z" * 40_000
            assert time.monotonic() - t0 >= 0.38
            # Stall: nothing flows, the connection stays; then everything arrives.
            px.configure(up=TcpLink(), down=TcpLink())
            px.blackhole(True)
            s.sendall(b"held")
            s.settimeout(0.3)
            with pytest.raises(socket.timeout):
                s.recv(4)
            px.blackhole(False)
            assert recv_exactly(s, 4) == b"held"
            # Cut: both ends are reset.
            assert px.cut_all() == 1
            s.settimeout(2)
            with pytest.raises((ConnectionResetError, BrokenPipeError)):
                s.sendall(b"x")
                if not s.recv(1):
                    raise ConnectionResetError("closed")
            # Refuse: new connections die at once.
            px.refuse(True)
            s2 = socket.create_connection(("127.0.0.1", px.port))
            s2.settimeout(2)
            with pytest.raises((ConnectionResetError, BrokenPipeError)):
                if not s2.recv(1):
                    raise ConnectionResetError("closed")
            c = px.counters()
            assert c["accepted"] == 1 and c["cut"] == 1 and c["bytes_up"] >= 40_008
    finally:
        echo.close()


def test_tcp_link_items():
    assert parse_tcp_link("50ms+-5ms,rate=1M") == TcpLink(delay_ms=50, jitter_ms=5, rate_bps=1e6)
    assert parse_tcp_link("rate=200k").rate_bps == 200_000
    from teleserver.faults.spec import InjectSpecError

    with pytest.raises(InjectSpecError, match="need the UDP proxy"):
        parse_tcp_link("loss=5%")


def test_zenoh_reconnects_by_itself_after_the_tcp_proxy_cuts_the_link():
    from test_teleop_e2e import wait_for

    port = tcp_port()
    with _zenoh([f"tcp/127.0.0.1:{port}"], []) as server, ProxyProcess("tcp", port, up="10ms") as px:
        got: list[float] = []
        server.declare_subscriber("t/data", lambda s: got.append(time.monotonic()))
        with _zenoh([], [f"tcp/127.0.0.1:{px.port}"]) as client:
            pub = client.declare_publisher("t/data")
            wait_for(lambda: (pub.put(b"x"), got)[1], timeout_s=10, what="data through the proxy")
            assert px.cut_all() == 1
            t_cut = time.monotonic()
            n = len(got)
            wait_for(lambda: (pub.put(b"x"), time.sleep(0.02), len(got) > n)[2], timeout_s=15,
                     what="data again after the cut")
            reconnect_s = time.monotonic() - t_cut
            assert px.counters()["accepted"] >= 2
            print(f"zenoh reconnected {reconnect_s * 1e3:.0f} ms after the cut")


def test_proxy_process_cli_errors_are_reported():
    with ProxyProcess("udp", udp_port()) as px:
        with pytest.raises(RuntimeError, match="unknown key"):
            px.configure(up="loss=5%,colour=red")
        assert px.counters()["clients"] == 0


# ---------------------------------------------------------------------------------------------- netns
PAIR_SCRIPT = r"""
import json, sys, time, zenoh
role, me, peer = sys.argv[1], sys.argv[2], sys.argv[3]
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("listen/endpoints", json.dumps([f"tcp/{me}:7447"] if role == "server" else []))
c.insert_json5("connect/endpoints", json.dumps([] if role == "server" else [f"tcp/{peer}:7447"]))
c.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(c) as s:
    if role == "server":
        q = s.declare_queryable("t/ping", lambda q: q.reply("t/ping", b"pong"))
        time.sleep(float(sys.argv[4]))
    else:
        rtts = []
        end = time.monotonic() + 10
        while len(rtts) < 20 and time.monotonic() < end:
            t0 = time.monotonic()
            r = [x for x in s.get("t/ping", timeout=1.0) if x.ok is not None]
            if r:
                rtts.append((time.monotonic() - t0) * 1e3)
            time.sleep(0.05)
        print(json.dumps(rtts))
"""


def _pair_rtts(pair: NetnsPair) -> list[float]:
    server = pair.popen("a", [sys.executable, "-c", PAIR_SCRIPT, "server", pair.addr["a"], pair.addr["b"], "15"])
    try:
        time.sleep(1.0)
        out = pair.run("b", [sys.executable, "-c", PAIR_SCRIPT, "client", pair.addr["b"], pair.addr["a"]])
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        server.kill()
        server.wait(5)


def _serve_pair(pair: NetnsPair) -> str:
    """`teleserver serve` in namespace a, `teleclient` in namespace b connecting across the veth; the server's
    output (status lines every second)."""
    bindir = Path(sys.executable).parent
    server = pair.popen("a", [str(bindir / "teleserver"), "serve", "--no-cameras", "--listen",
                              f"tcp/{pair.addr['a']}:7447", "--duration", "9", "--print-every", "1"],
                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        time.sleep(2.0)
        client = pair.run("b", [str(bindir / "teleclient"), "--connect", f"tcp/{pair.addr['a']}:7447", "--listen",
                                f"tcp/{pair.addr['b']}:0", "--duration", "5", "--quiet"], timeout_s=30)
        assert client.returncode == 0, client.stdout + client.stderr
        out, _ = server.communicate(timeout=30)
        return out
    finally:
        if server.poll() is None:
            server.kill()
            server.wait(5)


def test_namespaces_and_veth_carry_a_server_client_pair():
    """The plumbing of the netem path, without netem: the real server and client in two network stacks."""
    ok, why = namespaces_available()
    if not ok:
        pytest.skip(why)
    with NetnsPair() as pair:
        rtts = _pair_rtts(pair)
        out = _serve_pair(pair)
    assert len(rtts) >= 10 and np.median(rtts) < 50
    assert "holder=operator-1" in out and "source=operator" in out, out


def test_netem_delay_and_loss_between_namespaces():
    """With netem (not on this kernel: skipped with the reason): 40 ms +- 5 ms and 2 % loss each way show in the
    round trip, and the server / client pair still works across."""
    ok, why = netem_available()
    if not ok:
        pytest.skip(why)
    link = NetemLink(delay_ms=40, jitter_ms=5, loss=0.02)
    with NetnsPair(a_to_b=link, b_to_a=link) as pair:
        rtts = _pair_rtts(pair)
        out = _serve_pair(pair)
    assert len(rtts) >= 10 and np.median(rtts) >= 75
    assert "holder=operator-1" in out and "source=operator" in out, out
    lat = [float(x) for x in re.findall(r"op->cmd p50=([0-9.]+)ms", out)]
    assert lat and max(lat) >= 40, out  # the client -> server leg includes netem's 40 ms


def test_netem_arguments():
    assert NetemLink(delay_ms=150, jitter_ms=40, loss=0.05).tc_args() == [
        "netem", "delay", "150ms", "40ms", "distribution", "normal", "loss", "5%"]
