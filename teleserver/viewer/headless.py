"""Headless Chromium for checking the viewer without a display (tests, the benchmark, CI smoke checks).

Chromium renders the page's WebGL in software (SwiftShader) with the flags below. Two ways to use it:
- `HeadlessChromium(url)`: a browser that keeps the page open (and connected) until `close()`.
- `.screenshot()`: with `devtools=True`, a PNG taken over the DevTools protocol once the page has rendered.
  (`chromium --screenshot --virtual-time-budget=...` also works, but on a busy 2-core machine it took from 8 s to
  over 40 s for the same page, or never returned: virtual time stalls. A real-time wait then a capture is bounded.)
Each browser gets a fresh profile (`user_data_dir`) and its own process group, killed as a whole on close.
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import signal
import subprocess
import threading
import time
import urllib.request
from collections import deque
from pathlib import Path

# measured.md: what renders WebGL headless, with nothing reaching the network on its own.
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader", "--mute-audio", "--hide-scrollbars")


def find_chromium() -> str | None:
    """$CHROMIUM, else Debian's /usr/bin/chromium, else a chromium / chrome on PATH; None if there is none."""
    env = os.environ.get("CHROMIUM")
    if env:
        return env if Path(env).exists() else None
    if Path("/usr/bin/chromium").exists():
        return "/usr/bin/chromium"
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if (path := shutil.which(name)) is not None:
            return path
    return None


class HeadlessChromium:
    """One headless Chromium showing `url`. `devtools`: open the DevTools protocol (on a loopback port) for
    `screenshot()`; `nice`: lower its CPU priority. Use as a context manager, or `start()` / `close()`."""

    def __init__(self, url: str, user_data_dir: str | Path, *, window: tuple[int, int] = (1280, 800),
                 devtools: bool = False, binary: str | None = None, nice: int = 0) -> None:
        self.url = url
        self.user_data_dir = Path(user_data_dir)
        self.window = window
        self.devtools = devtools
        self.nice = nice  # > 0: a lower CPU priority for the browser's processes
        self.binary = binary or find_chromium()
        if self.binary is None:
            raise FileNotFoundError("no Chromium found (Debian: apt-get install chromium; or set CHROMIUM)")
        self.proc: subprocess.Popen | None = None
        self.log: deque[str] = deque(maxlen=200)  # the browser's last stderr lines (diagnostics)
        self._ws_url: str | None = None
        self._ws_ready = threading.Event()

    @property
    def command(self) -> list[str]:
        w, h = self.window
        extra = ["--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0"] if self.devtools else []
        return [str(self.binary), *CHROMIUM_FLAGS, f"--window-size={w},{h}", f"--user-data-dir={self.user_data_dir}",
                *extra, self.url]

    def start(self) -> "HeadlessChromium":
        self.user_data_dir.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen(self.command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True, errors="replace", start_new_session=True,
                                     preexec_fn=(lambda: os.nice(self.nice)) if self.nice > 0 else None)
        threading.Thread(target=self._drain, name="chromium-stderr", daemon=True).start()
        return self

    def _drain(self) -> None:
        """Read stderr to the end (a full pipe would block the browser); note the DevTools endpoint."""
        assert self.proc is not None and self.proc.stderr is not None
        for line in self.proc.stderr:
            self.log.append(line.rstrip())
            m = re.search(r"DevTools listening on (ws://\S+)", line)
            if m:
                self._ws_url = m.group(1)
                self._ws_ready.set()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def close(self, timeout_s: float = 5.0) -> None:
        """Terminate the browser's whole process group (renderer and GPU processes included)."""
        if self.proc is None:
            return
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout_s)
                break
            except subprocess.TimeoutExpired:
                continue

    def __enter__(self) -> "HeadlessChromium":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- DevTools protocol -----------------------------------------------------------------------------------------
    def page_ws_url(self, timeout_s: float) -> str:
        """The DevTools WebSocket URL of the page target (needs devtools=True), for DevTools-protocol commands."""
        if not self._ws_ready.wait(timeout_s) or self._ws_url is None:
            raise TimeoutError(f"Chromium did not open DevTools in {timeout_s} s: {list(self.log)[-5:]}")
        port = int(re.search(r":(\d+)/", self._ws_url).group(1))  # type: ignore[union-attr]
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                pages = [t for t in json.load(r) if t.get("type") == "page"]
            if pages:
                return pages[0]["webSocketDebuggerUrl"]
            time.sleep(0.1)
        raise TimeoutError("Chromium has no page target")

    def screenshot(self, timeout_s: float = 30.0) -> bytes:
        """A PNG of the page as it is now (DevTools `Page.captureScreenshot`); needs devtools=True."""
        if not self.devtools:
            raise RuntimeError("screenshot() needs HeadlessChromium(..., devtools=True)")
        from websockets.sync.client import connect  # a viser dependency

        with connect(self.page_ws_url(timeout_s), max_size=None, open_timeout=timeout_s) as ws:
            ws.send(json.dumps({"id": 1, "method": "Page.captureScreenshot", "params": {"format": "png"}}))
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                reply = json.loads(ws.recv(timeout=max(0.1, end - time.monotonic())))
                if reply.get("id") == 1:
                    if "error" in reply:
                        raise RuntimeError(f"captureScreenshot failed: {reply['error']}")
                    return base64.b64decode(reply["result"]["data"])
        raise TimeoutError("no screenshot")
