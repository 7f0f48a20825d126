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


@pytest.fixture(autouse=True)
def float64_default():
    """Tests run in float64 (the library's training default); restored afterwards."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)
