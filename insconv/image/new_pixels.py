"""Exact 2D inference on part of a frame: :class:`~insconv.image.network.ImageSegNet`'s logits at
the pixels a frame brings something new, computed on their receptive field only.

Walking the network backwards from the wanted pixels gives, per layer, the positions the wanted
outputs depend on (a 3x3 conv reads one more row and column on each side, at twice the
coordinates when it strides 2; a x2 bilinear upsampling the nearest coarse rows and columns; a
skip concatenation both branches). Their count is the per-position floor of any exact form
(:attr:`SparseRun.needed_fraction`). Each layer then runs one dense conv over the bounding box of
its positions (zeros beyond the image border, as the dense run's padding), so the logits equal
the dense run's at the wanted pixels up to float rounding; where the boxes' work exceeds
``dense_above`` of the dense run's, the dense run itself is cheaper and computes them. The
network must be in eval mode (BatchNorm with running statistics).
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


def _bilinear_taps(dst: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
    """Source rows (or columns) i0, i1 and weight of i1 of a x2 bilinear upsampling (align_corners=False)."""
    s = ((dst.to(torch.float64) + 0.5) * 0.5 - 0.5).clamp(min=0)
    i0 = s.floor().long().clamp(max=n - 1)
    return i0, (i0 + 1).clamp(max=n - 1), (s - i0.to(torch.float64)).to(torch.float32)


def _taps_matrix(fine: int, coarse: int) -> Tensor:
    """float [coarse, fine]: 1 where a fine row (column) of a x2 bilinear upsampling reads a coarse one."""
    i0, i1, _ = _bilinear_taps(torch.arange(fine), coarse)
    m = torch.zeros(coarse, fine)
    m[i0, torch.arange(fine)] = 1.0
    m[i1, torch.arange(fine)] = 1.0
    return m


def _coarse(mask: Tensor, shape: tuple[int, int]) -> Tensor:
    """The coarse positions (grid ``shape``) a x2 bilinear upsampling reads for the fine ``mask``."""
    rows, cols = _taps_matrix(mask.shape[0], shape[0]), _taps_matrix(mask.shape[1], shape[1])
    return (rows @ mask.float() @ cols.T) > 0


def _dilate(mask: Tensor) -> Tensor:
    """The positions a 3x3 conv (stride 1, zero padding) reads for its outputs at ``mask``."""
    return F.max_pool2d(mask[None, None].float(), 3, 1, 1)[0, 0] > 0


def _strided_input(mask: Tensor) -> Tensor:
    """The positions of the twice as fine input a 3x3 stride-2 conv reads for its outputs at ``mask``."""
    fine = torch.zeros(2 * mask.shape[0], 2 * mask.shape[1], dtype=torch.bool)
    fine[::2, ::2] = mask
    return _dilate(fine)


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
    (float32 [P, num_classes]) and, per layer, the positions computed, those the wanted pixels
    need (the floor), the dense run's, and the multiply-adds per position; ``dense``: the dense
    run computed them (the boxes would have cost more)."""

    pixels: Tensor
    logits: Tensor
    positions: list[int]
    needed: list[int]
    dense_positions: list[int]
    layer_macs: tuple[int, ...]
    dense: bool = False

    @property
    def work_fraction(self) -> float:
        """The multiply-adds computed over the dense run's."""
        return self._work(self.positions) / max(1.0, self._work(self.dense_positions))

    @property
    def needed_fraction(self) -> float:
        """The multiply-adds of the needed positions only over the dense run's: no exact form does less."""
        return self._work(self.needed) / max(1.0, self._work(self.dense_positions))

    def _work(self, counts: list[int]) -> float:
        return float(sum(c * w for c, w in zip(counts, self.layer_macs)))


def _area(box: Box) -> int:
    return (box[1] - box[0] + 1) * (box[3] - box[2] + 1)


def _needed(net: ImageSegNet, want: Tensor, shapes: list[tuple[int, int]]) -> list[Tensor]:
    """Per layer (first encoder convs, second encoder convs, decoder convs finest first, head,
    output), the positions the outputs at ``want`` (bool, the padded input's size) depend on."""
    depth = net.depth
    dec: list[Tensor] = [_coarse(want, shapes[0])]  # decoder conv outputs per level (the head shares level 0's)
    skip = [torch.zeros(sh, dtype=torch.bool) for sh in shapes]  # second encoder conv outputs per level
    for lvl in range(depth - 1):
        read = _dilate(dec[lvl])
        skip[lvl] |= read
        coarse = _coarse(read, shapes[lvl + 1])
        if lvl + 1 < depth - 1:
            dec.append(coarse)
        else:
            skip[lvl + 1] |= coarse  # the deepest encoder output feeds the decoder
    if depth == 1:
        skip[0] = dec[0]
    mid: list[Tensor] = [None] * depth  # first encoder conv outputs per level
    for lvl in reversed(range(depth)):  # each level's second conv reads its first one, which strides over the finer
        mid[lvl] = _dilate(skip[lvl])
        if lvl > 0:
            skip[lvl - 1] |= _strided_input(mid[lvl])
    return [*mid, *skip, *dec[: depth - 1], dec[0], want]


