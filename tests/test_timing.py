"""teleserver.timing: the Pacer under a FakeClock (deterministic, property-style) and once on the real clock."""

from __future__ import annotations

import asyncio
import itertools
import math
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleserver.timing import SYSTEM_CLOCK, Clock, FakeClock, Pacer, SystemClock, Tick

rates = st.floats(min_value=0.5, max_value=5000.0, allow_nan=False)
behinds = st.sampled_from([0.0, 0.5, 1.0, 2.5, 10.0])


class OversleepingClock(FakeClock):
    """Every sleep wakes `extra_ns` late (like an OS that schedules the thread late)."""

    def __init__(self, extra_ns: int) -> None:
        super().__init__()
        self.extra_ns = extra_ns

    def sleep(self, seconds: float) -> None:
        super().sleep(seconds)
        self.advance_ns(self.extra_ns)


def test_clocks_satisfy_the_protocol() -> None:
    assert isinstance(SYSTEM_CLOCK, SystemClock) and isinstance(SYSTEM_CLOCK, Clock)
    assert isinstance(FakeClock(), Clock)


def test_fake_clock_moves_only_when_told() -> None:
    c = FakeClock(start_ns=5, epoch_ns=10**18)
    assert (c.monotonic_ns(), c.time_ns()) == (5, 10**18)
    assert c.monotonic_ns() == 5  # reading does not move it
    c.advance(0.25)
    c.sleep(0.5)
    asyncio.run(c.asleep(0.125))
    assert c.monotonic_ns() == 5 + 875_000_000 and c.time_ns() == 10**18 + 875_000_000
    assert (c.sleeps, c.slept_ns) == (2, 625_000_000)
    with pytest.raises(ValueError):
        c.advance(-1.0)
    with pytest.raises(ValueError):
        c.sleep(-0.1)
    with pytest.raises(ValueError):
        c.advance(math.nan)


def test_fake_clock_wait_event() -> None:
    c, ev = FakeClock(), threading.Event()
    assert c.wait_event(ev, 0.5) is False and c.monotonic_ns() == 500_000_000
    ev.set()
    assert c.wait_event(ev, 0.5) is True and c.monotonic_ns() == 500_000_000  # set: no time passes


