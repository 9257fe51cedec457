"""Callbacks: per-process torch CPU threads (also inside ddp_spawn workers)."""

from __future__ import annotations

import os

import torch
from lightning.pytorch import Callback, LightningModule, Trainer


class TorchThreads(Callback):
    """Set ``torch.set_num_threads`` in every training process at setup.

    ``threads=None`` leaves a single process alone and gives each of several CPU processes on
    one machine ``cpu_count // processes`` threads (2 ddp_spawn workers on 2 cores: 1 each),
    since oversubscribed intra-op threads slow sparse scatter/gather badly.
    """

    def __init__(self, threads: int | None = None) -> None:
        if threads is not None and int(threads) < 1:
            raise ValueError(f"threads: must be >= 1 or None, got {threads}")
        self.threads = None if threads is None else int(threads)

    def resolved(self, trainer: Trainer) -> int | None:
        if self.threads is not None:
            return self.threads
        procs = int(getattr(trainer, "num_devices", 1) or 1)
        if procs > 1 and trainer.strategy.root_device.type == "cpu":
            return max(1, (os.cpu_count() or 1) // procs)
        return None

    def setup(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        n = self.resolved(trainer)
        if n is not None:
            torch.set_num_threads(n)
