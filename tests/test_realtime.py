"""Real-time service where the system permits it (teleserver.realtime) and the server's use of it: SCHED_FIFO for
the tick thread alone, the refusal said once and carried on from (mode auto) or fatal (mode require), the garbage
collector run between ticks, and what the status reports. Where this process may not use SCHED_FIFO (no root,
no CAP_SYS_NICE) the tests check the refusal path instead of skipping: both paths are tested in fresh
interpreters, one of them with CAP_SYS_NICE dropped (as in a container without it)."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import json
import os
import subprocess
import sys
import textwrap
import threading

import pytest

from teleserver.realtime import (
    GcScheduler,
    RealtimeConfig,
    RealtimeReport,
    drop_inherited_realtime,
    make_thread_realtime,
    thread_policy,
)


def _fifo_permitted() -> bool:
    return _in_a_thread(lambda: make_thread_realtime(10)) is None


def test_config_is_validated():
    for bad in ({"mode": "fast"}, {"priority": 1}, {"priority": 100}, {"switch_interval_s": 0.0}):
        with pytest.raises(ValueError):
            RealtimeConfig(**bad)


def test_fifo_applies_to_the_calling_thread_only():
    got: list[tuple[str | None, str]] = []

    def worker() -> None:
        why = make_thread_realtime(20)
        got.append((why, thread_policy()))

    before = thread_policy()
    t = threading.Thread(target=worker)
    t.start()
    t.join()
    why, policy = got[0]
    if why is None:
        assert policy == "SCHED_FIFO 20"
    else:
        assert "not permitted" in why or "refused" in why
        assert policy.startswith("SCHED_OTHER")
    assert thread_policy() == before  # this thread is untouched either way


def _in_a_thread(fn):
    out: list = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join()
    return out[0]


CHILD_POLICY = "import os; print(os.sched_getscheduler(0) & ~getattr(os, 'SCHED_RESET_ON_FORK', 0))"


def test_a_real_time_thread_starts_its_children_at_normal_priority():
    """SCHED_RESET_ON_FORK: a process started from the tick thread (or any of ours made real-time) does not
    inherit SCHED_FIFO; a thread raised by other means (here plain sched_setscheduler, as SVT-AV1 does) passes it
    on, which is what the commands' drop_inherited_realtime undoes."""
    if not _fifo_permitted():
        pytest.skip("SCHED_FIFO is not permitted here: there is nothing to inherit")

    def child_policy(raise_thread) -> tuple[int, str]:
        raise_thread()
        out = subprocess.run([sys.executable, "-c", CHILD_POLICY], capture_output=True, text=True, check=True)
        return int(out.stdout), thread_policy()

    ours = _in_a_thread(lambda: child_policy(lambda: make_thread_realtime(15)))
    assert ours == (os.SCHED_OTHER, "SCHED_FIFO 15")
    plain = _in_a_thread(lambda: child_policy(lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(15))))
    assert plain == (os.SCHED_FIFO, "SCHED_FIFO 15")


def test_every_command_drops_an_inherited_real_time_policy():
    """`teleserver`, `teleclient` and `policy` started from a SCHED_FIFO thread that passes it on (a library that
    raised the thread, as SVT-AV1 does) run at SCHED_OTHER and say so once; the function alone reports it."""
    if not _fifo_permitted():
        pytest.skip("SCHED_FIFO is not permitted here: there is nothing to inherit")

    def dropped_in_a_fifo_thread():
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(15))
        return drop_inherited_realtime(), thread_policy()

    found, now = _in_a_thread(dropped_in_a_fifo_thread)
    assert found == "SCHED_FIFO 15" and now.startswith("SCHED_OTHER")
    assert drop_inherited_realtime() is None  # nothing to drop on this thread

    bindir = os.path.dirname(sys.executable)
    probe = ("import os, sys, runpy; sys.argv = [sys.argv[1], *sys.argv[2:]]; "
             "import atexit; atexit.register(lambda: print('policy-at-exit', "
             "os.sched_getscheduler(0) & ~getattr(os, 'SCHED_RESET_ON_FORK', 0), file=sys.stderr)); "
             "runpy.run_path(sys.argv[0], run_name='__main__')")

    def run_from_fifo(command: list[str]):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(15))
        try:
            return subprocess.run([sys.executable, "-c", probe, os.path.join(bindir, command[0]), *command[1:]],
                                  capture_output=True, text=True, timeout=120)
        finally:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    for command in (["teleserver", "config", "show"], ["teleclient", "--show-config"],
                    ["policy", "train", "--show-config"]):
        r = _in_a_thread(lambda c=command: run_from_fifo(c))
        assert r.returncode == 0, (command, r.stderr[-2000:])
        lines = [ln for ln in r.stderr.splitlines() if "inherited from the process that started it" in ln]
        assert lines == [f"{command[0]}: started at SCHED_FIFO 15, inherited from the process that started it: "
                         "dropped to SCHED_OTHER (real-time threads raise themselves)"], r.stderr[-2000:]
        assert f"policy-at-exit {os.SCHED_OTHER}" in r.stderr, r.stderr[-2000:]


