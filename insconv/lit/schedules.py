"""Learning-rate schedules built per optimizer step (``total_steps`` is injected at fit time).

Both are plain-number callables / torch schedulers, so their state dicts hold only numbers
and load with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import math

from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR, LRScheduler, OneCycleLR


class WarmupCosine:
    """LR factor at step s: linear warm-up over ``warmup`` steps, then cosine from 1 down to
    ``min_ratio`` at ``total`` steps (held there afterwards)."""

    def __init__(self, total: int, warmup: int, min_ratio: float) -> None:
        self.total, self.warmup, self.min_ratio = int(total), int(warmup), float(min_ratio)

    def __call__(self, step: int) -> float:
        if step < self.warmup:
            return (step + 1) / self.warmup
        span = max(1, self.total - self.warmup)
        t = min(1.0, (step - self.warmup) / span)
        return self.min_ratio + (1.0 - self.min_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


def cosine_with_warmup(
    optimizer: Optimizer, total_steps: int, warmup_fraction: float = 0.05, min_lr_ratio: float = 0.01
) -> LRScheduler:
    """Warm-up + cosine decay of every parameter group's lr (see :class:`WarmupCosine`)."""
    if total_steps < 1:
        raise ValueError(f"total_steps: must be >= 1, got {total_steps}")
    if not 0 <= warmup_fraction < 1:
        raise ValueError(f"warmup_fraction: must lie in [0, 1), got {warmup_fraction}")
    warmup = int(round(warmup_fraction * total_steps))
    return LambdaLR(optimizer, WarmupCosine(total_steps, warmup, min_lr_ratio))


def one_cycle(
    optimizer: Optimizer,
    total_steps: int,
    pct_start: float = 0.3,
    div_factor: float = 25.0,
    final_div_factor: float = 1e4,
) -> LRScheduler:
    """torch's one-cycle policy peaking at each group's configured lr."""
    if total_steps < 1:
        raise ValueError(f"total_steps: must be >= 1, got {total_steps}")
    max_lr = [g["lr"] for g in optimizer.param_groups]
    return OneCycleLR(optimizer, max_lr=max_lr, total_steps=total_steps, pct_start=pct_start,
                      div_factor=div_factor, final_div_factor=final_div_factor)  # fmt: skip
