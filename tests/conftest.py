import pytest
import torch


@pytest.fixture(autouse=True)
def float64_default():
    """Tests run in float64 (the library's training default); restored afterwards."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)
