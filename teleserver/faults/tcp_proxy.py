"""A userspace TCP proxy on loopback for Zenoh's TCP links: per-direction delay (+ jitter, order kept: it is a
byte stream), a throttle (bytes/s), real segment loss (`segloss`: the kernel drops that share of the TCP segments
arriving at the proxy's sockets, handshake included, and the sender's TCP retransmits them), a stall (`blackhole`:
bytes are held, the connection stays up, as in a partition that heals) and cutting every connection on demand
(`cut_all`: both ends get a reset, as when a route goes away).

    server:  listen tcp/127.0.0.1:SERVER
    proxy:   TcpProxy(upstream_port=SERVER, up=TcpLink(delay_ms=50), down=TcpLink(rate_bps=1e6)) -> proxy.port
    client:  connect tcp/127.0.0.1:PROXY

Each accepted connection gets its own upstream connection and two pumps (a reader and a writer thread per
direction).

Segment loss without netem: a classic-BPF socket filter (SO_ATTACH_FILTER, no privileges needed) that drops a
random share of the incoming packets runs in the kernel's TCP receive path before TCP sees them, so a dropped
segment is lost for TCP exactly as on a lossy network: the peer's kernel retransmits it (RTO >= 200 ms, fast
retransmit / RACK when later segments arrive), and the byte stream waits for it. Up loss is applied on the
listening socket (inherited by every accepted connection: client -> proxy segments, the client's SYN included),
down loss on each upstream socket before it connects (server -> proxy segments, the server's SYN-ACK included).
The kernel's random numbers decide: the loss is not seeded and not counted per segment.
"""

from __future__ import annotations

import collections
import ctypes
import logging
import math
import random
import socket
import struct
import threading
import time
from dataclasses import dataclass

from teleserver.faults.udp_proxy import check_loopback

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TcpLink:
    """One direction: delay_ms [ms] plus a uniform jitter in [-jitter_ms, +jitter_ms] [ms] per read chunk (bytes
    never overtake each other); rate_bps: throttle in bytes per second (None: unlimited); segment_loss: probability
    [0, 1] that a TCP segment of this direction is dropped by the kernel on arrival at the proxy (retransmitted by
    the sender's TCP, so no byte is lost: see the module docstring)."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    rate_bps: float | None = None
    seed: int = 0
    segment_loss: float = 0.0

    def __post_init__(self) -> None:
        for name in ("delay_ms", "jitter_ms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 60_000):
                raise ValueError(f"{name} must be in [0, 60000] ms, got {v}")
        if self.rate_bps is not None and not (math.isfinite(self.rate_bps) and self.rate_bps >= 100):
            raise ValueError(f"rate_bps must be >= 100 bytes/s (or None), got {self.rate_bps}")
        if not (math.isfinite(self.segment_loss) and 0.0 <= self.segment_loss <= 1.0):
            raise ValueError(f"segment_loss is a probability in [0, 1], got {self.segment_loss}")


SO_ATTACH_FILTER, SO_DETACH_FILTER = 26, 27  # Linux <asm-generic/socket.h>
_SKF_AD_RANDOM = (-0x1000 + 56) & 0xFFFFFFFF  # SKF_AD_OFF + SKF_AD_RANDOM: "ld rand" (a random u32)
_BPF_LD_W_ABS, _BPF_JGE_K, _BPF_RET_K = 0x20, 0x35, 0x06


def set_segment_loss(sock: socket.socket, loss: float) -> None:
    """Drop `loss` of the packets arriving at `sock` in the kernel (a random-drop socket filter); 0 removes it.
    On a TCP socket that is real segment loss: the peer retransmits. Raises OSError where the kernel has no
    socket filters (not Linux)."""
    if loss <= 0.0:
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_DETACH_FILTER, 0)
        except OSError:
            pass  # none attached
        return
    keep_from = min(int(loss * 2**32), 2**32 - 1)  # keep the packet when rand >= keep_from
    prog = [(_BPF_LD_W_ABS, 0, 0, _SKF_AD_RANDOM),
            (_BPF_JGE_K, 0, 1, keep_from),  # jt: next (keep), jf: skip one (drop)
            (_BPF_RET_K, 0, 0, 0xFFFFFFFF),
            (_BPF_RET_K, 0, 0, 0)]
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *i) for i in prog))
    fprog = struct.pack("HL", len(prog), ctypes.addressof(code))  # struct sock_fprog; the kernel copies it
    sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)


@dataclass
class TcpCounters:
    """accepted / active / cut / failed (upstream connect failed) connections; bytes forwarded each way; the
    longest time a chunk waited in the proxy [ms]."""

    accepted: int = 0
    active: int = 0
    cut: int = 0
    failed: int = 0
    bytes_up: int = 0
    bytes_down: int = 0
    delayed_max_ms: float = 0.0


def _reset(sock: socket.socket) -> None:
    """Close with a TCP reset (SO_LINGER 0), so the peer sees the connection die at once."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    except OSError:
        pass
    try:
        sock.close()
    except OSError:
        pass


