"""Exact 2D inference on part of a frame: :class:`~insconv.image.network.ImageSegNet`'s logits at
the pixels a frame brings something new, computed on their receptive field only.

Walking the network backwards from the wanted pixels' bounding box gives, per layer, the box
of positions the wanted outputs depend on (a 3x3 conv reads one more row and column on each
side, at twice the coordinates when it strides 2; a x2 bilinear upsampling the nearest coarse
rows and columns; a skip concatenation both branches). Each layer then runs one dense conv over
its box's input window (zeros beyond the image border, as the dense run's padding), so the
logits equal the dense run's at the wanted pixels up to float rounding and the work shrinks
with the boxes' areas. The network must be in eval mode (BatchNorm with running statistics).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from insconv.image.network import ImageSegNet

Box = tuple[int, int, int, int]
"""(row0, row1, col0, col1), inclusive."""


def mask_box(mask: Tensor) -> Box | None:
    """The bounding box of a bool [H, W] mask (None: empty)."""
    rows, cols = torch.nonzero(mask.any(1)).squeeze(1), torch.nonzero(mask.any(0)).squeeze(1)
    if rows.numel() == 0:
        return None
    return int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])


def _clip(r0: int, r1: int, c0: int, c1: int, shape: tuple[int, int]) -> Box:
    return max(r0, 0), min(r1, shape[0] - 1), max(c0, 0), min(c1, shape[1] - 1)


def _union(a: Box | None, b: Box) -> Box:
    return b if a is None else (min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3]))


def _bilinear_taps(dst: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
    """Source rows (or columns) i0, i1 and weight of i1 of a x2 bilinear upsampling (align_corners=False)."""
    s = ((dst.to(torch.float64) + 0.5) * 0.5 - 0.5).clamp(min=0)
    i0 = s.floor().long().clamp(max=n - 1)
    return i0, (i0 + 1).clamp(max=n - 1), (s - i0.to(torch.float64)).to(torch.float32)


def _coarse(box: Box, shape: tuple[int, int]) -> Box:
    """The box of coarse positions (grid ``shape``) a x2 bilinear upsampling reads for ``box``."""
    rows = _bilinear_taps(torch.tensor([box[0], box[1]]), shape[0])
    cols = _bilinear_taps(torch.tensor([box[2], box[3]]), shape[1])
    return int(rows[0][0]), int(rows[1][1]), int(cols[0][0]), int(cols[1][1])


def _up_at(x: Tensor, box: Box, shape: tuple[int, int]) -> Tensor:
    """x2 bilinear upsampling of ``x`` [C, h, w] on ``box`` of the fine grid ``shape``; zeros elsewhere."""
    c, h, w = x.shape
    out = x.new_zeros(c, *shape)
    r0, r1, c0, c1 = box
    y0, y1, ly = _bilinear_taps(torch.arange(r0, r1 + 1, device=x.device), h)
    x0, x1, lx = _bilinear_taps(torch.arange(c0, c1 + 1, device=x.device), w)
    lo, hi = int(x0[0]), int(x1[-1])  # the coarse columns the box reads
    part = x[:, :, lo: hi + 1]
    rows = part[:, y0] * (1 - ly)[None, :, None] + part[:, y1] * ly[None, :, None]  # [C, box rows, columns]
    out[:, r0: r1 + 1, c0: c1 + 1] = rows[:, :, x0 - lo] * (1 - lx) + rows[:, :, x1 - lo] * lx
    return out


def _conv_bn_relu_at(block: nn.Sequential, x: Tensor, box: Box, shape: tuple[int, int]) -> Tensor:
    """``block`` (3x3 conv without bias, BatchNorm, ReLU) of ``x`` [C, H, W] on ``box`` of its output
    grid ``shape``: one dense conv over the box's input window; zeros elsewhere."""
    conv, bn = block[0], block[1]
    out = x.new_zeros(conv.out_channels, *shape)
    r0, r1, c0, c1 = box
    s = conv.stride[0]
    h, w = x.shape[1:]
    top, bottom, left, right = s * r0 - 1, s * r1 + 1, s * c0 - 1, s * c1 + 1  # the input window
    window = x[None, :, max(top, 0): min(bottom, h - 1) + 1, max(left, 0): min(right, w - 1) + 1]
    window = F.pad(window, (max(-left, 0), max(right - w + 1, 0), max(-top, 0), max(bottom - h + 1, 0)))
    out[:, r0: r1 + 1, c0: c1 + 1] = bn(F.conv2d(window, conv.weight, stride=s))[0].relu_()
    return out


@dataclass
class SparseRun:
    """What :func:`logits_at` computed: the pixels (flat ``v * W + u``, int64 [P]), their logits
    (float32 [P, num_classes]) and, per layer, the positions computed (its box's area), the dense
    run's and the multiply-adds per position."""

    pixels: Tensor
    logits: Tensor
    positions: list[int]
    dense_positions: list[int]
    layer_macs: tuple[int, ...]

    @property
    def work_fraction(self) -> float:
        """The multiply-adds computed over the dense run's."""
        return self._work(self.positions) / max(1.0, self._work(self.dense_positions))

    def _work(self, counts: list[int]) -> float:
        return float(sum(c * w for c, w in zip(counts, self.layer_macs)))


