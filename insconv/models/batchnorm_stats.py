"""BatchNorm running statistics recomputed for the current weights ("precise BN")."""

from __future__ import annotations

from collections.abc import Iterable

import torch
import torch.distributed as dist
from torch import nn

from insconv.sparse import SparseTensor, data_parallel_world


@torch.no_grad()
def recalibrate_batchnorm(net: nn.Module, inputs: Iterable[SparseTensor]) -> int:
    """Set every BatchNorm's running mean / variance of ``net`` to the equal-weight average of
    its batch statistics over ``inputs`` (forward passes in training mode, no gradient).

    Parameters, the modules' momentum and ``net``'s train / eval mode are left as they were.
    Returns the number of inputs used; with none, nothing changes.
    """
    inputs = list(inputs)
    if not inputs:
        return 0
    norms = [m for m in net.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in norms]
    training = net.training
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    net.train()
    try:
        for x in inputs:
            net(x)
    finally:
        for m, mom in zip(norms, momenta):
            m.momentum = mom
        net.train(training)
    return len(inputs)


@torch.no_grad()
def average_running_statistics(net: nn.Module) -> bool:
    """Data-parallel processes: set every BatchNorm's running mean / variance of ``net`` to their
    average over the processes (after each recalibrated its own, equally many inputs, this is the
    equal-weight average over all of them). True when there was more than one process."""
    world = data_parallel_world()
    if world == 1:
        return False
    for m in net.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats:
            for buf in (m.running_mean, m.running_var):
                dist.all_reduce(buf)
                buf.div_(world)
    return True
