"""Stopping a command's loops on SIGINT / SIGTERM without deadlocking on the stop event.

A Python signal handler runs on the main thread between two bytecodes, possibly while that thread is inside
`stop.wait()` holding the event's internal lock: a handler that calls `stop.set()` itself then waits for that lock
forever (seen: `teleserver router` ignoring SIGTERM for good after a signal landed inside `Event.wait`). The
handler here only starts a thread that sets the event once the main thread has let go of the lock.
"""

from __future__ import annotations

import signal
import threading


def stop_on(stop: threading.Event, *signals: signal.Signals) -> None:
    """Set `stop` when one of `signals` arrives (call from the main thread)."""

    def handler(signum: int, frame: object) -> None:
        threading.Thread(target=stop.set, name=f"stop-on-{signal.Signals(signum).name}", daemon=True).start()

    for sig in signals:
        signal.signal(sig, handler)


__all__ = ["stop_on"]
