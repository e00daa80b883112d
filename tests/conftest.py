import teleserver  # noqa: F401  (sets MUJOCO_GL before mujoco is imported anywhere)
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
