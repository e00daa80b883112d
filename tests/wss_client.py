"""A blocking WebSocket-over-TLS client for tests, in the page's place.

Why not `websockets.sync.client`: over wss:// it reads one `ssl.SSLSocket` on a background thread while the
caller writes it from another, and OpenSSL does not allow two threads in one TLS session at once. Under TLS 1.3
the server's session tickets arrive while the client writes its HTTP upgrade request, and the request is lost (a
handshake timeout, about 1 in 500 connections here) or the process segfaults. This client runs websockets'
asyncio client on one loop thread, so the TLS session is only ever touched by that thread.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import ssl
import threading

from websockets.asyncio.client import ClientConnection, connect


class WSSClient:
    """connect on construction; send / recv(timeout) / close block the caller; drop() kills the TCP link without
    a close frame. Exceptions are websockets' own (InvalidStatus, ConnectionClosed) and TimeoutError."""

    def __init__(self, uri: str, ssl_context: ssl.SSLContext, open_timeout: float = 10.0) -> None:
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="wss-test-client", daemon=True)
        self._thread.start()
        try:
            self._ws: ClientConnection = self._call(self._connect(uri, ssl_context, open_timeout), open_timeout + 5)
        except BaseException:
            self._stop_loop()
            raise

    @staticmethod
    async def _connect(uri: str, ssl_context: ssl.SSLContext, open_timeout: float) -> ClientConnection:
        return await connect(uri, ssl=ssl_context, open_timeout=open_timeout)

    def _call(self, coro, timeout_s: float):
        try:
            return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout_s)
        except (asyncio.TimeoutError, concurrent.futures.TimeoutError) as e:  # not the builtin one before 3.11
            raise TimeoutError(str(e)) from e

    def send(self, message: str | bytes) -> None:
        self._call(self._ws.send(message), 10)

    def recv(self, timeout: float) -> str | bytes:
        # recv() is cancel-safe in websockets' asyncio implementation: a timeout loses no message.
        return self._call(asyncio.wait_for(self._ws.recv(), timeout), timeout + 5)

    def drop(self) -> None:
        """The TCP connection dies under the WebSocket: no close frame."""
        self._loop.call_soon_threadsafe(self._ws.transport.abort)

    def close(self) -> None:
        if self._loop.is_closed():
            return
        try:
            self._call(self._ws.close(), 10)
        finally:
            self._stop_loop()

    def _stop_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)
        if not self._thread.is_alive():
            self._loop.close()

    def __enter__(self) -> "WSSClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
