"""The userspace UDP / TCP fault proxies (loopback only) and the netns + netem path (skipped without netem).

The proxies run on the wall clock. The tests wait for what must arrive (generously) instead of draining for a
fixed time, keep only the bounds that hold however late a thread runs (a delayed datagram is never early; a
blackholed one never arrives), and count the seeded link model's decisions exactly once everything has gone
through (a marker sent after the data, through the same in-order link, says when)."""

from __future__ import annotations

import json
import re
import signal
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

from teleserver.faults import ProxyProcess
from teleserver.faults.netns import NetemLink, NetnsPair, namespaces_available, netem_available
from teleserver.faults.shaper import ShaperConfig
from teleserver.faults.tcp_proxy import TcpLink, TcpProxy, parse_tcp_link
from teleserver.faults.udp_proxy import UdpProxy

from test_teleop_e2e import SPAWN_WAIT_S, WAIT_S, wait_for
from test_transport_and_clients import Lines

pytestmark = pytest.mark.realtime


@contextmanager
def proxy_process(kind: str, upstream_port: int, **kw):
    """A started ProxyProcess (a child interpreter: generous start-up time on a loaded machine), stopped after."""
    px = ProxyProcess(kind, upstream_port, **kw).start(timeout_s=SPAWN_WAIT_S)
    try:
        yield px
    finally:
        px.stop()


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


