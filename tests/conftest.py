import teleserver  # noqa: F401  (sets MUJOCO_GL before mujoco is imported anywhere)
import numpy as np
import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests marked `realtime` (whole modules: servers, clients, simulators and browsers racing the wall clock on
    a shared 2-core machine) get one retry after a failure (pytest-rerunfailures; reported as R in the summary).
    A real regression fails twice; a process stalled for a second by the machine does not fail the run."""
    if not config.pluginmanager.hasplugin("rerunfailures"):
        return
    for item in items:
        if item.get_closest_marker("realtime") and not item.get_closest_marker("flaky"):
            item.add_marker(pytest.mark.flaky(reruns=1, reruns_delay=1))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