class _Pump:
    """One direction of one connection: a reader queues (release time, chunk), a writer sends when due."""

    def __init__(self, proxy: "TcpProxy", conn: "_Conn", up: bool) -> None:
        self.proxy, self.conn, self.up = proxy, conn, up
        self.src, self.dst = (conn.client, conn.upstream) if up else (conn.upstream, conn.client)
        self._q: collections.deque[tuple[float, float, bytes]] = collections.deque()
        self._cv = threading.Condition()
        self._eof = False
        self._last = 0.0
        self._rng = random.Random(proxy.link(up).seed)
        self.threads = [threading.Thread(target=self._read, daemon=True, name="tcp-proxy-read"),
                        threading.Thread(target=self._write, daemon=True, name="tcp-proxy-write")]

    def _read(self) -> None:
        try:
            while True:
                data = self.src.recv(65536)
                if not data:
                    break
                now = time.monotonic()
                link = self.proxy.link(self.up)
                t = now + max(0.0, link.delay_ms + (2 * self._rng.random() - 1) * link.jitter_ms) / 1e3
                with self._cv:
                    self._last = t = max(t, self._last)  # a stream: never reorder
                    self._q.append((t, now, data))
                    self._cv.notify()
        except OSError:
            pass
        with self._cv:
            self._eof = True
            self._cv.notify()

    def _write(self) -> None:
        try:
            while True:
                with self._cv:
                    while not self._q and not self._eof:
                        self._cv.wait(0.1)
                    if not self._q:
                        break
                    t, t0, data = self._q[0]
                    wait = t - time.monotonic()
                    if wait > 0 or self.proxy.stalled:
                        self._cv.wait(0.01 if self.proxy.stalled else wait)
                        continue
                    self._q.popleft()
                rate = self.proxy.link(self.up).rate_bps
                if rate is None:
                    self.dst.sendall(data)
                for i in range(0, len(data) if rate else 0, 4096):
                    part = data[i:i + 4096]
                    time.sleep(len(part) / rate)  # its serialization time on a link of `rate` bytes/s
                    self.dst.sendall(part)
                self.proxy._sent(self.up, len(data), (time.monotonic() - t0) * 1e3)
        except OSError:
            pass
        try:
            self.dst.shutdown(socket.SHUT_WR)  # pass the end of stream on
        except OSError:
            pass
        self.proxy._pump_done(self.conn)


@dataclass(eq=False)
class _Conn:
    client: socket.socket
    upstream: socket.socket
    pumps_done: int = 0


class TcpProxy:
    """Accepts on `host:port` (0: a free port, see `.port`) and forwards to `host:upstream_port`."""

    def __init__(self, upstream_port: int, up: TcpLink | None = None, down: TcpLink | None = None,
                 port: int = 0, host: str = "127.0.0.1") -> None:
        self.host = check_loopback(host)
        self.upstream = (host, upstream_port)
        self._links = {True: up or TcpLink(), False: down or TcpLink()}
        self._lock = threading.Lock()
        self.stats = TcpCounters()
        self.stalled = False
        self.refusing = False
        self._conns: list[_Conn] = []
        self._srv = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind((host, port))
        if self._links[True].segment_loss:
            set_segment_loss(self._srv, self._links[True].segment_loss)  # before listen: the first SYN can be lost too
        self._srv.listen(64)
        self.port: int = self._srv.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, name=f"tcp-proxy-{self.port}", daemon=True)

    def link(self, up: bool) -> TcpLink:
        return self._links[up]

    # -- control -----------------------------------------------------------------------------------------
    def start(self) -> "TcpProxy":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        try:
            self._srv.close()
        except OSError:
            pass
        self.cut_all()
        self._thread.join(2.0)

    def configure(self, up: TcpLink | None = None, down: TcpLink | None = None) -> None:
        """New delay / rate / loss from now on (chunks already queued keep their release times; a new loss
        applies to the open connections too)."""
        with self._lock:
            if up is not None:
                self._links[True] = up
            if down is not None:
                self._links[False] = down
            conns = list(self._conns)
        if up is not None:
            for sock in (self._srv, *(c.client for c in conns)):
                set_segment_loss(sock, up.segment_loss)
        if down is not None:
            for c in conns:
                set_segment_loss(c.upstream, down.segment_loss)

    def blackhole(self, on: bool = True) -> None:
        """Hold every byte (both ways) while on; the connections stay open and the bytes flow when it ends."""
        self.stalled = on

    def refuse(self, on: bool = True) -> None:
        """While on, new connections are reset at once (the server looks down; cut_all + refuse = an outage)."""
        self.refusing = on

    def cut_all(self) -> int:
        """Reset every connection now (both sides); returns how many were cut."""
        with self._lock:
            conns, self._conns = self._conns, []
            self.stats.cut += len(conns)
            self.stats.active = 0
        for c in conns:
            _reset(c.client)
            _reset(c.upstream)
        return len(conns)

    def counters(self) -> dict[str, float]:
        with self._lock:
            return dict(vars(self.stats))

    def __enter__(self) -> "TcpProxy":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- internals ---------------------------------------------------------------------------------------
    def _pump_done(self, conn: _Conn) -> None:
        with self._lock:
            conn.pumps_done += 1
            if conn.pumps_done < 2 or conn not in self._conns:
                return
            self._conns.remove(conn)
            self.stats.active -= 1
        conn.client.close()
        conn.upstream.close()

    def _sent(self, up: bool, n: int, waited_ms: float) -> None:
        with self._lock:
            if up:
                self.stats.bytes_up += n
            else:
                self.stats.bytes_down += n
            self.stats.delayed_max_ms = max(self.stats.delayed_max_ms, waited_ms)

    def _connect_upstream(self) -> socket.socket:
        """A connection to the server, its down loss attached before the handshake (a lost SYN-ACK costs the
        kernel's 1 s SYN retry, hence the long timeout)."""
        sock = socket.socket(self._srv.family, socket.SOCK_STREAM)
        try:
            loss = self._links[False].segment_loss
            if loss:
                set_segment_loss(sock, loss)
            sock.settimeout(10.0 if loss else 2.0)
            sock.connect(self.upstream)
            sock.settimeout(None)
        except OSError:
            sock.close()
            raise
        return sock

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._srv.accept()
            except OSError:
                return
            if self.refusing:
                _reset(client)
                continue
            try:
                upstream = self._connect_upstream()
            except OSError as e:
                log.debug("tcp proxy %d: upstream connect failed: %s", self.port, e)
                with self._lock:
                    self.stats.failed += 1
                _reset(client)
                continue
            for s in (client, upstream):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = _Conn(client, upstream)
            with self._lock:
                self.stats.accepted += 1
                self.stats.active += 1
                self._conns.append(conn)
            for pump in (_Pump(self, conn, True), _Pump(self, conn, False)):
                for t in pump.threads:
                    t.start()


