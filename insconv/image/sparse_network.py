"""SCN's sparse form of the 2D network: class logits of a set of pixels computed from that set
alone, with the project's sparse engine.

The pixels of an image are the sites of a 2D grid embedded in the engine's 3D one at z = 0
(coordinates ``(batch, v, u, 0)``: sorted rows are the row-major order of the pixels), so a
3x3x3 submanifold conv acts as a 3x3 one (the off-plane taps never meet a site) and a stride-2
conv halves rows and columns. Nothing outside the set is read: on a frame's new pixels
it costs what those pixels cost, and its outputs differ from the dense network's (it was trained
on such sets, :class:`insconv.lit.image_module.ImageSegLitModule` with ``network: sparse``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from insconv.image.network import IMAGE_NET_KEYS, ImageSegNet
from insconv.models.unet import BN_MOMENTUM
from insconv.sparse import (
    KernelMapCache,
    SparseBatchNorm,
    SparseDownConv3d,
    SparseLinear,
    SparseReLU,
    SparseTensor,
    SparseUpConv3d,
    SubMConv3d,
    cat,
)


def pixel_set(images: Tensor, masks: Tensor) -> tuple[Tensor, Tensor]:
    """The pixels of ``masks`` (bool [B, H, W]) of ``images`` (float [B, C, H, W]): coords int32 [N, 4]
    ``(b, v, u, 0)`` in row-major order per image and their values float [N, C]."""
    if images.dim() != 4 or masks.shape != (images.shape[0], *images.shape[2:]):
        raise ValueError(f"pixel_set: images [B, C, H, W] and masks [B, H, W] expected, got "
                         f"{tuple(images.shape)}, {tuple(masks.shape)}")  # fmt: skip
    b, v, u = torch.nonzero(masks, as_tuple=True)
    coords = torch.stack([b, v, u, torch.zeros_like(b)], 1).to(torch.int32)
    return coords, images.permute(0, 2, 3, 1)[b, v, u]


class _Stage(nn.Module):
    """conv (``SubMConv3d`` 3x3 or a stride-2 ``SparseDownConv3d``), BatchNorm, ReLU."""

    def __init__(self, cin: int, cout: int, down: bool = False) -> None:
        super().__init__()
        self.conv = SparseDownConv3d(cin, cout) if down else SubMConv3d(cin, cout, 3)
        self.bn, self.relu = SparseBatchNorm(cout, momentum=BN_MOMENTUM), SparseReLU()

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.relu(self.bn(self.conv(x)))


class SparsePixelNet(nn.Module):
    """Per-pixel class logits of a pixel set, the sparse counterpart of
    :class:`~insconv.image.network.ImageSegNet`: levels ``0..depth-1`` at 1/2 ... 1/2^depth of the
    pixels (a stride-2 conv then a 3x3 submanifold conv, ``width * 2^l`` channels); the decoder
    restores each finer level's sites (transposed conv), concatenates its skip and applies a 3x3
    conv; a linear head gives level-0 logits and a transposed conv the pixels'.

    Args:
        in_channels: 3 (RGB in [0, 1]). num_classes: output classes. width, depth: as ImageSegNet.
    """

    def __init__(self, in_channels: int = 3, num_classes: int = 20, width: int = 16, depth: int = 4) -> None:
        super().__init__()
        if depth < 1 or width < 1:
            raise ValueError(f"SparsePixelNet: depth and width must be >= 1, got depth={depth} width={width}")
        self.in_channels, self.num_classes, self.width, self.depth = int(in_channels), int(num_classes), width, depth
        self.config = dict(zip(IMAGE_NET_KEYS, (self.in_channels, self.num_classes, width, depth),
                               strict=True))  # fmt: skip
        chans = [width * 2**i for i in range(depth)]
        self.down = nn.ModuleList()
        cin = self.in_channels
        for c in chans:
            self.down.append(nn.Sequential(_Stage(cin, c, down=True), _Stage(c, c)))
            cin = c
        self.up = nn.ModuleList(SparseUpConv3d(chans[i + 1], chans[i + 1]) for i in reversed(range(depth - 1)))
        self.merge = nn.ModuleList(_Stage(chans[i + 1] + chans[i], chans[i]) for i in reversed(range(depth - 1)))
        self.head = SparseLinear(chans[0], self.num_classes)
        self.to_pixels = SparseUpConv3d(self.num_classes, self.num_classes, bias=True)

    def forward(self, coords: Tensor, colors: Tensor, cache: KernelMapCache | None = None) -> Tensor:
        """coords int32 [N, 4] ``(b, v, u, 0)`` (unique), colors float [N, in_channels] in [0, 1] -> logits
        float [N, num_classes] in the order of ``coords``. ``cache``: kernel maps of these coords from
        an earlier call (reused; default: built here)."""
        pixels = SparseTensor(coords, colors - 0.5, cache=cache)
        x, skips = pixels, []
        for block in self.down:
            x = block(x)
            skips.append(x)
        x = skips.pop()
        for up, merge in zip(self.up, self.merge):
            fine = skips.pop()
            x = merge(cat([up(x, fine), fine]))
        logits = self.to_pixels(self.head(x), pixels).feats
        if pixels.input_order is None:
            return logits
        out = torch.empty_like(logits)
        out[pixels.input_order] = logits
        return out

    def image_logits(self, images: Tensor, masks: Tensor) -> Tensor:
        """Logits float [N, num_classes] of the pixels of ``masks`` (bool [B, H, W]) of ``images``
        (float [B, in_channels, H, W] in [0, 1]), row-major per image."""
        return self(*pixel_set(images, masks))


IMAGE_NETWORKS = {"dense": ImageSegNet, "sparse": SparsePixelNet}
"""The 2D networks by kind (the same constructor arguments and ``config`` keys)."""


def network_kind(net: nn.Module) -> str:
    """``dense`` or ``sparse``: the kind of a 2D network (ValueError for another module)."""
    for kind, cls in IMAGE_NETWORKS.items():
        if isinstance(net, cls):
            return kind
    raise ValueError(f"not a 2D network of insconv.image: {type(net).__name__}")
