"""TorchThreads: per-process CPU threads."""

import os
from types import SimpleNamespace

import pytest
import torch

from insconv.lit.callbacks import TorchThreads


def _trainer(devices, device="cpu"):
    return SimpleNamespace(num_devices=devices, strategy=SimpleNamespace(root_device=torch.device(device)))


def test_resolution_and_setup():
    assert TorchThreads(3).resolved(_trainer(1)) == 3
    assert TorchThreads().resolved(_trainer(1)) is None  # a single process keeps torch's default
    assert TorchThreads().resolved(_trainer(2)) == max(1, (os.cpu_count() or 1) // 2)
    assert TorchThreads().resolved(_trainer(64)) == 1
    TorchThreads(1).setup(_trainer(1), None, "fit")
    assert torch.get_num_threads() == 1
    with pytest.raises(ValueError, match="threads"):
        TorchThreads(0)
