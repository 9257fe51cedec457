"""Semantic cross-entropy with ignore index and optional class weights."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from insconv.losses._common import IGNORE_INDEX, check_int, check_rows, zero_like_graph


def semantic_loss(
    logits: Tensor,
    target: Tensor,
    weight: Tensor | None = None,
    ignore_index: int = IGNORE_INDEX,
) -> Tensor:
    """Cross-entropy over voxels.

    Args:
        logits: float [N, C].
        target: int64 [N], values in 0..C-1 or ``ignore_index``.
        weight: optional float [C] class weights (mean is weighted like ``F.cross_entropy``:
            sum_i w_{y_i} nll_i / sum_i w_{y_i}).
    Returns: scalar. 0 (with zero gradient) when no voxel has a valid label.
    """
    if logits.dim() != 2:
        raise ValueError(f"logits: expected shape [N, C], got {tuple(logits.shape)}")
    n, c = logits.shape
    check_rows("target", target, n, 1)
    check_int("target", target)
    valid = target != ignore_index
    if bool(((target[valid] < 0) | (target[valid] >= c)).any()):
        raise ValueError(f"target: labels must be in 0..{c - 1} or {ignore_index}")
    if weight is not None:
        if weight.shape != (c,):
            raise ValueError(f"weight: expected shape [{c}], got {tuple(weight.shape)}")
        weight = weight.to(device=logits.device, dtype=logits.dtype)
    if not bool(valid.any()):
        return zero_like_graph(logits)
    nll = F.cross_entropy(logits, target, weight=weight, ignore_index=ignore_index, reduction="sum")
    if weight is None:
        denom = valid.sum().to(logits.dtype)
    else:
        denom = weight[target[valid]].sum()
    if float(denom) == 0.0:  # every labelled voxel has weight 0
        return zero_like_graph(logits)
    return nll / denom


def balanced_class_weights(counts: Sequence[int], power: float) -> list[float]:
    """Class weights ``w_c = (median_f / f_c) ** power`` from voxel counts ``[C]``.

    ``f_c`` is the class's share of the labelled voxels and ``median_f`` the median share
    over the classes present; ``power`` 0 gives 1 everywhere, 1 full inverse-frequency
    balance, 0.5 its square root. Classes without a voxel get 1 (they never enter the loss).
    """
    if power < 0:
        raise ValueError(f"class_balance: must be >= 0, got {power}")
    c = torch.as_tensor(list(counts), dtype=torch.float64)
    if c.dim() != 1 or bool((c < 0).any()):
        raise ValueError("counts: expected non-negative voxel counts [C]")
    present = c > 0
    if not bool(present.any()):
        return [1.0] * c.numel()
    f = c / c.sum()
    w = torch.ones_like(f)
    w[present] = (f[present].median() / f[present]) ** float(power)
    return [float(v) for v in w]


class SemanticLoss(nn.Module):
    """Module form of :func:`semantic_loss`; class weights (a plain sequence) as a buffer."""

    def __init__(
        self, class_weights: Sequence[float] | None = None, ignore_index: int = IGNORE_INDEX
    ) -> None:
        super().__init__()
        self.ignore_index = int(ignore_index)
        w = None if class_weights is None else torch.as_tensor(list(class_weights), dtype=torch.float32)
        self.register_buffer("weight", w, persistent=False)

    def forward(self, logits: Tensor, target: Tensor) -> Tensor:
        return semantic_loss(logits, target, self.weight, self.ignore_index)