def recv_one(sock: socket.socket, timeout_s: float = WAIT_S) -> tuple[float, bytes]:
    """The next datagram and its arrival time (fails after a generous timeout)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            data = sock.recv(65535)
        except socket.timeout:
            continue
        return time.monotonic(), data
    raise AssertionError(f"no datagram within {timeout_s} s")


def nothing_waiting(sock: socket.socket) -> bool:
    """No datagram queued on the socket now (a check after the proxy says everything was sent or dropped)."""
    sock.setblocking(False)
    try:
        sock.recv(65535)
    except BlockingIOError:
        return True
    finally:
        sock.settimeout(0.05)
    return False


def all_sent(c: dict) -> bool:
    """Every datagram the direction scheduled is out: sent (or failed), none waiting in the proxy."""
    return c["sent"] + c["errors"] == c["received"] - c["dropped"] + c["duplicated"]


# --------------------------------------------------------------------------------------------------- UDP
def test_udp_proxy_delays_both_ways_and_keeps_one_upstream_socket_per_client():
    echo = UdpEcho()
    try:
        with UdpProxy(echo.port, up=ShaperConfig(delay_ms=30), down=ShaperConfig(delay_ms=20)) as px:
            a, b = client_socket(), client_socket()
            t0 = time.monotonic()
            a.sendto(b"from-a", ("127.0.0.1", px.port))
            b.sendto(b"from-b", ("127.0.0.1", px.port))
            ta, da = recv_one(a)
            tb, db = recv_one(b)
            assert (da, db) == (b"from-a", b"from-b")
            wait_for(lambda: all_sent(px.counters()["down"]), what="the proxy done")
            assert nothing_waiting(a) and nothing_waiting(b)  # one answer each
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


def _through(px: UdpProxy, echo: UdpEcho, n: int) -> dict:
    """Wait until the proxy has read all n datagrams and sent what its link model kept, and the echo has them."""
    wait_for(lambda: px.counters()["up"]["received"] >= n, what=f"the proxy to read {n} datagrams")
    wait_for(lambda: all_sent(px.counters()["up"]), what="the proxy to send what it kept")
    c = px.counters()["up"]
    wait_for(lambda: len(echo.got) >= c["sent"], what="the echo to receive them")
    return c


def test_udp_proxy_loss_duplication_reordering_are_seeded_packet_faults():
    echo = UdpEcho()
    try:
        # A held-back datagram waits 200 ms: every datagram read meanwhile overtakes it, however slowly this
        # test sends them (the pace below only spares the proxy's socket buffer).
        up = ShaperConfig(delay_ms=5, loss=0.2, duplicate=0.1, reorder=0.1, reorder_ms=200, seed=11)
        with UdpProxy(echo.port, up=up) as px:
            s = client_socket()
            for k in range(400):
                s.sendto(b"%04d" % k, ("127.0.0.1", px.port))
                time.sleep(0.002)
            c = _through(px, echo, 400)
            seqs = [int(d) for _, d, _ in echo.got]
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
            c2 = _through(px, echo, 400)
            assert (c2["dropped"], c2["duplicated"], c2["reordered"]) == (c["dropped"], c["duplicated"],
                                                                          c["reordered"])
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
            wait_for(lambda: px.counters()["up"]["received"] == 1, what="the proxy to read it")
            assert px.counters()["up"]["dropped"] == 1 and px.counters()["up"]["sent"] == 0  # gone for good
            px.blackhole(False)
            s.sendto(b"y", ("127.0.0.1", px.port))
            assert recv_one(s)[1] == b"y"
            wait_for(lambda: all_sent(px.counters()["down"]), what="the proxy done")
            assert nothing_waiting(s) and echo.got and [d for _, d, _ in echo.got] == [b"y"]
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
    with proxy_process("udp", port, up="20ms", down="20ms") as px, \
            _zenoh([f"udp/127.0.0.1:{port}"], []) as server:
        got: list[bytes] = []
        server.declare_subscriber("t/data", lambda s: got.append(s.payload.to_bytes()))
        server.declare_queryable("t/ping", lambda q: q.reply("t/ping", b"pong"))
        with _zenoh([], [f"udp/127.0.0.1:{px.port}"]) as client:
            wait_for(lambda: list(client.info.peers_zid()), what="the UDP session")
            pub = client.declare_publisher("t/data")
            querier = client.declare_querier("t/ping")
            wait_for(lambda: pub.matching_status.matching and querier.matching_status.matching,
                     what="the server's subscriber and queryable declared to the client")
            querier.undeclare()
            t0 = time.monotonic()
            replies = list(client.get("t/ping", timeout=WAIT_S))
            rtt = time.monotonic() - t0
            assert replies and replies[0].ok.payload.to_bytes() == b"pong"
            assert rtt >= 0.039  # 20 ms each way, never less
            px.configure(up="loss=30%")
            for _ in range(300):
                pub.put(b"x")
                time.sleep(0.004)
            # Then markers until one arrives: the link keeps order (loss only), so every data sample that survived
            # is in by then (a marker may be lost too: hence several).
            wait_for(lambda: (pub.put(b"end"), time.sleep(0.02), b"end" in got)[2], what="a marker through")
            c = px.counters()
            assert c["up"]["dropped"] > 0 and c["clients"] == 1
            data = got[:got.index(b"end")]
            assert 0 < len(data) < 300  # the proxy's loss shows as lost samples
            assert 0.4 < len(data) / 300 < 0.95  # ~30 % of the datagrams, a put each at this pace (a few batched)
            # Blackholed: nothing goes through any more, however long we look: the proxy drops what it reads.
            px.blackhole(True)
            c1 = px.counters()["up"]
            blackholed = lambda: px.counters()["up"]["dropped"] >= c1["dropped"] + 20  # noqa: E731
            wait_for(lambda: (pub.put(b"y"), time.sleep(0.01), blackholed())[2], what="20 datagrams blackholed")
            c2 = px.counters()["up"]
            assert c2["sent"] == c1["sent"] and b"y" not in got
            with pytest.raises(RuntimeError, match="unknown command"):
                px.command("explode")


def test_zenoh_multilink_keeps_declarations_on_tcp_and_best_effort_data_on_lossy_udp():
    """Zenoh has no retransmission on UDP: over a UDP-only link a lost declaration is lost for good (a
    subscriber that never gets data). With two links (TCP + `udp/...?rel=0`, max_links 2) declarations go over
    TCP and best-effort publications over UDP: every subscription works and the UDP loss shows as sample loss."""
    tport, uport = tcp_port(), udp_port()
    with proxy_process("udp", uport) as px, \
            _zenoh([f"tcp/127.0.0.1:{tport}", f"udp/127.0.0.1:{uport}"], [], **{"transport/unicast/max_links": "2"}) \
            as server:
        got: dict[int, int] = {}
        ended: list[bytes] = []
        for i in range(20):
            server.declare_subscriber(f"t/k{i}", lambda s, i=i: got.__setitem__(i, got.get(i, 0) + 1))
        server.declare_subscriber("t/end", lambda s: ended.append(s.payload.to_bytes()))
        with _zenoh([], [f"tcp/127.0.0.1:{tport}", f"udp/127.0.0.1:{px.port}?rel=0"],
                    **{"transport/unicast/max_links": "2"}) as client:
            wait_for(lambda: px.counters()["up"]["sent"] > 0, what="the UDP link up")
            px.configure(up="loss=50%", down="loss=50%")
            best = zenoh.Reliability.BEST_EFFORT
            pubs = [client.declare_publisher(f"t/k{i}", reliability=best) for i in range(20)]
            end = client.declare_publisher("t/end", reliability=best)
            wait_for(lambda: all(p.matching_status.matching for p in (*pubs, end)),
                     what="every subscriber declared to the client (over TCP)")
            for _ in range(40):
                for p in pubs:
                    p.put(b"x")
                time.sleep(0.01)
            # Markers on the same lossy, in-order link until one arrives: every surviving sample is in by then.
            wait_for(lambda: (end.put(b"end"), time.sleep(0.02), ended)[2], what="a marker through")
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


def recv_exactly(s: socket.socket, n: int, timeout_s: float = WAIT_S) -> bytes:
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
            s.settimeout(WAIT_S)
            with pytest.raises((ConnectionResetError, BrokenPipeError)):
                s.sendall(b"x")
                if not s.recv(1):
                    raise ConnectionResetError("closed")
            # Refuse: new connections die at once.
            px.refuse(True)
            s2 = socket.create_connection(("127.0.0.1", px.port))
            s2.settimeout(WAIT_S)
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
    port = tcp_port()
    with _zenoh([f"tcp/127.0.0.1:{port}"], []) as server, proxy_process("tcp", port, up="10ms") as px:
        got: list[float] = []
        server.declare_subscriber("t/data", lambda s: got.append(time.monotonic()))
        with _zenoh([], [f"tcp/127.0.0.1:{px.port}"]) as client:
            pub = client.declare_publisher("t/data")
            wait_for(lambda: (pub.put(b"x"), time.sleep(0.02), got)[2], what="data through the proxy")
            assert px.cut_all() == 1
            t_cut = time.monotonic()
            n = len(got)
            wait_for(lambda: (pub.put(b"x"), time.sleep(0.02), len(got) > n)[2], timeout_s=2 * WAIT_S,
                     what="data again after the cut")
            reconnect_s = time.monotonic() - t_cut
            assert px.counters()["accepted"] >= 2
            print(f"zenoh reconnected {reconnect_s * 1e3:.0f} ms after the cut")


def test_proxy_process_cli_errors_are_reported():
    with proxy_process("udp", udp_port()) as px:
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
        print("ready", flush=True)
        time.sleep(float(sys.argv[4]))
    else:
        rtts = []
        end = time.monotonic() + 60  # generous: until 20 answers (the first may wait for the session)
        while len(rtts) < 20 and time.monotonic() < end:
            t0 = time.monotonic()
            r = [x for x in s.get("t/ping", timeout=1.0) if x.ok is not None]
            if r:
                rtts.append((time.monotonic() - t0) * 1e3)
            time.sleep(0.05)
        print(json.dumps(rtts))
"""


