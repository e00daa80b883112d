"""Fault injection for the teleoperation links (see docs/faults.md).

- `shaper`: in-software delay / jitter / loss / bursts / duplication / reordering per stream (`--inject`), and
  `ShapedSession`, the zenoh.Session wrapper that applies it.
- `spec`: the `--inject SPEC` syntax.
- `udp_proxy`, `tcp_proxy`: userspace proxies on loopback for real packet faults below Zenoh; run them in their own
  process (`ProxyProcess` here, or `python -m teleserver.faults.udp_proxy ...`).
- `netns`: the tc-netem + veth path, where the kernel has netem.
- `harness`, `scenarios`, `garbage`: the fault scenarios against a real server (rig, checks, `Metrics`; the
  `run_*` scenarios and their registry `SCENARIOS`; bad input), run by `benchmarks/faults.py` and by
  `tests/test_faults_scenarios.py`. They need neither pytest nor the tests.

Proxy processes read one command per line on stdin and answer one JSON object per line on stdout:
`counters`, `blackhole 1|0`, `configure up|down ITEMS`, `cut` and `refuse 1|0` (TCP), `quit`. TCP ITEMS take
`segloss=P` (kernel segment loss, retransmitted by TCP) besides delay and rate.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from typing import Any, Callable, Literal, TextIO


def command_loop(handlers: dict[str, Callable[[list[str]], Any]], stdin: TextIO, stdout: TextIO,
                 stop: threading.Event) -> None:
    """Answer `name args...` lines from `stdin` with `{"ok": ..., "result"| "error": ...}` lines until `quit`
    or `stop`. End of input just ends the loop (the caller decides whether to keep running)."""
    for line in stdin:
        words = line.split()
        if not words:
            continue
        if words[0] == "quit":
            stop.set()
            print(json.dumps({"ok": True, "result": "bye"}), file=stdout, flush=True)
            return
        fn = handlers.get(words[0])
        if fn is None:
            out = {"ok": False, "error": f"unknown command {words[0]!r}; valid: {', '.join([*handlers, 'quit'])}"}
        else:
            try:
                out = {"ok": True, "result": fn(words[1:])}
            except Exception as e:  # a bad argument must not kill the proxy
                out = {"ok": False, "error": f"{type(e).__name__}: {e}"}
        print(json.dumps(out), file=stdout, flush=True)
        if stop.is_set():
            return


class ProxyProcess:
    """A UDP or TCP proxy in its own Python process, driven over its stdin / stdout.

    Why a process: zenoh-python keeps the GIL during some blocking calls (`zenoh.open` waits for its connect
    handshake holding it), which stalls an in-process proxy thread for hundreds of ms, or long enough for the
    handshake itself to time out through that proxy.
    up / down: link ITEMS (`150ms+-40ms,loss=5%` for UDP; `50ms+-5ms,rate=1M` for TCP).
    """

    def __init__(self, kind: Literal["udp", "tcp"], upstream_port: int, up: str = "", down: str = "",
                 port: int = 0, python: str = sys.executable) -> None:
        argv = [python, "-m", f"teleserver.faults.{kind}_proxy", "--upstream", str(upstream_port),
                "--port", str(port), "--commands"]
        if up:
            argv += ["--up", up]
        if down:
            argv += ["--down", down]
        self.kind, self.argv = kind, argv
        self.port = 0
        self._proc: subprocess.Popen[str] | None = None
        self._lock = threading.Lock()

    def start(self, timeout_s: float = 20.0) -> "ProxyProcess":
        self._proc = subprocess.Popen(self.argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                      bufsize=1)
        line = self._readline(timeout_s)
        if not line.startswith("ready "):
            self.stop()
            raise RuntimeError(f"{self.kind} proxy did not start: {line!r}")
        self.port = int(line.split()[1])
        return self

    def _readline(self, timeout_s: float) -> str:
        assert self._proc is not None and self._proc.stdout is not None
        box: list[str] = []
        t = threading.Thread(target=lambda: box.append(self._proc.stdout.readline()), daemon=True)  # type: ignore
        t.start()
        t.join(timeout_s)
        if not box:
            raise TimeoutError(f"{self.kind} proxy did not answer within {timeout_s} s")
        return box[0]

    def command(self, line: str, timeout_s: float = 5.0) -> Any:
        """Send one command; its result (raises RuntimeError with the proxy's error text)."""
        with self._lock:
            assert self._proc is not None and self._proc.stdin is not None
            self._proc.stdin.write(line + "\n")
            self._proc.stdin.flush()
            out = json.loads(self._readline(timeout_s))
        if not out["ok"]:
            raise RuntimeError(out["error"])
        return out["result"]

    def counters(self) -> dict[str, Any]:
        return self.command("counters")  # type: ignore[no-any-return]

    def blackhole(self, on: bool = True) -> None:
        self.command(f"blackhole {int(on)}")

    def configure(self, up: str | None = None, down: str | None = None) -> None:
        for direction, items in (("up", up), ("down", down)):
            if items is not None:
                self.command(f"configure {direction} {items}")

    def cut_all(self) -> int:
        return int(self.command("cut"))

    def refuse(self, on: bool = True) -> None:
        self.command(f"refuse {int(on)}")

    def stop(self) -> None:
        p = self._proc
        if p is None:
            return
        if p.poll() is None:
            try:
                self.command("quit", timeout_s=2.0)
            except (OSError, RuntimeError, TimeoutError, ValueError):
                pass
            try:
                p.wait(3.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(3.0)
        self._proc = None

    def __enter__(self) -> "ProxyProcess":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
