"""The shim's side of the headset link: one port serving the page (HTTPS) and its WebSocket (`/ws`, WSS).

Runs its own asyncio loop on a thread ("webxr-server"); the handler's callbacks run on that thread and must not
block. Outgoing data is latest-value: the newest camera JPEG (sent at most `camera_hz`, and skipped while the
socket's send buffer is backed up, so a slow Wi-Fi link never builds a queue), the newest haptics, a status
message at `status_hz` and a clock ping at 1 Hz. One page drives at a time: a newer connection replaces an older
one (a reloaded page), which is closed with code 4000.

Access: the page URL carries a token (`?token=...`, persisted beside the certificate) and the WebSocket handshake
is refused without it, so another device on the network cannot drive the robot by opening the page.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import math
import mimetypes
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from clients.webxr import messages
from clients.webxr.certs import CertFiles, default_cert_dir, ensure_certificate, server_context
from teleproto.slots import Counters
from web_assets import ASSET_DIR

log = logging.getLogger(__name__)

PAGE_DIR = ASSET_DIR / "webxr"
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".json": "application/json", ".png": "image/png",
          ".svg": "image/svg+xml"}
SEND_BUFFER_LIMIT = 256 * 1024  # bytes queued in the socket beyond which a camera frame is skipped


@dataclass(frozen=True)
class WebXRServerConfig:
    """host / port: where to listen (127.0.0.1 by default; 0.0.0.0 or the LAN address for a headset on Wi-Fi;
    port 0 picks a free one). tls: HTTPS/WSS with the self-signed certificate (off only for http://localhost,
    e.g. through `adb reverse`, which browsers also treat as secure). cert_dir: where the certificate, key and
    token live (None: the user config dir). cert_names: extra host names / IPs the certificate must cover.
    token: the access token (None: the persisted one, created on first run; "" turns the check off)."""

    host: str = "127.0.0.1"
    port: int = 8443
    tls: bool = True
    cert_dir: str | None = None
    cert_names: tuple[str, ...] = ()
    token: str | None = None
    camera_hz: float = 12.0
    status_hz: float = 10.0
    ping_hz: float = 1.0
    page_dir: str = field(default_factory=lambda: str(PAGE_DIR), metadata={"config": False})  # where installed

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {self.port}")
        for name in ("camera_hz", "status_hz", "ping_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.1 <= v <= 60):
                raise ValueError(f"{name} must be in [0.1, 60] Hz, got {v}")
        if self.token is not None and self.token and not self.token.isalnum():
            raise ValueError("token must be letters and digits")
        if not Path(self.page_dir, "index.html").is_file():
            raise ValueError(f"page_dir {self.page_dir!r} has no index.html")


class PageHandler(Protocol):
    """What the server calls, on its thread. `recv_ns`: time.time_ns() at reception; `page_to_local_ns`
    converts a page timestamp [ms] to this machine's clock [ns] (None until the first ping answered)."""

    def on_connect(self) -> None: ...

    def on_frame(self, frame: messages.XRFrame, recv_ns: int, page_ns: int | None) -> None: ...

    def on_disconnect(self, reason: str) -> None: ...

    def page_status(self) -> dict: ...


class ClockSync:
    """Offset between the page's clock and ours from ping / pong round trips (the sample with the smallest round
    trip of the last 16 wins: its midpoint is the tightest bound)."""

    def __init__(self) -> None:
        self._sent: dict[int, int] = {}
        self._samples: list[tuple[float, float]] = []  # (rtt_ns, offset_ns)
        self._next_id = 0
        self.rtt_ms = math.nan

    def ping(self) -> int:
        self._next_id += 1
        self._sent[self._next_id] = time.time_ns()
        if len(self._sent) > 32:
            self._sent.pop(min(self._sent))
        return self._next_id

    def pong(self, ping_id: int, page_ms: float, recv_ns: int) -> None:
        t0 = self._sent.pop(ping_id, None)
        if t0 is None:
            return
        rtt = recv_ns - t0
        self.rtt_ms = rtt / 1e6
        self._samples = [*self._samples[-15:], (rtt, page_ms * 1e6 - (t0 + recv_ns) / 2)]

    def to_local_ns(self, page_ms: float) -> int | None:
        if not self._samples:
            return None
        _, offset = min(self._samples)
        return int(page_ms * 1e6 - offset)


