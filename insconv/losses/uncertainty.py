"""Uncertainty term (INS-Conv Sec. 3.3): label generation from complete vs partial predictions + BCE.

A voxel of a partial scene is *uncertain* (positive) when its semantic argmax differs from
the complete scene's argmax at the same coordinate, or its embedding is farther than
``embedding_threshold`` (0.8 in the paper) from the complete scene's embedding there.
Labels are computed without gradient (complete and partial predictions detached); the BCE
trains only the uncertainty logit. Partial voxels without a complete counterpart
(``corr == -1``) are excluded.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from insconv.losses._common import check_int, check_rows, zero_like_graph


class UncertaintyTargets(NamedTuple):
    """target float [Np] in {0, 1}; valid bool [Np] (has a complete counterpart)."""

    target: Tensor
    valid: Tensor


@torch.no_grad()
def uncertainty_targets(
    partial_logits: Tensor,
    partial_embedding: Tensor,
    complete_logits: Tensor,
    complete_embedding: Tensor,
    corr: Tensor,
    embedding_threshold: float = 0.8,
) -> UncertaintyTargets:
    """Uncertainty labels of partial voxels.

    Args:
        partial_logits: [Np, C]; partial_embedding: [Np, D] (at the partial voxels).
        complete_logits: [Nc, C]; complete_embedding: [Nc, D].
        corr: int64 [Np], row in the complete tensors of the voxel at the same coordinate,
            -1 = no match (excluded: target 0, valid False).
    """
    if partial_logits.dim() != 2 or complete_logits.dim() != 2:
        raise ValueError("partial_logits / complete_logits: expected shape [N, C]")
    n_p = partial_logits.shape[0]
    n_c = complete_logits.shape[0]
    check_rows("partial_embedding", partial_embedding, n_p, 2)
    check_rows("complete_embedding", complete_embedding, n_c, 2)
    check_rows("corr", corr, n_p, 1)
    check_int("corr", corr)
    if partial_logits.shape[1] != complete_logits.shape[1]:
        raise ValueError("partial_logits / complete_logits: different number of classes")
    if partial_embedding.shape[1] != complete_embedding.shape[1]:
        raise ValueError("partial_embedding / complete_embedding: different dimension")
    if bool(((corr < -1) | (corr >= n_c)).any()):
        raise ValueError(f"corr: rows must be in -1..{n_c - 1}")

    valid = corr >= 0
    rows = corr.clamp_min(0)
    sem_changed = partial_logits.argmax(1) != complete_logits[rows].argmax(1)
    dist = torch.linalg.vector_norm(partial_embedding - complete_embedding[rows], dim=1)
    positive = (sem_changed | (dist > embedding_threshold)) & valid
    return UncertaintyTargets(positive.to(partial_logits.dtype), valid)


def uncertainty_loss(
    uncertainty: Tensor,
    partial_logits: Tensor,
    partial_embedding: Tensor,
    complete_logits: Tensor,
    complete_embedding: Tensor,
    corr: Tensor,
    embedding_threshold: float = 0.8,
    pos_weight: float | None = None,
) -> tuple[Tensor, UncertaintyTargets]:
    """BCE-with-logits of the uncertainty head against :func:`uncertainty_targets`.

    Args:
        uncertainty: float [Np] uncertainty logits at the partial voxels.
        pos_weight: optional weight of positives (``F.binary_cross_entropy_with_logits``).
        (others as in :func:`uncertainty_targets`)
    Returns: (mean BCE over valid voxels -- 0 with zero gradient when there is none,
        the targets).
    """
    check_rows("uncertainty", uncertainty, partial_logits.shape[0], 1)
    targets = uncertainty_targets(
        partial_logits, partial_embedding, complete_logits, complete_embedding, corr,
        embedding_threshold,
    )
    if not bool(targets.valid.any()):
        return zero_like_graph(uncertainty), targets
    pw = None
    if pos_weight is not None:
        pw = torch.as_tensor(pos_weight, dtype=uncertainty.dtype, device=uncertainty.device)
    loss = F.binary_cross_entropy_with_logits(
        uncertainty[targets.valid], targets.target[targets.valid], pos_weight=pw
    )
    return loss, targets


class UncertaintyLoss(nn.Module):
    """Module form of :func:`uncertainty_loss`."""

    def __init__(self, embedding_threshold: float = 0.8, pos_weight: float | None = None) -> None:
        super().__init__()
        self.embedding_threshold = float(embedding_threshold)
        self.pos_weight = None if pos_weight is None else float(pos_weight)

    def forward(
        self,
        uncertainty: Tensor,
        partial_logits: Tensor,
        partial_embedding: Tensor,
        complete_logits: Tensor,
        complete_embedding: Tensor,
        corr: Tensor,
    ) -> tuple[Tensor, UncertaintyTargets]:
        return uncertainty_loss(
            uncertainty, partial_logits, partial_embedding, complete_logits,
            complete_embedding, corr, self.embedding_threshold, self.pos_weight,
        )
