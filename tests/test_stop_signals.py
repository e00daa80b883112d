"""The commands' stop-on-signal handlers never deadlock on the stop event (teleserver.stop_signals)."""

import subprocess
import sys
import textwrap

# A signal handler runs on the main thread; here it runs while that thread holds the event's internal lock, the
# state of a main thread inside `stop.wait()` (what left `teleserver router` running after a SIGTERM). A handler
# that calls stop.set() itself deadlocks there; the child runs under a timeout so a regression fails, not hangs.
CHILD = textwrap.dedent("""
    import signal, threading
    from teleserver.stop_signals import stop_on

    stop = threading.Event()
    stop_on(stop, signal.SIGUSR1)
    for _ in range(3):
        stop.clear()
        with stop._cond:  # held, as inside Event.wait
            signal.raise_signal(signal.SIGUSR1)
        assert stop.wait(5), "the signal did not set the stop event"
    print("stopped")
""")


def test_a_signal_arriving_inside_event_wait_still_stops():
    p = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=30)
    assert p.returncode == 0 and p.stdout.strip() == "stopped", p.stderr


def test_the_old_handler_deadlocks_in_that_state():
    """The check above can fail: with `signal.signal(sig, lambda *_: stop.set())` the child hangs."""
    old = CHILD.replace("stop_on(stop, signal.SIGUSR1)", "signal.signal(signal.SIGUSR1, lambda *_: stop.set())")
    try:
        subprocess.run([sys.executable, "-c", old], capture_output=True, text=True, timeout=5)
    except subprocess.TimeoutExpired:
        return
    raise AssertionError("the direct stop.set() handler did not deadlock: the test no longer models the bug")
