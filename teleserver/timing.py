"""Time sources and pacing: an injectable `Clock`, and the `Pacer` every periodic loop waits on.

A periodic loop asks its `Pacer` for the next tick instead of keeping its own deadline arithmetic:

    pacer = Pacer(100.0, clock)              # 100 Hz on clock's monotonic time
    while not stop.is_set():
        work()
        tick = pacer.wait(stop)              # blocks until the next deadline; None if `stop` was set meanwhile

Deadlines lie on a fixed grid (`anchor + k / rate_hz`): a late wake-up does not shift the following deadlines, so
the rate holds on average. When the loop falls more than `max_behind_periods` periods behind (a stall of the
process, a slow iteration), the pacer resynchronises: the missed deadlines are skipped and the grid restarts at
that moment; there is never a burst of catch-up ticks beyond `max_behind_periods`.

Clocks: `SYSTEM_CLOCK` (the real one) for production, `FakeClock` for tests: its time moves only when told, and its
sleeps advance it by the requested amount at once, so a paced loop under a FakeClock runs deterministically, as
fast as the CPU allows.

Units: clock readings are integer nanoseconds (`monotonic_ns`: an arbitrary origin, for intervals; `time_ns`: since
the Unix epoch, for timestamps); sleeps take float seconds; rates are Hz.
"""

from __future__ import annotations

import asyncio
import math
import numbers
import threading
import time
from typing import NamedTuple, Protocol, overload, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """A time source and the matching ways to wait on it."""

    def monotonic_ns(self) -> int:
        """Monotonic time [ns], arbitrary origin: for deadlines and intervals."""
        ...

    def time_ns(self) -> int:
        """Wall-clock time [ns since the Unix epoch]: for timestamps."""
        ...

    def sleep(self, seconds: float) -> None:
        """Block the calling thread for `seconds` [s] of this clock's time."""
        ...

    async def asleep(self, seconds: float) -> None:
        """Suspend the calling coroutine for `seconds` [s] of this clock's time (yields to the event loop)."""
        ...

    def wait_event(self, event: threading.Event, seconds: float) -> bool:
        """Block for up to `seconds` [s] of this clock's time, less if `event` is set; True if it is set."""
        ...


class SystemClock:
    """The real clocks: time.monotonic_ns, time.time_ns, time.sleep, asyncio.sleep, Event.wait."""

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    def time_ns(self) -> int:
        return time.time_ns()

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)

    async def asleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)

    def wait_event(self, event: threading.Event, seconds: float) -> bool:
        return event.wait(seconds)

    def __repr__(self) -> str:
        return "SystemClock()"


SYSTEM_CLOCK = SystemClock()

_DEFAULT_EPOCH_NS = 1_700_000_000 * 10**9  # FakeClock's wall time at its start: 2023-11-14T22:13:20Z


def _seconds_to_ns(seconds: float, what: str) -> int:
    if isinstance(seconds, bool) or not isinstance(seconds, numbers.Real) or not math.isfinite(seconds):
        raise ValueError(f"{what} must be a finite number of seconds, got {seconds!r}")
    return round(seconds * 1e9)


