"""Shared pytest configuration: deterministic seeds, a small thread count, offline loggers."""

import os

import pytest
import torch

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")
os.environ.setdefault("HYDRA_FULL_ERROR", "1")


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


from trainkit import tiny_cache_dir  # noqa: E402, F401  (the tiny cache fixture, for tests/ itself)
