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
