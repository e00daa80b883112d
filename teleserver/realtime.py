"""Real-time scheduling where the system permits it, and the garbage collector kept out of the control tick.

- `make_thread_realtime(priority)`: SCHED_FIFO for the calling thread (Linux applies `sched_setscheduler(0, ...)`
  to the calling thread only). Permitted to root or with CAP_SYS_NICE (docker/compose.yaml adds it); elsewhere it
  fails with EPERM and the caller carries on at normal priority, having said so once.
- `lock_memory()`: mlockall(MCL_CURRENT | MCL_FUTURE), so that the tick never waits for a page to come back from
  swap. Needs the same capability, or a large enough RLIMIT_MEMLOCK.
- `GcScheduler`: automatic collection off (`gc.disable()` after `gc.freeze()` of everything built at start-up);
  the tick thread collects the youngest generation right after its own work, when it has slack before the next
  deadline, and the older ones more rarely, so that no collection lands in the middle of a tick.

A real-time thread that waits on the GIL held by a normal-priority thread gains nothing (priority inversion):
`switch_interval_s` shortens CPython's GIL hand-over interval (5 ms by default) so that the tick gets the GIL at most
that long after it asks for it; the control process keeps no other heavy Python work (the simulator, its cameras
and JPEG encoding live in the simulator process, teleserver.drivers.sim_process).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import logging
import os
import sys
import time
from dataclasses import dataclass
from typing import Iterator, Literal

log = logging.getLogger(__name__)

_MCL_CURRENT, _MCL_FUTURE = 1, 2


@dataclass(frozen=True)
class RealtimeConfig:
    """How the control process asks for real-time service.

    mode: "auto" asks for it and carries on at normal priority where it is refused (saying so once); "off" asks for
      nothing (normal priority, the collector left automatic); "require" refuses to start without it.
    priority: SCHED_FIFO priority of the tick thread (1-99; the state thread and the simulator's physics thread get
      one less).
    io_priority: SCHED_FIFO priority of the Zenoh runtime's threads in the control process (ZENOH_THREADS; they
      block on sockets, so they take the CPU only to move messages); None (default) leaves them at normal
      priority: measured on 2 cores, raising them changed no figure beyond run-to-run noise
      (benchmarks/teleop_benchmark.py --runs split:auto,split:auto+io).
    """

    mode: Literal["auto", "off", "require"] = "auto"
    priority: int = 80
    io_priority: int | None = None
    lock_memory: bool = True
    gc_control: bool = True  # gc.freeze() after start-up, collections scheduled between ticks
    switch_interval_s: float = 0.0005  # CPython's GIL hand-over interval while real-time (default 0.005)

    def __post_init__(self) -> None:
        if self.mode not in ("auto", "off", "require"):
            raise ValueError(f"realtime mode must be 'auto', 'off' or 'require', got {self.mode!r}")
        if not 2 <= self.priority <= 99:
            raise ValueError(f"realtime priority must be in [2, 99] (SCHED_FIFO), got {self.priority}")
        if self.io_priority is not None and not 1 <= self.io_priority < self.priority:
            raise ValueError(f"io_priority must be in [1, priority) or None, got {self.io_priority}")
        if not 1e-5 <= self.switch_interval_s <= 0.1:
            raise ValueError(f"switch_interval_s must be in [1e-5, 0.1] s, got {self.switch_interval_s}")


# Processes started from a real-time thread (a simulator, an encoder, a policy evaluation) begin at SCHED_OTHER:
# SCHED_RESET_ON_FORK keeps a thread's real-time policy its own instead of every child's.
_RESET_ON_FORK = getattr(os, "SCHED_RESET_ON_FORK", 0)


def _policy(tid: int = 0) -> int:
    """The scheduling policy of thread `tid` (0: the calling one) without the reset-on-fork flag."""
    return os.sched_getscheduler(tid) & ~_RESET_ON_FORK


def make_thread_realtime(priority: int) -> str | None:
    """SCHED_FIFO at `priority` for the calling thread, not inherited by the processes it starts; None on success,
    else why not (EPERM, no such API)."""
    if not hasattr(os, "sched_setscheduler"):
        return "this system has no sched_setscheduler (not Linux)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | _RESET_ON_FORK, os.sched_param(priority))
        return None
    except PermissionError:
        return "not permitted (needs root or CAP_SYS_NICE, e.g. docker run --cap-add SYS_NICE)"
    except OSError as e:
        return f"refused: {e}"


def thread_policy() -> str:
    """The calling thread's scheduling policy, e.g. 'SCHED_FIFO 80' or 'SCHED_OTHER nice 0'."""
    if not hasattr(os, "sched_getscheduler"):
        return "unknown"
    pol = _policy()
    if pol in (os.SCHED_FIFO, os.SCHED_RR):
        name = "SCHED_FIFO" if pol == os.SCHED_FIFO else "SCHED_RR"
        return f"{name} {os.sched_getparam(0).sched_priority}"
    return f"SCHED_OTHER nice {os.nice(0)}"


