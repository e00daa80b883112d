"""A userspace UDP proxy on loopback: real packet delay, jitter, loss, duplication and reordering for Zenoh's UDP
transport, below the application.

    server:  listen udp/127.0.0.1:SERVER
    proxy:   UdpProxy(upstream_port=SERVER, up=ShaperConfig(...), down=ShaperConfig(...))  -> proxy.port
    client:  connect udp/127.0.0.1:PROXY

Datagrams from a client address go out to the server from an upstream socket of their own (so the server sees
one peer per client), and the server's answers go back to that client from the proxy's port. `up` shapes client
-> server, `down` server -> client. One thread runs everything (a selector and a heap of release times).

Zenoh has no hop-to-hop retransmission on UDP: a lost datagram is lost for Zenoh too (data, declarations,
keep-alives, query replies alike).
"""

from __future__ import annotations

import heapq
import ipaddress
import logging
import math
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from teleserver.faults.shaper import LinkModel, ShaperConfig

if TYPE_CHECKING:
    import argparse

log = logging.getLogger(__name__)

MAX_DATAGRAM = 65535


def check_loopback(host: str) -> str:
    """`host` if it is a loopback address (127.0.0.0/8, ::1); the proxies refuse anything else."""
    try:
        ok = ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"{host!r} is not a loopback address: the fault proxies only run on loopback")
    return host


@dataclass
class DirectionCounters:
    """received: datagrams read; sent: datagrams written (duplicates included); dropped / duplicated /
    reordered: the link model's decisions; bytes: payload bytes sent; errors: send failures; delayed_max_ms:
    the longest receive-to-send time [ms]."""

    received: int = 0
    sent: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    bytes: int = 0
    errors: int = 0
    delayed_max_ms: float = 0.0


class _Direction:
    def __init__(self, config: ShaperConfig) -> None:
        self.model = LinkModel(config)
        self.stats = DirectionCounters()

    def decide(self, now: float) -> tuple[float, ...]:
        m = self.model
        d0, u0, r0 = m.dropped, m.duplicated, m.reordered
        times = m.decide(now)
        s = self.stats
        s.received += 1
        s.dropped += m.dropped - d0
        s.duplicated += m.duplicated - u0
        s.reordered += m.reordered - r0
        return times


class UdpProxy:
    """Forwards datagrams between clients on `host:port` and the server on `host:upstream_port`.

    port: the proxy's own port (0 picks a free one; read `.port` after start()). idle_timeout_s: forget a client
    address (and close its upstream socket) after this long without traffic either way [s]. `blackhole(True)`
    drops everything both ways (a network partition); `configure()` changes the links while running.
    """

    def __init__(self, upstream_port: int, up: ShaperConfig | None = None, down: ShaperConfig | None = None,
                 port: int = 0, host: str = "127.0.0.1", idle_timeout_s: float = 60.0) -> None:
        self.host = check_loopback(host)
        self.upstream = (host, upstream_port)
        self._lock = threading.Lock()
        self._up = _Direction(up or ShaperConfig())
        self._down = _Direction(down or ShaperConfig())
        self._blackhole = False
        self.idle_timeout_s = idle_timeout_s
        self._sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self._sock.setblocking(False)
        self.port: int = self._sock.getsockname()[1]
        self._clients: dict[tuple[str, int], socket.socket] = {}  # client address -> its upstream socket
        self._last_seen: dict[tuple[str, int], float] = {}
        self._heap: list[tuple[float, int, float, socket.socket, bytes, tuple[str, int], bool]] = []
        self._n = 0
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"udp-proxy-{self.port}", daemon=True)

    # -- control -----------------------------------------------------------------------------------------
    def start(self) -> "UdpProxy":
        self._sel.register(self._sock, selectors.EVENT_READ, None)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._wake()
        if self._thread.is_alive():
            self._thread.join(2.0)
        for s in (*self._clients.values(), self._sock, self._wake_r, self._wake_w):
            s.close()
        self._sel.close()

    def configure(self, up: ShaperConfig | None = None, down: ShaperConfig | None = None) -> None:
        """New link models from now on (counters are kept)."""
        with self._lock:
            if up is not None:
                self._up.model = LinkModel(up)
            if down is not None:
                self._down.model = LinkModel(down)

    def blackhole(self, on: bool = True) -> None:
        """Drop every datagram both ways while on (counted as dropped)."""
        with self._lock:
            self._blackhole = on

    def counters(self) -> dict[str, object]:
        with self._lock:
            return {"up": dict(vars(self._up.stats)), "down": dict(vars(self._down.stats)),
                    "clients": len(self._clients)}

    def __enter__(self) -> "UdpProxy":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the loop ----------------------------------------------------------------------------------------
    def _wake(self) -> None:
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    def _upstream_for(self, client: tuple[str, int]) -> socket.socket:
        s = self._clients.get(client)
        if s is None:
            s = socket.socket(self._sock.family, socket.SOCK_DGRAM)
            s.bind((self.host, 0))
            s.setblocking(False)  # not connect()ed: ICMP "port unreachable" while the server is down is ignored
            self._clients[client] = s
            self._sel.register(s, selectors.EVENT_READ, client)
            log.debug("udp proxy %d: new client %s via %s", self.port, client, s.getsockname())
        return s

    def _schedule(self, direction: _Direction, out: socket.socket, data: bytes, dest: tuple[str, int],
                  up: bool) -> None:
        now = time.monotonic()
        with self._lock:
            if self._blackhole:
                direction.stats.received += 1
                direction.stats.dropped += 1
                return
            for t in direction.decide(now):
                self._n += 1
                heapq.heappush(self._heap, (t, self._n, now, out, data, dest, up))

    def _read(self, sock: socket.socket, client: tuple[str, int] | None) -> None:
        for _ in range(256):  # drain what is there, but let sends happen between bursts
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # e.g. ECONNREFUSED reported on some kernels: nothing to forward
                log.debug("udp proxy %d: recv: %s", self.port, e)
                return
            now = time.monotonic()
            if client is None:  # from a client, to the server
                self._last_seen[addr] = now
                self._schedule(self._up, self._upstream_for(addr), data, self.upstream, True)
            elif addr == self.upstream:  # from the server, back to its client
                self._last_seen[client] = now
                self._schedule(self._down, self._sock, data, client, False)

    def _send_due(self) -> float | None:
        """Send every datagram due; the seconds until the next one (None if none is waiting)."""
        while True:
            with self._lock:
                if not self._heap:
                    return None
                wait = self._heap[0][0] - time.monotonic()
                if wait > 0:
                    return wait
                _, _, t0, out, data, dest, up = heapq.heappop(self._heap)
                stats = self._up.stats if up else self._down.stats
            try:
                out.sendto(data, dest)
            except OSError as e:  # closed socket (client forgotten), buffer full, server down
                with self._lock:
                    stats.errors += 1
                log.debug("udp proxy %d: send to %s: %s", self.port, dest, e)
                continue
            with self._lock:
                stats.sent += 1
                stats.bytes += len(data)
                stats.delayed_max_ms = max(stats.delayed_max_ms, (time.monotonic() - t0) * 1e3)

    def _forget_idle(self) -> None:
        now = time.monotonic()
        for client, seen in list(self._last_seen.items()):
            if now - seen > self.idle_timeout_s:
                s = self._clients.pop(client, None)
                self._last_seen.pop(client, None)
                if s is not None:
                    self._sel.unregister(s)
                    s.close()

    def _run(self) -> None:
        next_gc = time.monotonic() + 1.0
        while not self._stop.is_set():
            wait = self._send_due()
            timeout = 0.1 if wait is None else min(wait, 0.1)
            for key, _ in self._sel.select(timeout):
                if key.data == "wake":
                    try:
                        self._wake_r.recv(4096)
                    except OSError:
                        pass
                    continue
                self._read(key.fileobj, key.data)  # type: ignore[arg-type]
            if time.monotonic() >= next_gc:
                self._forget_idle()
                next_gc = time.monotonic() + 1.0