def _area(box: Box) -> int:
    return (box[1] - box[0] + 1) * (box[3] - box[2] + 1)


@torch.no_grad()
def logits_at(net: ImageSegNet, image: Tensor, mask: Tensor) -> SparseRun:
    """``net``'s logits at the pixels of ``mask`` (bool [H, W]) of ``image`` (float [3, H, W] in [0, 1]),
    from their receptive field only; equal to ``net(image[None])[0, :, mask]`` up to rounding."""
    if net.training:
        raise ValueError("logits_at: the network must be in eval mode (BatchNorm running statistics)")
    if image.dim() != 3 or mask.shape != image.shape[1:]:
        raise ValueError(f"logits_at: image [3, H, W] and mask [H, W] expected, got {tuple(image.shape)}, "
                         f"{tuple(mask.shape)}")  # fmt: skip
    h, w = mask.shape
    py, px = torch.nonzero(mask, as_tuple=True)
    macs = _layer_macs(net)
    want = mask_box(mask)
    if want is None:
        return SparseRun(py * w, image.new_zeros(0, net.num_classes), [0] * len(macs), [0] * len(macs), macs)
    s = net.stride
    hp, wp = h + (-h) % s, w + (-w) % s
    x = F.pad(image - 0.5, (0, wp - w, 0, hp - h))
    shapes = [(hp >> (lvl + 1), wp >> (lvl + 1)) for lvl in range(net.depth)]
    # backwards: the decoder, finest first (the head and the level-0 decoder conv share a box)
    dec = [_coarse(want, shapes[0])] + [None] * (net.depth - 1)  # decoder conv outputs per level
    skip: list[Box | None] = [None] * net.depth  # second encoder conv outputs per level
    for lvl in range(net.depth - 1):
        read = _clip(dec[lvl][0] - 1, dec[lvl][1] + 1, dec[lvl][2] - 1, dec[lvl][3] + 1, shapes[lvl])
        skip[lvl] = _union(skip[lvl], read)
        coarse = _coarse(read, shapes[lvl + 1])
        if lvl + 1 < net.depth - 1:
            dec[lvl + 1] = coarse
        else:
            skip[lvl + 1] = _union(skip[lvl + 1], coarse)  # the deepest encoder output feeds the decoder
    if net.depth == 1:
        skip[0] = dec[0]
    # the encoder, coarsest first: each level's second conv reads a grown box of its first one,
    # which strides 2 over the finer level's output
    mid: list[Box | None] = [None] * net.depth
    for lvl in reversed(range(net.depth)):
        b = skip[lvl]
        mid[lvl] = _clip(b[0] - 1, b[1] + 1, b[2] - 1, b[3] + 1, shapes[lvl])
        if lvl > 0:
            m = mid[lvl]
            skip[lvl - 1] = _union(skip[lvl - 1], _clip(2 * m[0] - 1, 2 * m[1] + 1, 2 * m[2] - 1, 2 * m[3] + 1,
                                                         shapes[lvl - 1]))  # fmt: skip
    # forward on the boxes only
    skips = []
    for lvl, block in enumerate(net.down):
        x = _conv_bn_relu_at(block[0], x, mid[lvl], shapes[lvl])
        x = _conv_bn_relu_at(block[1], x, skip[lvl], shapes[lvl])
        skips.append(x)
    x = skips.pop()
    for j, conv in enumerate(net.up):
        lvl = net.depth - 2 - j
        b = dec[lvl]
        read = _clip(b[0] - 1, b[1] + 1, b[2] - 1, b[3] + 1, shapes[lvl])
        x = _conv_bn_relu_at(conv, torch.cat([_up_at(x, read, shapes[lvl]), skips.pop()]), b, shapes[lvl])
    r0, r1, c0, c1 = dec[0]
    head = x.new_zeros(net.num_classes, *shapes[0])
    head[:, r0: r1 + 1, c0: c1 + 1] = net.head(x[None, :, r0: r1 + 1, c0: c1 + 1])[0]
    logits = _up_at(head, want, (hp, wp))
    boxes = [*mid, *skip, *dec[: net.depth - 1], dec[0], want]
    dense = [sh[0] * sh[1] for sh in (*shapes, *shapes, *shapes[: net.depth - 1], shapes[0])] + [hp * wp]
    return SparseRun(py * w + px, logits[:, py, px].T.contiguous(), [_area(b) for b in boxes], dense, macs)


def _layer_macs(net: ImageSegNet) -> tuple[int, ...]:
    """Multiply-adds per output position of each layer, in :class:`SparseRun`'s order."""
    first = [b[0][0].weight[0].numel() * b[0][0].out_channels for b in net.down]
    second = [b[1][0].weight[0].numel() * b[1][0].out_channels for b in net.down]
    dec = [c[0].weight[0].numel() * c[0].out_channels for c in reversed(list(net.up))]
    return (*first, *second, *dec, net.head.weight.numel(), 4 * net.num_classes)