@torch.no_grad()
def logits_at(net: ImageSegNet, image: Tensor, mask: Tensor, dense_above: float = 0.4) -> SparseRun:
    """``net``'s logits at the pixels of ``mask`` (bool [H, W]) of ``image`` (float [3, H, W] in [0, 1]),
    from their receptive field only; equal to ``net(image[None])[0, :, mask]`` up to rounding.

    dense_above: run the dense network instead when the boxes' multiply-adds exceed this fraction of
    its own (the box path's bookkeeping makes it slower than the dense run there; 1: never).
    """
    if net.training:
        raise ValueError("logits_at: the network must be in eval mode (BatchNorm running statistics)")
    if image.dim() != 3 or mask.shape != image.shape[1:]:
        raise ValueError(f"logits_at: image [3, H, W] and mask [H, W] expected, got {tuple(image.shape)}, "
                         f"{tuple(mask.shape)}")  # fmt: skip
    h, w = mask.shape
    py, px = torch.nonzero(mask, as_tuple=True)
    macs = _layer_macs(net)
    s = net.stride
    hp, wp = h + (-h) % s, w + (-w) % s
    shapes = [(hp >> (lvl + 1), wp >> (lvl + 1)) for lvl in range(net.depth)]
    dense = [sh[0] * sh[1] for sh in (*shapes, *shapes, *shapes[: net.depth - 1], shapes[0])] + [hp * wp]
    if not bool(mask.any()):
        return SparseRun(py * w, image.new_zeros(0, net.num_classes), [0] * len(macs), [0] * len(macs), dense, macs)
    want = F.pad(mask.cpu(), (0, wp - w, 0, hp - h))
    needed = _needed(net, want, shapes)
    boxes = [mask_box(m) for m in needed]
    run = SparseRun(py * w + px, image.new_zeros(0, net.num_classes), [_area(b) for b in boxes],
                    [int(m.sum()) for m in needed], dense, macs)  # fmt: skip
    if run.work_fraction > dense_above:
        run.logits = net(image[None])[0][:, py, px].T.contiguous()
        run.positions, run.dense = list(dense), True
        return run
    d = net.depth
    mid, skip, dec, head_box = boxes[:d], boxes[d: 2 * d], boxes[2 * d: 3 * d - 1], boxes[3 * d - 1]
    x = F.pad(image - 0.5, (0, wp - w, 0, hp - h))
    skips = []
    for lvl, block in enumerate(net.down):
        x = _conv_bn_relu_at(block[0], x, mid[lvl], shapes[lvl])
        x = _conv_bn_relu_at(block[1], x, skip[lvl], shapes[lvl])
        skips.append(x)
    x = skips.pop()
    for j, conv in enumerate(net.up):
        lvl = d - 2 - j
        b = dec[lvl]
        read = _clip(b[0] - 1, b[1] + 1, b[2] - 1, b[3] + 1, shapes[lvl])
        x = _conv_bn_relu_at(conv, torch.cat([_up_at(x, read, shapes[lvl]), skips.pop()]), b, shapes[lvl])
    r0, r1, c0, c1 = head_box
    head = x.new_zeros(net.num_classes, *shapes[0])
    head[:, r0: r1 + 1, c0: c1 + 1] = net.head(x[None, :, r0: r1 + 1, c0: c1 + 1])[0]
    run.logits = _up_at(head, boxes[3 * d], (hp, wp))[:, py, px].T.contiguous()
    return run


def _layer_macs(net: ImageSegNet) -> tuple[int, ...]:
    """Multiply-adds per output position of each layer, in :class:`SparseRun`'s order."""
    first = [b[0][0].weight[0].numel() * b[0][0].out_channels for b in net.down]
    second = [b[1][0].weight[0].numel() * b[1][0].out_channels for b in net.down]
    dec = [c[0].weight[0].numel() * c[0].out_channels for c in reversed(list(net.up))]
    return (*first, *second, *dec, net.head.weight.numel(), 4 * net.num_classes)
