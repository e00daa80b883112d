"""Run a TeleServer on a background thread with its own event loop (tests, benchmarks, notebooks)."""

from __future__ import annotations

import asyncio
import threading

from teleserver.server.app import TeleServer


class ServerThread:
    def __init__(self, server: TeleServer) -> None:
        self.server = server
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="teleserver", daemon=True)

    def _main(self) -> None:
        async def run() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            task = asyncio.create_task(self.server.run(self._stop))
            started = asyncio.create_task(self.server.started.wait())
            await asyncio.wait([task, started], return_when=asyncio.FIRST_COMPLETED)
            self._ready.set()
            await task

        try:
            asyncio.run(run())
        except BaseException as e:  # reported by start() / stop()
            self._error = e
            self._ready.set()

    def start(self, timeout_s: float = 30.0) -> "ServerThread":
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError("server did not start")
        if self._error is not None:
            raise RuntimeError(f"server failed to start: {self._error!r}") from self._error
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise TimeoutError("server did not stop")
        if self._error is not None:
            raise RuntimeError(f"server failed: {self._error!r}") from self._error

    def __enter__(self) -> "ServerThread":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
