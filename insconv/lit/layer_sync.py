"""Synchronised BatchNorm for data-parallel training of the sparse network, on CPU and GPU.

Lightning's ``sync_batchnorm=True`` swaps every BatchNorm for ``torch.nn.SyncBatchNorm``, which
takes dense tensors and runs on GPUs only; this plugin keeps the modules (and so the state dict)
and points each :class:`~insconv.sparse.SparseBatchNorm` at a process group instead.
"""

from __future__ import annotations

import torch.distributed as dist
from lightning.pytorch.plugins.layer_sync import LayerSync
from torch.nn import Module

from insconv.sparse import SparseBatchNorm, data_parallel_world


class SparseBatchNormSync(LayerSync):
    """``Trainer(plugins=[SparseBatchNormSync()])``: while fitting with several processes, every
    SparseBatchNorm normalises over the sites of all of them (one process group of its own, so
    its collectives never interleave with DDP's gradient all-reduce)."""

    def apply(self, model: Module) -> Module:
        if data_parallel_world() == 1:
            return model
        group = dist.new_group()
        dist.barrier(group)  # every process has joined the group before any leaves or uses it
        for m in model.modules():
            if isinstance(m, SparseBatchNorm):
                m.sync_group = group
        return model

    def revert(self, model: Module) -> Module:
        for m in model.modules():
            if isinstance(m, SparseBatchNorm):
                m.sync_group = None
        return model
