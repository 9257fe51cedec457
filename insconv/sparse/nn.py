"""Sparse layers: modules that own only weights; kernel maps come from the tensor's cache."""

from __future__ import annotations

import math

import torch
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


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm over all sites of the batch (statistics per channel)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class SparseReLU(nn.ReLU):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class SparseLeakyReLU(nn.LeakyReLU):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))
