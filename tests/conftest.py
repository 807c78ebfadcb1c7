"""Shared fixtures."""

import pytest
import torch


@pytest.fixture
def float64_default():
    """float64 as torch's default dtype inside one test only (set at import, it leaks into the
    module-level tensors of every test module collected after it). Use with
    ``pytestmark = pytest.mark.usefixtures("float64_default")``."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)
