"""Helpers for the incremental tests: tiny models, growth sequences, a small INS-graph runner."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from insconv.incremental.geometry import Pyramid
from insconv.incremental.layers import IncInput, IncOp, Msg, StepContext, StoredOp
from insconv.incremental.sequences import Sequence, growth_sequence, random_scene
from insconv.models import InsConvNet
from insconv.sparse import CoordIndex


def randomise_bn(model: nn.Module, seed: int = 0) -> nn.Module:
    """Non-trivial running statistics and affine parameters in every BatchNorm."""
    g = torch.Generator().manual_seed(seed)
    for mod in model.modules():
        if isinstance(mod, nn.BatchNorm1d):
            n = mod.num_features
            mod.running_mean.copy_(0.3 * torch.randn(n, generator=g))
            mod.running_var.copy_(0.5 + torch.rand(n, generator=g))
            mod.weight.data.copy_(0.7 + 0.6 * torch.rand(n, generator=g))
            mod.bias.data.copy_(0.2 * torch.randn(n, generator=g))
    return model


def tiny_model(dtype=torch.float64, m: int = 4, levels: int = 3, reps: int = 1, seed: int = 0,
               in_channels: int = 3) -> InsConvNet:
    torch.manual_seed(seed)
    model = InsConvNet(in_channels=in_channels, m=m, levels=levels, reps=reps, num_classes=5, embed_dim=3)
    return randomise_bn(model, seed).to(dtype).eval()


def scene_sequence(frames: int = 8, size: int = 10, seed: int = 0, dtype=torch.float64, channels: int = 3,
                   change_frac: float = 0.1) -> Sequence:
    """Growing subsets of a small random surface scene with feature changes of old voxels."""
    coords, feats = random_scene(size, num_rects=5, seed=seed, channels=channels)
    return growth_sequence(coords, feats.to(dtype), frames, seed=seed, initial=0.3, change_frac=change_frac)


def align(ref_coords: Tensor, ref_values: Tensor, coords: Tensor) -> Tensor:
    """Rows of ``ref_values`` (at ``ref_coords``) matching ``coords`` (all must exist)."""
    idx = CoordIndex(ref_coords).lookup(coords)
    assert bool((idx >= 0).all()), "site missing from the reference"
    return ref_values[idx]


class GraphRunner:
    """Steps a small INS graph built on an input op.

    build(input_op) -> (out_op, forward(ctx, msg0) -> Msg, ops). ``value()`` is the output
    op's current estimate at every site of its level (row order of the pyramid).
    """

    def __init__(self, levels: int, in_channels: int, build, dtype=torch.float64, mode: str = "exact",
                 up_rule: str = "restrict") -> None:
        self.pyr = Pyramid(levels)
        self.inp = IncInput(in_channels)
        self.out, self.forward, ops = build(self.inp)
        self.out.require_prev()
        self.ops: list[IncOp] = [self.inp, *ops]
        for op in self.ops:
            if isinstance(op, StoredOp):
                op.allocate(dtype, torch.device("cpu"))
        self.mode, self.up_rule, self.dtype = mode, up_rule, dtype
        self.last: Msg | None = None

    @torch.no_grad()
    def step(self, coords: Tensor, feats: Tensor, mode: str | None = None) -> Msg:
        from_empty = self.pyr.levels[0].n == 0
        self.pyr.begin_step()
        rows = self.pyr.add_sites(coords)
        order = torch.argsort(rows)
        rows, feats = rows[order], feats[order].to(self.dtype)
        for op in self.ops:
            if isinstance(op, StoredOp) and op.stored:
                op.cache.resize(self.pyr.levels[op.level].n)
        ctx = StepContext(self.pyr, mode or self.mode, self.up_rule, from_empty)
        ctx.input_rows = rows
        delta = feats if from_empty else feats - self.inp.cache.data[rows]
        self.last = self.forward(ctx, self.inp(ctx, Msg(0, rows, delta)))
        ctx.finish()
        self.pyr.end_step()
        return self.last

    def scene(self) -> tuple[Tensor, Tensor]:
        return self.pyr.levels[0].coords, self.inp.cache.data

    def coords(self, level: int) -> Tensor:
        return self.pyr.levels[level].coords

    @torch.no_grad()
    def value(self) -> Tensor:
        ctx = StepContext(self.pyr)
        n = self.pyr.levels[self.out.level].n
        return self.out.value_prev(ctx, torch.arange(n))
