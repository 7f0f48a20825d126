import os

import pytest
import torch

if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    # Parallel workers share the cores: torch's own threads would fight over them.
    _workers = int(os.environ["PYTEST_XDIST_WORKER_COUNT"])
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // _workers))


@pytest.fixture(autouse=True)
def float64_default():
    """Tests run in float64 (the library's training default); restored afterwards."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


# The longest files (seconds on 2 cores, one thread: reduced learning runs) go first, so
# that the two xdist workers (a file each at a time) finish together.
_SLOW_FIRST = (
    "test_scenario_quadrotor_imu_gps.py",
    "test_scenario_se3_stereo.py",
    "test_training.py",
    "test_float32_long_runs.py",
    "test_float32_training.py",
    "test_scenarios_planar.py",
    "test_gating.py",
)


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.path.name
        return _SLOW_FIRST.index(name) if name in _SLOW_FIRST else len(_SLOW_FIRST)

    items.sort(key=rank)