# The Zenoh runtime's threads (tokio workers named by zenoh-runtime: "net-0", "rx-0", "tx-0", "app-0", "acc-0"):
# they carry the set-points, hands and states between the tick and the network, and run the Python callbacks.
ZENOH_THREADS = ("net-", "rx-", "tx-", "app-", "acc-")


def raise_threads(prefixes: tuple[str, ...], priority: int) -> dict[str, str]:
    """SCHED_FIFO at `priority` for this process's threads whose name starts with one of `prefixes` and that are
    not real-time yet (Linux: /proc/self/task/*/comm). Returns {thread name: what happened} for those it tried;
    call it again to catch threads started since (a runtime may grow)."""
    out: dict[str, str] = {}
    if not hasattr(os, "sched_setscheduler"):
        return out
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                name = f.read().strip()
            if not name.startswith(prefixes) or _policy(int(tid)) in (os.SCHED_FIFO, os.SCHED_RR):
                continue
            os.sched_setscheduler(int(tid), os.SCHED_FIFO | _RESET_ON_FORK, os.sched_param(priority))
            out[name] = f"SCHED_FIFO {priority}"
        except PermissionError:
            out[name] = "not permitted"
        except OSError:  # the thread ended meanwhile
            continue
    return out


def renice_threads(prefixes: tuple[str, ...], nice: int) -> int:
    """Niceness `nice` for this process's threads whose name starts with one of `prefixes`; returns how many."""
    n = 0
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return 0
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                if not f.read().startswith(prefixes):
                    continue
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
            n += 1
        except OSError:  # ended meanwhile, or not permitted (a lower niceness than before needs CAP_SYS_NICE)
            continue
    return n


@contextlib.contextmanager
def keep_thread_scheduling() -> Iterator[None]:
    """The calling thread's scheduling policy and priority as they were, whatever the block does to them.

    SVT-AV1 (LeRobot's default video encoder, through PyAV) sets the thread that opens it to SCHED_FIFO 99 when it
    may (root): left so, a later busy loop on that thread would take a core from everything else."""
    if not hasattr(os, "sched_getscheduler"):
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        try:
            if (os.sched_getscheduler(0), os.sched_getparam(0)) != (policy, param):
                os.sched_setscheduler(0, policy, param)
        except OSError as e:  # lowering is always permitted; anything else is said, not raised
            log.warning("could not restore the thread's scheduling: %s", e)


def drop_inherited_realtime(command: str | None = None) -> str | None:
    """A command's first step: the calling (main) thread back to SCHED_OTHER if it began real-time, inherited from
    the thread that started the process (a library such as SVT-AV1 raises the thread that opens it to SCHED_FIFO
    99). Our real-time threads raise themselves (`make_thread_realtime`); everything else of ours is normal work
    that must not starve the machine. Returns what was dropped (e.g. 'SCHED_FIFO 99'), None if nothing was; with
    `command`, says so on stderr in one line."""
    if not hasattr(os, "sched_getscheduler"):
        return None
    if _policy() not in (os.SCHED_FIFO, os.SCHED_RR):
        return None
    found = thread_policy()
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # lowering is always permitted
    except OSError as e:
        log.warning("could not drop the inherited %s: %s", found, e)
        return None
    if command:
        print(f"{command}: started at {found}, inherited from the process that started it: dropped to SCHED_OTHER "
              "(real-time threads raise themselves)", file=sys.stderr)
    return found