def parse_tcp_link(items: str, where: str = "link", seed: int = 0) -> TcpLink:
    """`DELAY[+-JITTER][,rate=N[k|M]][,segloss=P]` (rate in bytes/s; segloss: kernel segment loss, 5% or 0.05,
    retransmitted by TCP), e.g. `50ms+-5ms,rate=1M` or `segloss=20%`."""
    from teleserver.faults.spec import InjectSpecError, _delay_item, _probability

    fields: dict[str, object] = {"seed": seed}
    for item in (i.strip() for i in items.split(",") if i.strip()):
        key, eq, value = item.partition("=")
        if not eq:
            _delay_item(item, fields, where)
        elif key.strip() == "rate":
            v = value.strip()
            mult = {"k": 1e3, "K": 1e3, "M": 1e6}.get(v[-1:], 1.0)
            try:
                fields["rate_bps"] = float(v[:-1] if mult != 1.0 else v) * mult
            except ValueError:
                raise InjectSpecError(f"{where} rate: {value!r} is not bytes/s (e.g. 200k, 1M)") from None
        elif key.strip() == "segloss":
            fields["segment_loss"] = _probability(value, f"{where} segloss")
        else:
            raise InjectSpecError(f"{where}: TCP links take DELAY[+-JITTER], rate=BYTES_PER_S and segloss=P only, "
                                  f"got {item!r} (TCP loses no bytes: message loss, duplication and reordering "
                                  "need the UDP proxy; segloss=P drops segments that TCP then retransmits)")
    try:
        return TcpLink(**fields)  # type: ignore[arg-type]
    except ValueError as e:
        raise InjectSpecError(f"{where}: {e}") from e


def main(argv: list[str] | None = None) -> int:
    from teleserver.faults.udp_proxy import proxy_arg_parser, run_proxy_cli

    p = proxy_arg_parser("tcp_proxy", "TCP fault proxy for Zenoh tcp/ endpoints, e.g. --up 50ms+-5ms,rate=1M")
    args = p.parse_args(argv)
    proxy = TcpProxy(args.upstream, up=parse_tcp_link(args.up, "up", 1), down=parse_tcp_link(args.down, "down", 2),
                     port=args.port, host=args.host).start()

    def configure(words: list[str]) -> str:
        direction, items = words[0], " ".join(words[1:])
        if direction not in ("up", "down"):
            raise ValueError("configure up|down ITEMS")
        proxy.configure(**{direction: parse_tcp_link(items, direction, 1 if direction == "up" else 2)})
        return f"{direction} link: {items}"

    handlers = {
        "counters": lambda w: proxy.counters(),
        "blackhole": lambda w: proxy.blackhole(bool(int(w[0]))) or f"blackhole {w[0]}",
        "refuse": lambda w: proxy.refuse(bool(int(w[0]))) or f"refuse {w[0]}",
        "cut": lambda w: proxy.cut_all(),
        "configure": configure,
    }
    run_proxy_cli(proxy, handlers, args.commands, args.duration, args.print_every)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