def test_fake_clock_is_thread_safe() -> None:
    c = FakeClock()

    def work() -> None:
        for _ in range(2000):
            c.advance_ns(3)
            c.sleep(1e-9)

    threads = [threading.Thread(target=work) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert c.monotonic_ns() == 8 * 2000 * 4


@pytest.mark.parametrize("rate", [0, -1.0, math.nan, math.inf, -math.inf, 2e9, "10", None, True])
def test_rate_is_validated(rate: object) -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        Pacer(rate, FakeClock())  # type: ignore[arg-type]


@pytest.mark.parametrize("behind", [-0.5, math.nan, "1"])
def test_max_behind_is_validated(behind: object) -> None:
    with pytest.raises(ValueError, match="max_behind_periods"):
        Pacer(10.0, FakeClock(), max_behind_periods=behind)  # type: ignore[arg-type]


@settings(max_examples=60, deadline=None)
@given(rate=rates, n=st.integers(1, 300), start=st.integers(0, 10**15))
def test_deadlines_are_evenly_spaced(rate: float, n: int, start: int) -> None:
    clock = FakeClock(start_ns=start)
    p = Pacer(rate, clock)
    ticks = [p.wait() for _ in range(n)]
    period = 1e9 / rate
    for k, t in enumerate(ticks):
        assert t == Tick(k, start + round((k + 1) * period), 0, False)  # on the grid: no drift from rounding
    gaps = [b.deadline_ns - a.deadline_ns for a, b in itertools.pairwise(ticks)]
    assert all(abs(g - period) <= 1 for g in gaps)
    assert clock.monotonic_ns() == ticks[-1].deadline_ns and p.resyncs == 0


@settings(max_examples=60, deadline=None)
@given(rate=rates, n=st.integers(2, 100), frac=st.floats(0.0, 0.99), behind=st.sampled_from([1.0, 2.5, 10.0]))
def test_lateness_is_measured_and_does_not_shift_the_grid(rate: float, n: int, frac: float, behind: float) -> None:
    period = 1e9 / rate
    extra = int(frac * period)  # each wake-up this late, under a period: no resync with max_behind >= 1
    clock = OversleepingClock(extra)
    p = Pacer(rate, clock, max_behind_periods=behind)
    for k in range(n):
        t = p.wait()
        assert t.deadline_ns == round((k + 1) * period)  # still the grid
        assert t.lateness_ns == extra == clock.monotonic_ns() - t.deadline_ns
        assert not t.resynced
    assert p.resyncs == 0


@settings(max_examples=40, deadline=None)
@given(rate=rates, work=st.lists(st.floats(0.0, 3.0), min_size=1, max_size=40), behind=behinds)
def test_lateness_of_slow_iterations(rate: float, work: list[float], behind: float) -> None:
    """Iterations taking `w` periods: each tick's lateness is exactly how long after its deadline it came."""
    clock = FakeClock()
    p = Pacer(rate, clock, max_behind_periods=behind)
    for w in work:
        t = p.wait()
        assert t.lateness_ns >= 0 and t.deadline_ns + t.lateness_ns == clock.monotonic_ns()
        clock.advance_ns(int(w * p.period_ns))


def _wait_counting_immediate(p: Pacer, clock: FakeClock) -> tuple[Tick, bool]:
    before = clock.monotonic_ns()
    t = p.wait()
    return t, clock.monotonic_ns() == before  # True: it returned without sleeping


@settings(max_examples=100, deadline=None)
@given(rate=rates, stall_s=st.one_of(st.floats(0.0, 10.0), st.floats(10.0, 1e6)), behind=behinds,
       warmup=st.integers(0, 5))
def test_no_catch_up_burst_after_a_stall(rate: float, stall_s: float, behind: float, warmup: int) -> None:
    """However long the stall, at most floor(max_behind_periods) + 1 ticks come at once after it; then the loop is
    back to one tick a period, and (when it resynchronised) the skipped deadlines are never returned."""
    clock = FakeClock()
    p = Pacer(rate, clock, max_behind_periods=behind)
    for _ in range(warmup):
        p.wait()
    clock.advance(stall_s)  # the process stalls (or one iteration is that slow)
    resumed = clock.monotonic_ns()
    immediate = 0
    while True:
        t, at_once = _wait_counting_immediate(p, clock)
        if not at_once:
            break
        immediate += 1
        assert immediate <= math.floor(behind) + 1, "a burst of catch-up ticks"
    # The first tick that had to wait: back on a grid, at most one period after the stall ended (+ 1 ns rounding).
    assert t.lateness_ns == 0 and t.deadline_ns - resumed <= p.period_ns + 1
    t2 = p.wait()
    assert abs(t2.deadline_ns - t.deadline_ns - p.period_ns) <= 1 and t2.index == t.index + 1
    # Ticks are counted without gaps, skipped deadlines are not.
    assert t2.index == p.ticks - 1 == warmup + immediate + 1


@settings(max_examples=100, deadline=None)
@given(rate=rates, stalls=st.lists(st.floats(0.0, 20.0), min_size=1, max_size=20), behind=behinds)
def test_resyncs_are_counted(rate: float, stalls: list[float], behind: float) -> None:
    """A stall of s periods right after a tick resynchronises iff s - 1 > max_behind_periods (the next deadline
    was a period away when the stall began); stalls within 1e-3 period of the boundary are not judged."""
    clock = FakeClock()
    p = Pacer(rate, clock, max_behind_periods=behind)
    p.wait()
    expected = 0
    for s in stalls:
        if abs(s - 1 - behind) < 1e-3:
            continue
        clock.advance_ns(round(s * p.period_ns))
        resyncs, t = p.resyncs, p.wait()
        late = s - 1 > behind
        expected += late
        assert t.resynced is late and p.resyncs == resyncs + late == expected
        if late:
            assert abs(t.lateness_ns - (s - 1) * p.period_ns) <= 2
            assert p.next_deadline_ns == clock.monotonic_ns() + round(p.period_ns)  # grid restarted now
        while p.next_deadline_ns <= clock.monotonic_ns():  # catch up what is allowed, back onto the grid
            assert not p.wait().resynced
        p.wait()
    assert p.resyncs == expected


def test_resync_skips_the_missed_deadlines() -> None:
    clock = FakeClock()
    p = Pacer(100.0, clock)  # 10 ms
    p.wait()  # deadline 10 ms
    clock.advance(1.0)  # now 1010 ms: 99 deadlines missed
    t = p.wait()
    assert t == Tick(1, 20_000_000, 990_000_000, True)
    assert (p.resyncs, p.skipped) == (1, 99)
    assert p.wait() == Tick(2, 1_020_000_000, 0, False)


def test_zero_max_behind_resyncs_on_any_overrun() -> None:
    clock = FakeClock()
    p = Pacer(100.0, clock, max_behind_periods=0.0)
    p.wait()
    clock.advance(0.011)  # a 11 ms iteration: 1 ms past the next deadline
    t = p.wait()
    assert t.resynced and t.lateness_ns == 1_000_000 and p.next_deadline_ns == 31_000_000


def test_infinite_max_behind_catches_up_every_deadline() -> None:
    clock = FakeClock()
    p = Pacer(100.0, clock, max_behind_periods=math.inf)
    clock.advance(1.0)
    ticks = [p.wait() for _ in range(101)]
    assert [t.deadline_ns for t in ticks] == [10_000_000 * (k + 1) for k in range(101)]
    assert p.resyncs == 0 and clock.monotonic_ns() == 1_010_000_000


def test_restart_moves_the_grid() -> None:
    clock = FakeClock()
    p = Pacer(10.0, clock)
    p.restart(12_345)
    assert p.anchor_ns == 12_345 and p.wait().deadline_ns == 100_012_345


def test_wait_ends_early_when_stop_is_set() -> None:
    clock, stop = FakeClock(), threading.Event()
    p = Pacer(1.0, clock)
    stop.set()
    assert p.wait(stop) is None and p.ticks == 0
    clock.advance(1.0)
    assert p.wait(stop) == Tick(0, 1_000_000_000, 0, False)  # due already: returned even though stop is set
    stop.clear()
    assert p.wait(stop) == Tick(1, 2_000_000_000, 0, False)


def test_async_pacer_is_the_same_grid() -> None:
    clock = FakeClock()

    async def run() -> list[Tick]:
        p = Pacer(50.0, clock)
        out = [await p.await_next() for _ in range(5)]
        clock.advance(1.0)
        out.append(await p.await_next())  # a stall: resync, then back to the grid
        out.append(await p.await_next())
        return out

    ticks = asyncio.run(run())
    assert [t.deadline_ns for t in ticks[:5]] == [20_000_000 * (k + 1) for k in range(5)]
    assert ticks[5].resynced and ticks[5].deadline_ns == 120_000_000 and ticks[5].lateness_ns == 980_000_000
    assert ticks[6] == Tick(6, 1_100_000_000 + 20_000_000, 0, False)


def test_async_pacer_yields_when_late() -> None:
    """An overrunning async loop still lets other tasks run (await_next always yields)."""
    clock = FakeClock()

    async def run() -> int:
        p = Pacer(1000.0, clock, max_behind_periods=math.inf)
        clock.advance(1.0)  # 1000 ticks overdue: all returned without sleeping
        other = 0

        async def bump() -> None:
            nonlocal other
            while True:
                other += 1
                await asyncio.sleep(0)

        task = asyncio.create_task(bump())
        for _ in range(100):
            await p.await_next()
        task.cancel()
        return other

    assert asyncio.run(run()) >= 90


@pytest.mark.realtime
def test_system_clock_paces_in_real_time() -> None:
    """Lower bounds only: a loaded machine can make it slower, never faster."""
    p = Pacer(100.0)
    t0 = time.monotonic()
    ticks = [p.wait() for _ in range(5)]
    assert time.monotonic() - t0 >= 0.04
    assert all(t.lateness_ns >= 0 for t in ticks)
    assert [t.index for t in ticks] == [0, 1, 2, 3, 4]
    stop = threading.Event()
    threading.Timer(0.05, stop.set).start()
    t0 = time.monotonic()
    assert Pacer(0.01).wait(stop) is None  # a 100 s period, cut short by stop
    assert time.monotonic() - t0 < 60.0

    async def run() -> float:
        p = Pacer(100.0)
        t0 = time.monotonic()
        for _ in range(5):
            await p.await_next()
        return time.monotonic() - t0

    assert asyncio.run(run()) >= 0.04