def test_gc_scheduler_collects_between_ticks_only_and_restores_the_collector():
    was = gc.isenabled()
    g = GcScheduler(full_every_s=0.0, full_slack_ns=10**9)
    g.start()
    try:
        assert not gc.isenabled()
        assert g.after_tick(0) == 0.0 and g.collections == [0, 0, 0]  # just collected: nothing due
        junk = [[i] for i in range(5 * gc.get_threshold()[0])]  # live allocations over generation 0's threshold
        g.after_tick(0)  # no slack: a young collection, never the full one
        assert g.collections[2] == 0 and g.collections[0] + g.collections[1] >= 1
        junk += [[i] for i in range(5 * gc.get_threshold()[0])]
        g.after_tick(2 * 10**9)  # plenty of slack and the full collection is due
        del junk
        assert g.collections[2] == 1
    finally:
        g.stop()
    assert gc.isenabled() == was and gc.get_freeze_count() == 0


def test_report_line_and_counters():
    r = RealtimeReport(requested="auto", tick_policy="SCHED_OTHER nice 0", refused="SCHED_FIFO not permitted")
    assert "not permitted" in r.line() and "memory not locked" in r.line()
    assert r.counters() == {"realtime.fifo": 0, "realtime.memory_locked": 0, "realtime.gc_controlled": 0,
                            "realtime.io_threads": 0}


SERVER = textwrap.dedent("""
    import asyncio, json, os, sys
    import teleserver
    from teleserver.drivers.sim import SimDriver, SimDriverConfig
    from teleserver.realtime import RealtimeConfig
    from teleserver.server.app import TeleServer
    from teleserver.server.config import ServerConfig
    from teleproto.session import server_default
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # a policy inherited from the parent's thread
    cfg = ServerConfig(transport=server_default(int(sys.argv[2])), publish_cameras=False,
                       sim=SimDriverConfig(cameras=()), realtime=RealtimeConfig(mode=sys.argv[1], lock_memory=False))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    async def main():
        stop = asyncio.Event()
        run = asyncio.create_task(server.run(stop))
        started = asyncio.create_task(server.started.wait())
        await asyncio.wait([run, started], return_when=asyncio.FIRST_COMPLETED)
        if run.done():
            print(json.dumps({"error": repr(run.exception())}), flush=True)
            return
        while server.tick < 10:
            await asyncio.sleep(0.01)
        st = server.status()
        stop.set()
        await run
        print(json.dumps({"counters": {k: v for k, v in st.counters.items() if k.startswith("realtime.")},
                          "line": server.realtime.line(), "tick": server.tick}), flush=True)
    asyncio.run(main())
""")


_PR_CAPBSET_DROP, _CAP_SYS_NICE = 24, 23  # linux/prctl.h, linux/capability.h


def _drop_sys_nice() -> None:
    """preexec_fn: CAP_SYS_NICE out of the bounding set, so that the exec'd interpreter (even as root) has it not:
    a container without --cap-add SYS_NICE."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.prctl(_PR_CAPBSET_DROP, _CAP_SYS_NICE, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP, CAP_SYS_NICE)")


def _serve(mode: str, drop: bool) -> dict:
    from test_teleop_e2e import free_port

    out = subprocess.run([sys.executable, "-c", SERVER, mode, str(free_port())], capture_output=True, text=True,
                         timeout=120, preexec_fn=_drop_sys_nice if drop else None)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("drop", [False, True], ids=["as-is", "unprivileged"])
def test_server_auto_uses_fifo_where_permitted_and_says_so_where_not(drop):
    if drop and os.geteuid() != 0:
        pytest.skip("dropping the capability needs root (this process is unprivileged: the as-is case tests the "
                    "refusal)")
    permitted = _fifo_permitted() and not drop
    got = _serve("auto", drop)
    assert "error" not in got, got
    assert got["tick"] >= 10  # it runs either way
    assert got["counters"]["realtime.fifo"] == int(permitted)
    assert got["counters"]["realtime.gc_controlled"] == 1
    if permitted:
        assert "tick thread SCHED_FIFO 80" in got["line"]
    else:
        assert "SCHED_OTHER" in got["line"] and "not permitted" in got["line"]


def test_server_require_refuses_to_start_without_fifo():
    if os.geteuid() != 0 and not _fifo_permitted():
        drop = False  # already unprivileged
    elif os.geteuid() == 0:
        drop = True  # CAP_SYS_NICE dropped
    else:
        pytest.skip("this process may use SCHED_FIFO without being root: no way to take it away here")
    got = _serve("require", drop)
    assert "real-time scheduling required but not granted" in got["error"]


def test_the_viewer_shows_which_scheduling_applies_and_a_backend_fault():
    from teleproto.messages import ServerStatus
    from teleserver.viewer.panels import status_markdown

    def shown(counters: dict) -> str:
        st = ServerStatus(source="hold", holder=None, rates_hz={}, latencies_ms={}, counters=counters, message="m")
        return status_markdown(st, None, {})

    assert "| tick scheduling | SCHED_FIFO, memory locked, gc between ticks |" in shown(
        {"realtime.fifo": 1, "realtime.memory_locked": 1, "realtime.gc_controlled": 1})
    assert "| tick scheduling | normal priority |" in shown({"realtime.fifo": 0, "backend.fault": 0})
    assert "| tick scheduling | - |" in shown({})  # an older server says nothing about it
    assert "faulted" in shown({"realtime.fifo": 0, "backend.fault": 1})
    assert "faulted" not in shown({"realtime.fifo": 0, "backend.fault": 0})
