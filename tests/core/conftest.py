import pytest
import torch


@pytest.fixture()
def torch_single_thread():
    """Run a test's small tensor ops on one thread: on the shared 2-core machine two threads contending
    with other processes make small models several times slower, not faster."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
