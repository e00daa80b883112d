"""Rolling statistics for rates and latencies shown in the server status and benchmarks."""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np


class Rolling:
    """The last `n` samples of a quantity (e.g. a latency in ms); thread-safe."""

    def __init__(self, n: int = 2000) -> None:
        self._v: deque[float] = deque(maxlen=n)
        self._lock = threading.Lock()

    def add(self, x: float) -> None:
        with self._lock:
            self._v.append(float(x))

    def values(self) -> np.ndarray:
        with self._lock:
            return np.array(self._v)

    def percentiles(self) -> dict[str, float]:
        v = self.values()
        if v.size == 0:
            return {}
        p50, p99 = np.percentile(v, [50, 99])
        return {"p50": float(p50), "p99": float(p99), "max": float(v.max())}


class RateMeter:
    """Events per second over a sliding window (default 2 s); thread-safe."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._t: deque[float] = deque()
        self._lock = threading.Lock()

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            self._t.append(now)
            self._trim(now)

    def rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        with self._lock:
            self._trim(now)
            return len(self._t) / self.window_s

    def _trim(self, now: float) -> None:
        while self._t and self._t[0] < now - self.window_s:
            self._t.popleft()
