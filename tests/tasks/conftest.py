import pytest
import torch
from trainkit import tiny_cache


@pytest.fixture(scope="session")
def tiny_cache_dir(tmp_path_factory):
    """4 train / 2 val box rooms in the cache layout (10 cm voxels)."""
    return tiny_cache(tmp_path_factory.mktemp("tiny_cache"))


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: threading only costs, and is erratic under load
    yield
    torch.set_num_threads(threads)
