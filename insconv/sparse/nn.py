"""Sparse layers: modules that own only weights; kernel maps come from the tensor's cache."""

from __future__ import annotations

import math

import torch
import torch.distributed as dist
from torch import Tensor, nn

from insconv.sparse.conv import sparse_conv
from insconv.sparse.tensor import SparseTensor


def _init_conv_weight(weight: Tensor, fan_in: int) -> None:
    # Same scheme as torch.nn.Conv3d's default (kaiming_uniform with a = sqrt(5)).
    bound = 1.0 / math.sqrt(fan_in) if fan_in else 0.0
    nn.init.uniform_(weight, -bound, bound)


class _SparseConvBase(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_volume: int, bias: bool) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.weight = nn.Parameter(torch.empty(kernel_volume, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        _init_conv_weight(self.weight, in_channels * kernel_volume)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, bias={self.bias is not None}"


class SubMConv3d(_SparseConvBase):
    """Submanifold conv: outputs on the input sites. weight ``[k^3, C_in, C_out]``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, dilation: int = 1,
                 bias: bool = False):
        super().__init__(in_channels, out_channels, kernel_size**3, bias)
        self.kernel_size = kernel_size
        self.dilation = dilation

    def forward(self, x: SparseTensor) -> SparseTensor:
        kmap = x.submanifold_map(self.kernel_size, self.dilation)
        return x.replace(sparse_conv(x.feats, self.weight, kmap, self.bias))


class SparseDownConv3d(_SparseConvBase):
    """Stride-2, kernel-2 conv: outputs on the parent cells. weight ``[8, C_in, C_out]``."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = False):
        super().__init__(in_channels, out_channels, 8, bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        parents, kmap = x.down()
        feats = sparse_conv(x.feats, self.weight, kmap, self.bias)
        return SparseTensor(parents, feats, x.stride * 2, x.cache, _checked=True)


class SparseUpConv3d(_SparseConvBase):
    """Transposed stride-2, kernel-2 conv restoring the sites of ``fine`` (the tensor that was
    downsampled to ``x``). weight ``[8, C_in, C_out]``."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = False):
        super().__init__(in_channels, out_channels, 8, bias)

    def forward(self, x: SparseTensor, fine: SparseTensor) -> SparseTensor:
        if fine.stride * 2 != x.stride:
            raise ValueError(f"up conv from stride {x.stride} needs a fine tensor of stride {x.stride // 2}, "
                             f"got {fine.stride}")
        parents, kmap = fine.down()
        if parents.shape[0] != len(x) or not (x.coords is parents or torch.equal(x.coords, parents)):
            raise ValueError("the coarse tensor does not match the downsampling of `fine`")
        feats = sparse_conv(x.feats, self.weight, kmap.transpose(), self.bias)
        return fine.replace(feats)


class SparseLinear(nn.Module):
    """Per-site linear map (a 1x1x1 conv) ``[N, C_in] -> [N, C_out]``."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(self.linear(x.feats))


def data_parallel_world() -> int:
    """Processes of the default ``torch.distributed`` group (1 when none is initialised)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm over all sites of the batch (statistics per channel).

    ``sync_group``: a ``torch.distributed`` process group (set by the trainer for data-parallel
    training, e.g. :class:`insconv.lit.layer_sync.SparseBatchNormSync`); in training mode the
    statistics are then those of the sites of every process in it, as if their batches were
    one. Not part of the state dict.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.sync_group = None

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        if self.training and self.sync_group is not None:
            return x.replace(_synced_batch_norm(self, x.feats, self.sync_group))
        return x.replace(super().forward(x.feats))


def _synced_batch_norm(bn: nn.BatchNorm1d, x: Tensor, group) -> Tensor:
    """``bn`` in training mode over the rows ``x [N, C]`` of every process of ``group``.

    Each process contributes (rows, mean, centred sum of squares) per channel in float64 into its
    own slot of a ``[world, 2C + 1]`` table, summed over the group by an autograd-aware all-reduce
    (its backward sums the gradients over the group, so each process's input gets the gradient
    of every process's loss through the shared statistics); the slots are combined by Chan's
    parallel formula. The running statistics advance as in :func:`torch.nn.functional.batch_norm`.
    """
    # only data-parallel training gets here; builds without torch.distributed lack the module
    from torch.distributed.nn.functional import all_reduce

    world, rank = dist.get_world_size(group), dist.get_rank(group)
    c = x.shape[1]
    xf = x.to(torch.promote_types(x.dtype, torch.float32))
    xd = xf.double()
    n = float(x.shape[0])
    mean_r = xd.mean(0) if n else xd.new_zeros(c)
    m2_r = ((xd - mean_r) ** 2).sum(0)
    own = torch.cat([mean_r.new_tensor([n]), mean_r, m2_r])
    table = torch.zeros(world, 2 * c + 1, dtype=torch.float64, device=x.device)
    table = all_reduce(table.index_copy(0, torch.tensor([rank], device=x.device), own[None]), group=group)
    counts, means, m2s = table[:, :1], table[:, 1 : c + 1], table[:, c + 1 :]
    total = float(counts.sum())
    if total == 0:
        return xf
    mean = (counts * means).sum(0) / total
    m2 = (m2s + counts * (means - mean) ** 2).sum(0)
    var = m2 / total
    if bn.track_running_stats:
        with torch.no_grad():
            bn.num_batches_tracked.add_(1)
            f = 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else bn.momentum
            unbiased = m2 / max(total - 1.0, 1.0)
            bn.running_mean.mul_(1 - f).add_(mean.to(bn.running_mean.dtype), alpha=f)
            bn.running_var.mul_(1 - f).add_(unbiased.to(bn.running_var.dtype), alpha=f)
    scale = torch.rsqrt(var + bn.eps).to(xf.dtype)
    y = (xf - mean.to(xf.dtype)) * scale
    if bn.affine:
        y = y * bn.weight.to(xf.dtype) + bn.bias.to(xf.dtype)
    return y


class SparseReLU(nn.ReLU):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class SparseLeakyReLU(nn.LeakyReLU):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))
