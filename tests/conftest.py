import teleserver  # noqa: F401  (sets MUJOCO_GL before mujoco is imported anywhere)
import os

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def _scheduling() -> tuple[int, int] | None:
    import os

    if not hasattr(os, "sched_getscheduler"):
        return None
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


@pytest.fixture(autouse=True)
def _leaves_the_test_thread_scheduling_as_found():
    """Every test leaves pytest's thread at the scheduling it found. A leak is inherited by every process started
    later (servers, simulators, policy evaluations) and by every test after it: SVT-AV1, opened on this thread by a
    codec probe without `keep_thread_scheduling`, once left the whole rest of a suite at SCHED_FIFO 99. Restored,
    then the test fails."""
    before = _scheduling()
    yield
    after = _scheduling()
    if after != before:
        import os

        os.sched_setscheduler(0, before[0], os.sched_param(before[1]))
        pytest.fail(f"the test left pytest's thread at scheduling policy {after[0]} priority {after[1]} (found "
                    f"{before[0]} / {before[1]}): wrap what changes it in teleserver.realtime.keep_thread_scheduling")


# ---------------------------------------------------------------------------------------- scheduling stalls
# A sleeper process beside the suite measures how late the machine wakes it (10 ms sleeps): whole-process stalls of a
# loaded or shared machine (a VM descheduled, CPU burners beside the suite), which the end-to-end tests' tolerances
# must cover (STALL_TOLERANT_S and the like). The summary names the longest and the tests they fell in; a failed
# test's report lists the stalls during it, so a failure can be told from a stall. A process, not a thread: a
# thread of pytest would also count the GIL held by a test. Times are CLOCK_MONOTONIC, the same in both processes.
# Its own session (Ctrl-C is pytest's to handle); it ends, and removes its file, when pytest is gone.
_STALL_MS = 50.0
_SAMPLER = f"""
import os, sys, time
parent, path = os.getppid(), sys.argv[1]
out = open(path, "w", buffering=1)
while os.getppid() == parent:
    t = time.monotonic()
    time.sleep(0.01)
    late_ms = (time.monotonic() - t - 0.01) * 1e3
    if late_ms > {_STALL_MS}:
        out.write(f"{{t:.3f}} {{late_ms:.0f}}\\n")
out.close()
os.unlink(path)
"""
_stalls: dict = {"proc": None, "path": None, "tests": []}


def _read_stalls() -> list[tuple[float, float]]:
    try:
        with open(_stalls["path"]) as f:
            return [(float(a), float(b)) for a, b in (line.split() for line in f if line.count(" ") == 1)]
    except (OSError, TypeError, ValueError):
        return []


def pytest_configure(config):
    import subprocess
    import sys
    import tempfile

    _stalls["tests"] = []
    if config.option.collectonly or _stalls["proc"] is not None:
        return
    path = tempfile.NamedTemporaryFile(prefix="stalls-", suffix=".txt", delete=False).name
    _stalls["path"] = path
    _stalls["proc"] = subprocess.Popen([sys.executable, "-c", _SAMPLER, path], stdin=subprocess.DEVNULL,
                                       start_new_session=True)


def pytest_unconfigure(config):
    import os

    if _stalls["proc"] is not None:
        _stalls["proc"].kill()
        _stalls["proc"].wait()
        try:
            os.unlink(_stalls["path"])
        except OSError:
            pass
        _stalls["proc"] = None


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    import time

    t0 = time.monotonic()
    try:
        yield
    finally:
        item._stall_window = (t0, time.monotonic())
        _stalls["tests"].append((item.nodeid, *item._stall_window))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    window = getattr(item, "_stall_window", None)
    if report.failed and call.when == "call" and window is not None and _stalls["proc"] is not None:
        t0, t1 = window
        during = [(t, ms) for t, ms in _read_stalls() if t0 - 0.1 <= t <= t1]
        text = (", ".join(f"{ms:.0f} ms at +{t - t0:.1f} s" for t, ms in during)
                or f"none over {_STALL_MS:.0f} ms")
        report.sections.append(("scheduling stalls of this machine during the test", text))


def pytest_terminal_summary(terminalreporter):
    if _stalls["proc"] is None:
        return
    stalls = _read_stalls()

    def test_at(t: float) -> str:
        return next((n for n, a, b in _stalls["tests"] if a - 0.1 <= t <= b), "between tests")

    over = lambda ms: sum(1 for _, d in stalls if d > ms)  # noqa: E731
    line = (f"scheduling stalls (a sleeper process woken late): {len(stalls)} over {_STALL_MS:.0f} ms, "
            f"{over(250)} over 250 ms, {over(1000)} over 1 s")
    terminalreporter.write_sep("-", line)
    for t, ms in sorted(stalls, key=lambda s: -s[1])[:5]:
        terminalreporter.write_line(f"  {ms:.0f} ms during {test_at(t)}")
    # Where the suite ran, for a failure seen in one place only: CI's test process sits in the default autogroup
    # (the kernel shows it as nothing), a shell of its own session in one of its own, with its nice level.
    try:
        group = open("/proc/self/autogroup").read().strip() or "the default one"
    except OSError:
        group = "none (autogroup scheduling off or not shown)"
    try:
        load = f"load average {os.getloadavg()[0]:.1f} at the end"
    except OSError:
        load = "no load average"
    terminalreporter.write_line(f"  autogroup of the test process: {group}; {os.cpu_count()} CPUs, {load}")