def run_proxy_cli(proxy: Any, handlers: dict[str, Callable[[list[str]], Any]], commands: bool,
                  duration_s: float | None, print_every_s: float) -> None:
    """Run a started proxy until Ctrl-C / SIGTERM / `quit` / `duration_s`; print its counters now and then."""
    import json
    import signal

    from teleserver.stop_signals import stop_on
    import sys

    from teleserver.faults import command_loop

    stop = threading.Event()
    stop_on(stop, signal.SIGTERM)
    print(f"ready {proxy.port}", flush=True)
    if commands:
        threading.Thread(target=command_loop, args=(handlers, sys.stdin, sys.stdout, stop), daemon=True).start()
    end = None if duration_s is None else time.monotonic() + duration_s
    next_print = time.monotonic() + print_every_s if print_every_s > 0 else math.inf
    try:
        while not stop.is_set() and (end is None or time.monotonic() < end):
            stop.wait(0.1)
            if time.monotonic() >= next_print:
                print(json.dumps(proxy.counters()), file=sys.stderr, flush=True)
                next_print += print_every_s
    except KeyboardInterrupt:
        pass
    finally:
        proxy.stop()


def proxy_arg_parser(prog: str, description: str) -> "argparse.ArgumentParser":
    import argparse

    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--upstream", type=int, required=True, help="the server's loopback port")
    p.add_argument("--port", type=int, default=0, help="the proxy's loopback port (0: a free one, printed)")
    p.add_argument("--host", default="127.0.0.1", help="loopback address of both (default 127.0.0.1)")
    p.add_argument("--up", default="", help="client -> server link ITEMS")
    p.add_argument("--down", default="", help="server -> client link ITEMS")
    p.add_argument("--commands", action="store_true", help="read commands on stdin (counters, blackhole 1, ...)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--print-every", type=float, default=0.0, help="print counters to stderr every N s (0: never)")
    return p


def main(argv: list[str] | None = None) -> int:
    from teleserver.faults.spec import parse_link

    p = proxy_arg_parser("udp_proxy", "UDP fault proxy for Zenoh udp/ endpoints, e.g. --up 150ms+-40ms,loss=5%")
    args = p.parse_args(argv)
    up = parse_link(args.up, "up", seed=1) if args.up else ShaperConfig()
    down = parse_link(args.down, "down", seed=2) if args.down else ShaperConfig()
    proxy = UdpProxy(args.upstream, up=up, down=down, port=args.port, host=args.host).start()

    def configure(words: list[str]) -> str:
        direction, items = words[0], " ".join(words[1:])
        if direction not in ("up", "down"):
            raise ValueError("configure up|down ITEMS")
        cfg = parse_link(items, direction, seed=1 if direction == "up" else 2)
        proxy.configure(**{direction: cfg})
        return f"{direction} link: {items}"

    handlers: dict[str, Callable[[list[str]], Any]] = {
        "counters": lambda w: proxy.counters(),
        "blackhole": lambda w: proxy.blackhole(bool(int(w[0]))) or f"blackhole {w[0]}",
        "configure": configure,
    }
    run_proxy_cli(proxy, handlers, args.commands, args.duration, args.print_every)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
