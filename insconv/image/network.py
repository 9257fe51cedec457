"""A small image segmentation network in plain torch (an encoder-decoder with skips).

Every layer is a 3x3 / 1x1 convolution, BatchNorm, ReLU or a fixed x2 bilinear upsampling, with
zero padding and no global pooling, so an output pixel depends on a bounded window of the input
(:attr:`ImageSegNet.receptive_radius`): what makes inference on a part of an image exact.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

IMAGE_NET_KEYS = ("in_channels", "num_classes", "width", "depth")
"""The constructor arguments of :class:`ImageSegNet` (its ``config``)."""


def _conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _up(x: Tensor) -> Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)


class ImageSegNet(nn.Module):
    """Per-pixel class logits of an RGB image.

    Levels ``0..depth-1`` run at 1/2, 1/4, ... 1/2^depth of the input; level l has
    ``width * 2^l`` channels (two 3x3 convs; the first one strides 2). The decoder upsamples by 2,
    concatenates the skip of that level and applies one 3x3 conv; a 1x1 conv gives the logits at
    1/2, upsampled to the input size. Input sizes that are not multiples of ``2^depth`` are
    zero-padded on the bottom / right and the output cropped back.

    Args:
        in_channels: input channels (3: RGB in [0, 1]). num_classes: output classes.
        width: channels of level 0. depth: number of levels (the total stride is 2^depth).
    """

    def __init__(self, in_channels: int = 3, num_classes: int = 20, width: int = 16, depth: int = 4) -> None:
        super().__init__()
        if depth < 1 or width < 1:
            raise ValueError(f"ImageSegNet: depth and width must be >= 1, got depth={depth} width={width}")
        self.in_channels, self.num_classes, self.width, self.depth = int(in_channels), int(num_classes), width, depth
        self.config = dict(zip(IMAGE_NET_KEYS, (self.in_channels, self.num_classes, width, depth), strict=True))
        chans = [width * 2**i for i in range(depth)]
        self.down = nn.ModuleList()
        cin = in_channels
        for c in chans:
            self.down.append(nn.Sequential(_conv_bn_relu(cin, c, stride=2), _conv_bn_relu(c, c)))
            cin = c
        self.up = nn.ModuleList(_conv_bn_relu(chans[i + 1] + chans[i], chans[i]) for i in reversed(range(depth - 1)))
        self.head = nn.Conv2d(chans[0], num_classes, 1)

    @property
    def stride(self) -> int:
        """Total downsampling factor: input sizes are padded to a multiple of it."""
        return 2**self.depth

    @property
    def receptive_radius(self) -> int:
        """Input pixels on each side of an output pixel that can change it (an upper bound)."""
        r, step = 0, 1
        for _ in range(self.depth):  # two 3x3 convs per level: the first at the finer step
            step *= 2
            r += step // 2 + step
        for lvl in reversed(range(self.depth - 1)):  # bilinear taps of the coarser level, then the 3x3 conv
            step = 2 ** (lvl + 1)
            r += 2 * step + step
        return r + 2  # the final bilinear upsampling

    def forward(self, image: Tensor) -> Tensor:
        """image float [B, in_channels, H, W] (RGB in [0, 1]) -> logits float [B, num_classes, H, W]."""
        if image.dim() != 4 or image.shape[1] != self.in_channels:
            raise ValueError(f"ImageSegNet: expected images [B, {self.in_channels}, H, W], got {tuple(image.shape)}")
        h, w = image.shape[-2:]
        s = self.stride
        ph, pw = (-h) % s, (-w) % s
        x = F.pad(image - 0.5, (0, pw, 0, ph)) if ph or pw else image - 0.5
        skips = []
        for block in self.down:
            x = block(x)
            skips.append(x)
        x = skips.pop()
        for conv in self.up:
            x = conv(torch.cat([_up(x), skips.pop()], 1))
        logits = _up(self.head(x))
        return logits[..., :h, :w]
