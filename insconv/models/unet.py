"""Sparse UNet backbone (SparseConvNet / INS-Conv layout) built from insconv.sparse layers.

Level ``l`` (0-based) has ``m * (l + 1)`` channels and works at stride ``2**l``. Each level has
``reps`` pre-activation residual blocks (BN-ReLU-SSC, BN-ReLU-SSC) before going down and after
coming back up; down/up are BN-ReLU + stride-2 conv / transposed conv; the skip connection is a
channel concat followed by blocks whose first one maps ``2 * C -> C`` with a 1x1 conv on its
skip path.
"""

from __future__ import annotations

from torch import nn

from insconv.sparse import (
    SparseBatchNorm,
    SparseDownConv3d,
    SparseLinear,
    SparseReLU,
    SparseTensor,
    SparseUpConv3d,
    SubMConv3d,
    add,
    cat,
)

BN_MOMENTUM = 0.1


class ResidualBlock(nn.Module):
    """Pre-activation block: ``y = skip(x) + conv2(relu(bn2(conv1(relu(bn1(x))))))``.

    ``skip`` is the identity when ``in_channels == out_channels``, else a 1x1 conv without bias.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.bn1 = SparseBatchNorm(in_channels, momentum=BN_MOMENTUM)
        self.relu1 = SparseReLU()
        self.conv1 = SubMConv3d(in_channels, out_channels, 3)
        self.bn2 = SparseBatchNorm(out_channels, momentum=BN_MOMENTUM)
        self.relu2 = SparseReLU()
        self.conv2 = SubMConv3d(out_channels, out_channels, 3)
        self.skip = SparseLinear(in_channels, out_channels, bias=False) if in_channels != out_channels else None

    def forward(self, x: SparseTensor) -> SparseTensor:
        h = self.conv1(self.relu1(self.bn1(x)))
        h = self.conv2(self.relu2(self.bn2(h)))
        return add(self.skip(x) if self.skip is not None else x, h)


class UNetLevel(nn.Module):
    """One level of the UNet and (recursively) everything below it."""

    def __init__(self, channels: list[int], reps: int) -> None:
        super().__init__()
        c = channels[0]
        self.pre_blocks = nn.ModuleList(ResidualBlock(c, c) for _ in range(reps))
        self.inner: UNetLevel | None = None
        if len(channels) > 1:
            c_next = channels[1]
            self.down_bn = SparseBatchNorm(c, momentum=BN_MOMENTUM)
            self.down_relu = SparseReLU()
            self.down = SparseDownConv3d(c, c_next)
            self.inner = UNetLevel(channels[1:], reps)
            self.up_bn = SparseBatchNorm(c_next, momentum=BN_MOMENTUM)
            self.up_relu = SparseReLU()
            self.up = SparseUpConv3d(c_next, c)
            self.post_blocks = nn.ModuleList(
                ResidualBlock(2 * c if i == 0 else c, c) for i in range(reps)
            )

    def forward(self, x: SparseTensor) -> SparseTensor:
        for block in self.pre_blocks:
            x = block(x)
        if self.inner is None:
            return x
        h = self.inner(self.down(self.down_relu(self.down_bn(x))))
        h = self.up(self.up_relu(self.up_bn(h)), x)
        h = cat([x, h])
        for block in self.post_blocks:
            h = block(h)
        return h


class SparseUNet(nn.Module):
    """Stem SSC ``in_channels -> m``, ``levels`` UNet levels with ``m * (1..levels)`` channels,
    final BN-ReLU. ``forward(SparseTensor [N, in_channels]) -> SparseTensor [N, m]``."""

    def __init__(self, in_channels: int = 3, m: int = 32, levels: int = 7, reps: int = 2) -> None:
        super().__init__()
        if levels < 1 or reps < 1 or m < 1 or in_channels < 1:
            raise ValueError(f"need levels, reps, m, in_channels >= 1, got {levels}, {reps}, {m}, {in_channels}")
        self.in_channels, self.m, self.levels, self.reps = in_channels, m, levels, reps
        self.stem = SubMConv3d(in_channels, m, 3)
        self.body = UNetLevel([m * (i + 1) for i in range(levels)], reps)
        self.out_bn = SparseBatchNorm(m, momentum=BN_MOMENTUM)
        self.out_relu = SparseReLU()

    @property
    def out_channels(self) -> int:
        return self.m

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.num_channels != self.in_channels:
            raise ValueError(f"model expects {self.in_channels} input channels, got {x.num_channels}")
        return self.out_relu(self.out_bn(self.body(self.stem(x))))