def _sigint_default() -> None:
    """In the child before exec: SIGINT as in a terminal (a run started in the background passes it ignored)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _pair_rtts(pair: NetnsPair) -> list[float]:
    server = pair.popen("a", [sys.executable, "-c", PAIR_SCRIPT, "server", pair.addr["a"], pair.addr["b"], "300"],
                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        Lines(server).wait("ready")
        out = pair.run("b", [sys.executable, "-c", PAIR_SCRIPT, "client", pair.addr["b"], pair.addr["a"]],
                       timeout_s=2 * SPAWN_WAIT_S)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        server.kill()
        server.wait(5)


def _serve_pair(pair: NetnsPair) -> str:
    """`teleserver serve` in namespace a, `teleclient` in namespace b connecting across the veth, until the
    server's status line (every second) shows the client driving; the server's output."""
    bindir = Path(sys.executable).parent
    kw = dict(stdout=subprocess.PIPE, stderr=subprocess.STDOUT, preexec_fn=_sigint_default)
    # Across two network namespaces of their own, unsecured on purpose: --insecure (transport/exposure.py).
    server = pair.popen("a", [str(bindir / "teleserver"), "serve", "--no-cameras", "--listen",
                              f"tcp/{pair.addr['a']}:7447", "--print-every", "1", "--insecure"], **kw)
    client = None
    try:
        out = Lines(server)
        out.wait("serving robot")
        client = pair.popen("b", [str(bindir / "teleclient"), "--connect", f"tcp/{pair.addr['a']}:7447", "--listen",
                                  f"tcp/{pair.addr['b']}:0", "--quiet", "--insecure"], **kw)
        client_out = Lines(client)
        assert sum("WARNING --insecure" in ln for ln in out.lines) == 1  # said once
        out.wait("holder=operator-1", "source=operator")
        client.send_signal(signal.SIGINT)
        assert client.wait(SPAWN_WAIT_S) == 0, client_out.text()
        server.send_signal(signal.SIGINT)
        assert server.wait(SPAWN_WAIT_S) == 0, out.text()
        return out.text()
    finally:
        for p in (client, server):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(5)


def test_namespaces_and_veth_carry_a_server_client_pair():
    """The plumbing of the netem path, without netem: the real server and client in two network stacks."""
    ok, why = namespaces_available()
    if not ok:
        pytest.skip(why)
    with NetnsPair() as pair:
        rtts = _pair_rtts(pair)
        out = _serve_pair(pair)
    assert len(rtts) >= 10  # (how fast loopback answers on a loaded machine is no test's business)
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
