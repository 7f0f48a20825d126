import os

import pytest
import torch

if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    # Parallel workers share the cores: torch's own threads would fight over them.
    _workers = int(os.environ["PYTEST_XDIST_WORKER_COUNT"])
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // _workers))
    # The same for torch.compile's compile workers (read when inductor first loads): one
    # per xdist worker. Alone on 2 cores, a compiled camera step took 59 s with one
    # against 69 s with inductor's default (one per core).
    os.environ.setdefault("TORCHINDUCTOR_COMPILE_THREADS", "1")


@pytest.fixture
def threads():
    """Set torch's thread count for a test (restored after)."""
    before = torch.get_num_threads()
    yield torch.set_num_threads
    torch.set_num_threads(before)


# The slowest files first, slowest to fastest (per-file sums of `pytest --durations=80`, 2
# workers on 2 cores: ≈ 285 s down to 44 s), the rest after them in their usual order. With
# `--dist loadfile` a file runs whole on one worker, and xdist's default order (most tests
# first, pyproject's `--no-loadscope-reorder` turns it off) left the one-test scenario
# files for last, one worker busy with them while the other idled: a longest-first order
# keeps both busy to the end.
SLOWEST_FIRST = (
    "test_lean_step.py",
    "test_scenario_se3_stereo.py",
    "test_float32_long_runs.py",
    "test_training.py",
    "test_scenario_quadrotor_imu_gps.py",
    "test_gating.py",
    "test_scenarios_planar.py",
    "test_float32_training.py",
    "test_ddp.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: keeps the rest


@pytest.fixture(autouse=True)
def float64_default():
    """Tests run in float64 (the library's training default); restored afterwards."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


@pytest.fixture(autouse=True)
def fresh_compile_caches():
    """Each test starts with torch.compile's in-memory caches empty, so that one test's
    compilations cannot change a later test's numerical path (measured: the float32
    stationary-point fit run after tests/test_lean_step.py in one process ended at
    max |∂L/∂θ| 3.7e-3 instead of below 1e-3). Dynamo keeps the compiled frames of the
    filter's step per code object, across filter instances, and ran the step uncompiled
    past its recompile limit of 8 (reproduced: four batch sizes, then every step eager);
    the filter now sets its own limit (``torchekf.filter.COMPILE_LIMIT``) and warns past
    it, and a test's compilations still do not reach the next test."""
    import torch._dynamo

    torch._dynamo.reset()
    yield
