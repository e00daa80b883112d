"""Thread-safe hand-off from Zenoh's callback threads to the server's loops.

Zenoh callbacks must never block: they decode, validate and drop the value into a `LatestSlot` (newest wins;
a control loop wants the newest target, not a backlog) and return.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class Stamped(Generic[T]):
    value: T
    received_ns: int  # time.time_ns() at hand-off
    count: int  # how many values were put so far (1 for the first)


class LatestSlot(Generic[T]):
    """Newest value wins. `put` from any thread; `latest` / `take_new` from the consumer."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._item: Stamped[T] | None = None
        self._count = 0
        self._taken = 0
        self.superseded = 0  # values overwritten before anyone took them

    def put(self, value: T) -> None:
        now = time.time_ns()
        with self._lock:
            self._count += 1
            self._item = Stamped(value, now, self._count)

    def latest(self) -> Stamped[T] | None:
        with self._lock:
            return self._item

    def take_new(self) -> Stamped[T] | None:
        """The newest value if it arrived since the last take_new, else None."""
        with self._lock:
            item = self._item
            if item is None or item.count == self._taken:
                return None
            self.superseded += item.count - self._taken - 1
            self._taken = item.count
            return item

    @property
    def count(self) -> int:
        return self._count


class Counters:
    """Named thread-safe counters (messages received, rejected by reason, ...), bounded: at most `max_names`
    names; an add to a new name beyond that is counted under `counters.overflow` instead (a name built from what a
    peer sent can never grow the table). Values saturate at 2^64 - 1 (the status table's uint64)."""

    OVERFLOW = "counters.overflow"

    def __init__(self, max_names: int = 192) -> None:
        if max_names < 1:
            raise ValueError("max_names must be >= 1")
        self.max_names = max_names
        self._lock = threading.Lock()
        self._c: dict[str, int] = {}

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            if name not in self._c and len(self._c) >= self.max_names:
                name = self.OVERFLOW
            self._c[name] = min(self._c.get(name, 0) + n, _UINT64_MAX)

    def get(self, name: str) -> int:
        with self._lock:
            return self._c.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)


_UINT64_MAX = 2**64 - 1
