"""Child processes that end with the process that started them (Linux's PR_SET_PDEATHSIG).

`policy study` starts `policy collect` / `policy eval` parts and a pool of trainings. A study killed by a signal
its children do not get (`kill PID`, an OOM kill) would otherwise leave them running, writing the checkpoints a
restarted study resumes from. The parts learn their parent from the environment (`PARENT_ENV`, read once at
`policy` start-up and removed, so their own children do not inherit it) instead of a `preexec_fn`, which is unsafe
in a process with threads (the study's torch threads, when it trains in-process).
"""

from __future__ import annotations

import ctypes
import os
import signal

PARENT_ENV = "POLICY_PARENT_PID"
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent_pid: int) -> None:
    """Be sent SIGTERM when the process that started this one ends (a no-op where prctl is missing), and end now
    if it has already gone."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux
        return
    if os.getppid() != parent_pid:
        os._exit(1)


def die_with_parent_from_env() -> None:
    """In a process started with `child_env()`: die with that parent; nothing without the variable."""
    pid = os.environ.pop(PARENT_ENV, None)
    if pid is not None and pid.isdigit():
        die_with_parent(int(pid))


def child_env(env: dict[str, str]) -> dict[str, str]:
    """`env` for a child process that is to end with this one (it calls `die_with_parent_from_env`)."""
    return env | {PARENT_ENV: str(os.getpid())}


__all__ = ["PARENT_ENV", "child_env", "die_with_parent", "die_with_parent_from_env"]
