"""Suite-wide settings: one torch thread (small tensors; on 2 shared cores, spin-waiting threads made small
loops 10-30x slower), restored after the session, and set again before each test (a recipe under test may change
it, e.g. ``--threads``)."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def _one_torch_thread_per_test(_one_torch_thread):
    torch.set_num_threads(1)
    yield