class FakeClock:
    """A clock for tests: time moves only through `advance`, and through sleeping, which advances it by the
    requested amount at once (lockstep) instead of waiting. Thread-safe. Sleeps of several threads on one
    FakeClock add up (each advances the shared time), so it suits one paced loop at a time best.

    `start_ns`: the initial monotonic reading [ns]; `epoch_ns`: the wall-clock reading (`time_ns`) at that moment
    [ns since the Unix epoch]; both move together.
    """

    def __init__(self, start_ns: int = 0, *, epoch_ns: int = _DEFAULT_EPOCH_NS) -> None:
        self._lock = threading.Lock()
        self._ns = int(start_ns)
        self._wall_offset_ns = int(epoch_ns) - self._ns
        self.sleeps = 0  # sleep / asleep / wait_event calls (those that waited and those that did not)
        self.slept_ns = 0  # time advanced by them [ns]

    def monotonic_ns(self) -> int:
        with self._lock:
            return self._ns

    def time_ns(self) -> int:
        with self._lock:
            return self._ns + self._wall_offset_ns

    def advance(self, seconds: float) -> None:
        """Move time forward by `seconds` [s] (>= 0)."""
        ns = _seconds_to_ns(seconds, "advance")
        if ns < 0:
            raise ValueError(f"a clock cannot go backwards (advance({seconds!r}))")
        with self._lock:
            self._ns += ns

    def advance_ns(self, ns: int) -> None:
        """Move time forward by `ns` [ns] (>= 0)."""
        if ns < 0:
            raise ValueError(f"a clock cannot go backwards (advance_ns({ns!r}))")
        with self._lock:
            self._ns += int(ns)

    def _slept(self, seconds: float) -> None:
        ns = max(0, _seconds_to_ns(seconds, "sleep"))
        with self._lock:
            self._ns += ns
            self.sleeps += 1
            self.slept_ns += ns

    def sleep(self, seconds: float) -> None:
        """Advance by `seconds` [s] and return at once. Negative: ValueError, like time.sleep."""
        if seconds < 0:
            raise ValueError("sleep length must be non-negative")
        self._slept(seconds)

    async def asleep(self, seconds: float) -> None:
        """Advance by `seconds` [s] (<= 0: not at all, like asyncio.sleep), then yield to the event loop once."""
        self._slept(max(0.0, seconds))
        await asyncio.sleep(0)

    def wait_event(self, event: threading.Event, seconds: float) -> bool:
        """True at once if `event` is set; else advance by `seconds` [s] and return whether it is set now."""
        if event.is_set():
            return True
        self._slept(max(0.0, seconds))
        return event.is_set()

    def __repr__(self) -> str:
        return f"FakeClock(monotonic_ns={self.monotonic_ns()})"


class Tick(NamedTuple):
    """One tick of a Pacer."""

    index: int  # ticks the pacer returned before this one (0 for the first); skipped deadlines are not counted
    deadline_ns: int  # the deadline this tick was due at [ns, the clock's monotonic time]
    lateness_ns: int  # how late it was returned [ns], >= 0: the wake-up time is deadline_ns + lateness_ns
    resynced: bool  # it was more than max_behind_periods late: the later missed deadlines were skipped and the
    # grid restarted at this tick's wake-up time (the next deadline is one period after it)