def lock_memory() -> str | None:
    """mlockall(current and future pages); None on success, else why not."""
    name = ctypes.util.find_library("c")
    if name is None or not sys.platform.startswith("linux"):
        return "mlockall is not available here"
    libc = ctypes.CDLL(name, use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return f"mlockall refused: {os.strerror(err)} (needs CAP_IPC_LOCK or a larger RLIMIT_MEMLOCK)"
    return None


@dataclass
class RealtimeReport:
    """What the control process got: shown in the status, the start-up lines and the viewer."""

    requested: str  # the config's mode
    tick_policy: str = "SCHED_OTHER nice 0"  # the tick thread's scheduling after set-up
    fifo: bool = False
    memory_locked: bool = False
    gc_controlled: bool = False
    io_threads: int = 0  # Zenoh runtime threads raised to SCHED_FIFO
    refused: str = ""  # why real-time scheduling or memory locking was not applied ("" if it was)
    switch_interval_before_s: float | None = None  # CPython's GIL interval before set-up (restored at the end)

    def line(self) -> str:
        parts = [f"tick thread {self.tick_policy}", f"{self.io_threads} Zenoh threads SCHED_FIFO",
                 "memory locked" if self.memory_locked else "memory not locked",
                 "gc between ticks" if self.gc_controlled else "gc automatic"]
        text = "real-time: " + ", ".join(parts)
        return f"{text} ({self.refused})" if self.refused else text

    def counters(self) -> dict[str, int]:
        return {"realtime.fifo": int(self.fifo), "realtime.memory_locked": int(self.memory_locked),
                "realtime.gc_controlled": int(self.gc_controlled), "realtime.io_threads": self.io_threads}


class GcScheduler:
    """The garbage collector, run by the tick thread between ticks instead of whenever an allocation trips it.

    `start()` freezes what exists (start-up objects are never scanned again) and disables automatic collection;
    `after_tick(slack_ns)` is called by the tick thread after each tick's work: when generation 0 is over its
    threshold it is collected (tens of microseconds), every 10th such time generation 1, and generation 2 at most
    every `full_every_s` and only with at least `full_slack_ns` to the next deadline. `stop()` restores the
    automatic collector. The durations are kept for the status (`gc_ms` percentiles)."""

    def __init__(self, full_every_s: float = 10.0, full_slack_ns: int = 5_000_000) -> None:
        self.full_every_s = full_every_s
        self.full_slack_ns = full_slack_ns
        self.collections = [0, 0, 0]
        self.max_ms = 0.0
        self._young = 0
        self._last_full = time.monotonic()
        self._was_enabled = gc.isenabled()
        self._threshold = gc.get_threshold()[0] or 700
        self.active = False

    def start(self) -> None:
        gc.collect()
        gc.freeze()
        self._was_enabled = gc.isenabled()
        gc.disable()
        self.active = True

    def stop(self) -> None:
        """Automatic collection as before `start` (the frozen objects are scanned again)."""
        if self.active:
            gc.unfreeze()
            if self._was_enabled:
                gc.enable()
        self.active = False

    def after_tick(self, slack_ns: int) -> float:
        """Collect what is due; returns the time spent [ms] (0 if nothing was collected)."""
        if not self.active or gc.get_count()[0] < self._threshold:
            return 0.0
        t0 = time.perf_counter_ns()
        now = time.monotonic()
        if now - self._last_full >= self.full_every_s and slack_ns >= self.full_slack_ns:
            gen, self._last_full = 2, now
        else:
            self._young += 1
            gen = 1 if self._young % 10 == 0 else 0
        gc.collect(gen)
        self.collections[gen] += 1
        ms = (time.perf_counter_ns() - t0) / 1e6
        self.max_ms = max(self.max_ms, ms)
        return ms


def apply_process_realtime(config: RealtimeConfig) -> RealtimeReport:
    """Process-wide set-up (memory locking, the GIL interval), before the control threads start. The tick
    thread then calls `make_thread_realtime` itself and completes the report."""
    report = RealtimeReport(requested=config.mode)
    if config.mode == "off":
        return report
    refused = []
    if config.lock_memory:
        why = lock_memory()
        report.memory_locked = why is None
        if why:
            refused.append(why)
    report.switch_interval_before_s = sys.getswitchinterval()
    sys.setswitchinterval(config.switch_interval_s)
    report.refused = "; ".join(refused)
    return report


def restore_process(report: RealtimeReport) -> None:
    """Undo what `apply_process_realtime` changed that can be undone (the GIL interval; locked memory stays)."""
    if report.switch_interval_before_s is not None:
        sys.setswitchinterval(report.switch_interval_before_s)
        report.switch_interval_before_s = None


__all__ = ["GcScheduler", "drop_inherited_realtime", "keep_thread_scheduling", "RealtimeConfig", "RealtimeReport", "apply_process_realtime", "lock_memory",
           "make_thread_realtime", "raise_threads", "renice_threads", "restore_process", "thread_policy", "ZENOH_THREADS"]