def _load_token(cert_dir: Path) -> str:
    path = cert_dir / "token"
    if path.exists():
        tok = path.read_text().strip()
        if tok.isalnum() and len(tok) >= 6:
            return tok
    cert_dir.mkdir(parents=True, exist_ok=True)
    tok = secrets.token_hex(4)  # 8 characters: short enough to type on a headset keyboard once, then bookmark
    path.write_text(tok + "\n")
    path.chmod(0o600)
    return tok


class WebXRServer:
    def __init__(self, config: WebXRServerConfig, handler: PageHandler) -> None:
        self.config = config
        self.handler = handler
        self.counters = Counters()
        cert_dir = Path(config.cert_dir) if config.cert_dir else default_cert_dir()
        self.cert: CertFiles | None = ensure_certificate(cert_dir, config.cert_names) if config.tls else None
        self.token = _load_token(cert_dir) if config.token is None else config.token
        self.clock = ClockSync()
        self.port = 0
        self._page_dir = Path(config.page_dir).resolve()
        self._camera: tuple[int, bytes] | None = None  # (version, jpeg)
        self._haptics: tuple[int, dict] | None = None
        self._lock = threading.Lock()
        self._active: ServerConnection | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="webxr-server", daemon=True)

    # -- public (any thread) -------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.config.host in ("0.0.0.0", "") else self.config.host
        return self.url_for(host)

    def url_for(self, host: str) -> str:
        scheme = "https" if self.config.tls else "http"
        query = f"?token={self.token}" if self.token else ""
        return f"{scheme}://{host}:{self.port}/{query}"

    @property
    def connected(self) -> bool:
        return self._active is not None

    def start(self, timeout_s: float = 10.0) -> "WebXRServer":
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError("the WebXR server did not start")
        if self._error is not None:
            raise self._error
        return self

    def stop(self) -> None:
        """Idempotent (the client shim closes its source, and so may its owner)."""
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:  # closed meanwhile
                pass
        if self._thread.is_alive():
            self._thread.join(5)

    def push_camera(self, jpeg: bytes) -> None:
        """The newest camera frame (replaces any not sent yet)."""
        with self._lock:
            version = self._camera[0] + 1 if self._camera else 1
            self._camera = (version, bytes(jpeg))

    def push_haptics(self, forces: list[float], duty: list[float]) -> None:
        with self._lock:
            version = self._haptics[0] + 1 if self._haptics else 1
            self._haptics = (version, {"type": "haptics", "forces": forces, "duty": duty})

    def disconnect_page(self) -> None:
        """Close the page's connection from this side (tests, shutdown)."""
        ws, loop = self._active, self._loop
        if ws is not None and loop is not None:
            asyncio.run_coroutine_threadsafe(ws.close(4001, "closed by the shim"), loop)

    # -- the loop thread -------------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as e:  # surfaced to start()
            self._error = e
            self._ready.set()

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        ssl_ctx = server_context(self.cert) if self.cert is not None else None
        server = await serve(self._connection, self.config.host, self.config.port, ssl=ssl_ctx,
                             process_request=self._http, max_size=messages.MAX_MESSAGE_BYTES, ping_interval=5,
                             ping_timeout=5, server_header=None)
        self.port = server.sockets[0].getsockname()[1]
        self._ready.set()
        await self._stop.wait()
        server.close()
        try:  # bounded: a browser holding an idle HTTP connection open must not delay shutdown
            await asyncio.wait_for(server.wait_closed(), 1.0)
        except asyncio.TimeoutError:  # (not the builtin TimeoutError before Python 3.11)
            log.debug("webxr server: connections still open at shutdown; dropped")

    def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        """Static files for plain GETs; the WebSocket handshake (with the token) for /ws."""
        url = urlsplit(request.path)
        if url.path == "/ws":
            token = parse_qs(url.query).get("token", [""])[0]
            if self.token and not hmac.compare_digest(token, self.token):
                self.counters.add("refused.token")
                return connection.respond(403, "wrong or missing token\n")
            return None
        name = "index.html" if url.path in ("", "/") else url.path.lstrip("/")
        path = (self._page_dir / name).resolve()
        if self._page_dir not in path.parents or not path.is_file() or path.suffix not in _TYPES:
            self.counters.add("http.not_found")
            return connection.respond(404, "not found\n")
        body = path.read_bytes()
        ctype = _TYPES.get(path.suffix) or mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))),
                           ("Cache-Control", "no-store"), ("X-Content-Type-Options", "nosniff")])
        self.counters.add("http.served")
        return Response(200, "OK", headers, body)

    async def _connection(self, ws: ServerConnection) -> None:
        previous, self._active = self._active, ws
        if previous is not None:
            self.counters.add("ws.replaced")
            await previous.close(4000, "replaced by a newer page")
        self.clock = ClockSync()
        self.counters.add("ws.connected")
        self.handler.on_connect()
        sender = asyncio.create_task(self._send_loop(ws))
        reason = "closed"
        try:
            async for data in ws:
                self._receive(data)
        except ConnectionClosed as e:
            reason = f"dropped ({e})"
        finally:
            sender.cancel()
            if ws.close_code is not None and reason == "closed":
                reason = f"closed ({ws.close_code})"
            if self._active is ws:
                self._active = None
                self.counters.add("ws.disconnected")
                self.handler.on_disconnect(reason)

    def _receive(self, data: str | bytes) -> None:
        recv_ns = time.time_ns()
        try:
            msg = messages.parse(data)
        except messages.PageMessageError as e:
            self.counters.add(f"rejected.{e.kind}")
            self.counters.add("rejected")
            log.debug("dropped a page message: %s", e)
            return
        if isinstance(msg, messages.XRFrame):
            self.counters.add("frames")
            self.handler.on_frame(msg, recv_ns, self.clock.to_local_ns(msg.t_ms))
        elif msg["type"] == "pong":
            self.clock.pong(msg["id"], float(msg["t_ms"]), recv_ns)
        else:
            self.counters.add("hello")

    async def _send_loop(self, ws: ServerConnection) -> None:
        cfg = self.config
        cam_sent = hap_sent = 0
        next_cam = next_status = next_ping = 0.0
        try:
            while True:
                now = time.monotonic()
                with self._lock:
                    cam, hap = self._camera, self._haptics
                if hap is not None and hap[0] != hap_sent:
                    hap_sent = hap[0]
                    await ws.send(messages.dumps(hap[1]))
                if now >= next_status:
                    next_status = now + 1.0 / cfg.status_hz
                    await ws.send(messages.dumps({"type": "status", **self.handler.page_status(),
                                                  "rtt_ms": _finite(self.clock.rtt_ms)}))
                if now >= next_ping:
                    next_ping = now + 1.0 / cfg.ping_hz
                    await ws.send(messages.dumps({"type": "ping", "id": self.clock.ping()}))
                if cam is not None and cam[0] != cam_sent and now >= next_cam:
                    buffered = ws.transport.get_write_buffer_size() if ws.transport is not None else 0
                    if buffered > SEND_BUFFER_LIMIT:
                        self.counters.add("camera.skipped")
                    else:
                        cam_sent = cam[0]
                        next_cam = now + 1.0 / cfg.camera_hz
                        await ws.send(cam[1])
                        self.counters.add("camera.sent")
                await asyncio.sleep(0.01)
        except ConnectionClosed:
            pass


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None
