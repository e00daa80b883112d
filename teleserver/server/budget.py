"""A request budget per client: a token bucket for each client id a query's key names.

Control, recorder and scene queries take the control core's lock (the tick's) or the recorder's thread; a peer
that floods them must not slow the tick or starve the other clients' requests. The router limits how fast each
session may publish (teleserver certs), but Zenoh 1.10's router cannot rate-limit queries without breaking the
session's later replies, so the server budgets them itself, before decoding anything: `rate_hz` requests a second
per client id, bursts of up to `burst`. The table is bounded: the least recently seen id is forgotten first (a
forgotten id starts with a full bucket, so evicting can only be lenient to one client, never block another).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass


@dataclass(frozen=True)
class BudgetConfig:
    rate_hz: float = 20.0  # requests a second per client id, sustained
    burst: int = 40  # requests at once
    max_clients: int = 256  # ids tracked at once

    def __post_init__(self) -> None:
        if not 0.1 <= self.rate_hz <= 10_000:
            raise ValueError(f"rate_hz must be in [0.1, 10000], got {self.rate_hz}")
        if not 1 <= self.burst <= 100_000:
            raise ValueError(f"burst must be in [1, 100000], got {self.burst}")
        if not 1 <= self.max_clients <= 100_000:
            raise ValueError(f"max_clients must be in [1, 100000], got {self.max_clients}")


class RequestBudget:
    """Thread-safe (Zenoh's callback threads call `allow`)."""

    def __init__(self, config: BudgetConfig | None = None) -> None:
        self.config = config or BudgetConfig()
        self._buckets: OrderedDict[str, tuple[float, int]] = OrderedDict()  # id -> (tokens, last refill ns)
        self._lock = threading.Lock()

    def allow(self, client: str, now_ns: int) -> bool:
        """Spend one request of `client` at now_ns [ns, monotonic]; False when its budget is spent."""
        c = self.config
        with self._lock:
            tokens, last = self._buckets.pop(client, (float(c.burst), now_ns))
            tokens = min(float(c.burst), tokens + max(0, now_ns - last) * c.rate_hz / 1e9)
            ok = tokens >= 1.0
            self._buckets[client] = (tokens - 1.0 if ok else tokens, now_ns)
            while len(self._buckets) > c.max_clients:
                self._buckets.popitem(last=False)
            return ok


__all__ = ["BudgetConfig", "RequestBudget"]