def _check_real(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or math.isnan(value):
        raise ValueError(f"{what} must be a number, got {value!r}")
    return float(value)


class Pacer:
    """Wakes a periodic loop at `rate_hz` on `clock`'s monotonic time; see the module docstring.

    rate_hz: ticks per second [Hz], finite, > 0 (and at most 1e9: a period of at least 1 ns).
    max_behind_periods: how far behind [periods] the loop may fall before the pacer resynchronises (>= 0). Up to
      that, missed deadlines are returned at once, one tick each (the loop catches up, keeping the grid and the
      average rate); beyond it, one tick is returned at once, the missed deadlines are skipped and the grid restarts.
      0: resynchronise whenever a deadline has passed when `wait` is called; math.inf: never (every deadline gets
      its tick, however late: for benchmarks that must keep the nominal count).

    The grid starts at construction (or `restart`): the first deadline is one period later. The pacer belongs to
    one loop: it is not thread-safe (the clock is).
    """

    def __init__(self, rate_hz: float, clock: Clock = SYSTEM_CLOCK, max_behind_periods: float = 1.0) -> None:
        rate = _check_real(rate_hz, "rate_hz [Hz]")
        if not (math.isfinite(rate) and 0 < rate <= 1e9):
            raise ValueError(f"rate_hz must be a finite rate in (0, 1e9] Hz, got {rate_hz!r}")
        behind = _check_real(max_behind_periods, "max_behind_periods")
        if behind < 0:
            raise ValueError(f"max_behind_periods must be >= 0 (math.inf: never resynchronise), "
                             f"got {max_behind_periods!r}")
        self.rate_hz = rate
        self.clock = clock
        self.max_behind_periods = behind
        self.period_ns = 1e9 / rate  # [ns], float: the grid is rounded to whole ns per deadline, not per period
        self._max_behind_ns = behind * self.period_ns
        self.ticks = 0  # ticks returned
        self.resyncs = 0  # resynchronisations (ticks returned with resynced=True)
        self.skipped = 0  # deadlines skipped by them
        self._anchor_ns = 0
        self._k = 1
        self.restart()

    @property
    def period_s(self) -> float:
        """The period [s]."""
        return self.period_ns / 1e9

    @property
    def anchor_ns(self) -> int:
        """The grid's origin [ns, monotonic]: construction, the last `restart` or the last resynchronisation."""
        return self._anchor_ns

    @property
    def next_deadline_ns(self) -> int:
        """The deadline [ns, monotonic] the next `wait` / `await_next` waits for (unless it resynchronises)."""
        return self._anchor_ns + round(self._k * self.period_ns)

    def restart(self, anchor_ns: int | None = None) -> None:
        """Restart the grid at `anchor_ns` [ns, monotonic; default: now]: the next deadline is one period later.
        The counters are kept."""
        self._anchor_ns = self.clock.monotonic_ns() if anchor_ns is None else int(anchor_ns)
        self._k = 1

    # -- waiting ------------------------------------------------------------------------------------------------
    def _due(self) -> tuple[int, int, bool]:
        """(the next deadline, now, whether to resynchronise) [ns]."""
        deadline = self.next_deadline_ns
        now = self.clock.monotonic_ns()
        return deadline, now, now - deadline > self._max_behind_ns

    def _tick(self, deadline: int, now: int, resync: bool) -> Tick:
        if resync:
            self.resyncs += 1
            self.skipped += int((now - deadline) // self.period_ns)  # the later deadlines already passed
            self._anchor_ns, self._k = now, 1
        else:
            self._k += 1
        tick = Tick(self.ticks, deadline, max(0, now - deadline), resync)
        self.ticks += 1
        return tick

    @overload
    def wait(self) -> Tick: ...

    @overload
    def wait(self, stop: threading.Event | None) -> Tick | None: ...

    def wait(self, stop: threading.Event | None = None) -> Tick | None:
        """Block until the next deadline and return its tick (at once if it has passed, or on a resync).

        `stop`: if this event is set before the deadline (already set included), the wait ends early and returns
        None; no tick is used up. A deadline already due is returned even when `stop` is set.
        """
        deadline, now, resync = self._due()
        if not resync:
            while now < deadline:
                delay = (deadline - now) / 1e9
                if stop is None:
                    self.clock.sleep(delay)
                elif self.clock.wait_event(stop, delay):
                    return None
                now = self.clock.monotonic_ns()
        return self._tick(deadline, now, resync)

    async def await_next(self) -> Tick:
        """The asyncio `wait`: suspends until the next deadline and returns its tick. Always yields to the event
        loop at least once (an overrunning loop does not starve the others). Cancel the task to stop waiting."""
        deadline, now, resync = self._due()
        if resync or now >= deadline:
            await self.clock.asleep(0)
            now = self.clock.monotonic_ns() if not resync else now
        while now < deadline:
            await self.clock.asleep((deadline - now) / 1e9)
            now = self.clock.monotonic_ns()
        return self._tick(deadline, now, resync)

    def __repr__(self) -> str:
        return (f"Pacer({self.rate_hz:g} Hz, max_behind_periods={self.max_behind_periods:g}, ticks={self.ticks}, "
                f"resyncs={self.resyncs}, clock={self.clock!r})")


__all__ = ["SYSTEM_CLOCK", "Clock", "FakeClock", "Pacer", "SystemClock", "Tick"]
