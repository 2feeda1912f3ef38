"""Shared fixtures."""

import pytest


@pytest.fixture
def one_torch_thread():
    """Run a test on one torch thread (network unit tests are much faster so on a busy 2-core machine)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
