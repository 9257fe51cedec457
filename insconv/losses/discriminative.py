"""Discriminative instance-embedding loss (De Brabandere et al. 2017, as used by OccuSeg / INS-Conv).

Per scene s with instances c = 1..C_s (mean embedding mu_c over its N_c voxels):

    pull_s = 1/C_s sum_c 1/N_c sum_{i in c} [||mu_c - e_i|| - delta_v]_+^2
    push_s = 1/(C_s (C_s - 1)) sum_{c != c'} [2 delta_d - ||mu_c - mu_c'||]_+^2
    reg_s  = 1/C_s sum_c ||mu_c||

Only thing-instance voxels take part (instance id > 0, label not stuff / ignored).
``pull`` and ``reg`` are averaged over the scenes with >= 1 instance, ``push`` over the
scenes with >= 2 instances (where each is defined); a batch without instances gives 0
with zero gradient. Everything is vectorised with segment ops (no loop over instances).
Defaults: delta_v = 0.1 (the margin of Eq. 9), delta_d = 1.5 and reg weight 0.001 (De
Brabandere et al.).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from insconv.losses._common import (
    IGNORE_INDEX,
    STUFF_CLASSES,
    check_voxel_inputs,
    instance_voxel_mask,
    segment_ids,
    segment_mean,
    zero_like_graph,
)


class DiscriminativeTerms(NamedTuple):
    """Weighted total and the three unweighted terms (scalars)."""

    total: Tensor
    pull: Tensor
    push: Tensor
    reg: Tensor


def _masked_mean(values: Tensor, mask: Tensor, like: Tensor) -> Tensor:
    """Mean of ``values[mask]``; 0 connected to ``like`` when ``mask`` is empty."""
    if not bool(mask.any()):
        return zero_like_graph(like)
    return values[mask].mean()


def _same_scene_pairs(seg_scene: Tensor, inst_per_scene: Tensor) -> tuple[Tensor, Tensor]:
    """Index pairs (i < j) of segments of the same scene; ``seg_scene`` [M] sorted."""
    idx = torch.arange(seg_scene.numel(), device=seg_scene.device)
    ends = torch.cumsum(inst_per_scene, 0)
    partners = ends[seg_scene] - idx - 1
    iu = torch.repeat_interleave(idx, partners)
    first = torch.cumsum(partners, 0) - partners
    ju = iu + 1 + (torch.arange(iu.numel(), device=idx.device) - first[iu])
    return iu, ju


def discriminative_loss(
    embedding: Tensor,
    instance: Tensor,
    batch: Tensor,
    semantic: Tensor | None = None,
    delta_v: float = 0.1,
    delta_d: float = 1.5,
    pull_weight: float = 1.0,
    push_weight: float = 1.0,
    reg_weight: float = 0.001,
    stuff_classes: Sequence[int] = STUFF_CLASSES,
    ignore_index: int = IGNORE_INDEX,
) -> DiscriminativeTerms:
    """Discriminative loss of a batch of scenes.

    Args:
        embedding: float [N, D] instance embeddings.
        instance: int64 [N] instance id (0 = none; ids are per scene).
        batch: int64 [N] scene index.
        semantic: optional int64 [N] labels; voxels with a stuff or ignored label are excluded.
        delta_v: pull margin; delta_d: push margin (means are pushed >= 2 delta_d apart).
    Returns: :class:`DiscriminativeTerms` (total = pull_weight*pull + push_weight*push +
        reg_weight*reg).
    """
    check_voxel_inputs(embedding, instance, batch, semantic)

    keep = instance_voxel_mask(instance, semantic, stuff_classes, ignore_index)
    emb = embedding[keep]
    seg, seg_scene = segment_ids(batch[keep], instance[keep])
    num_seg = int(seg_scene.numel())
    if num_seg == 0:
        z = zero_like_graph(embedding)
        return DiscriminativeTerms(z, z, z, z)

    # scenes re-indexed densely among those with instances
    scenes, seg_scene = torch.unique(seg_scene, return_inverse=True)
    num_scenes = int(scenes.numel())
    mean, count = segment_mean(emb, seg, num_seg)  # [M, D], [M]
    inst_per_scene = torch.bincount(seg_scene, minlength=num_scenes).to(emb.dtype)  # [S]

    # pull: per voxel hinge to its own mean -> mean per instance -> mean per scene
    dist = torch.linalg.vector_norm(emb - mean[seg], dim=1)
    hinge = (dist - delta_v).clamp_min(0.0) ** 2
    per_seg = emb.new_zeros(num_seg).index_add_(0, seg, hinge) / count
    pull_scene = emb.new_zeros(num_scenes).index_add_(0, seg_scene, per_seg) / inst_per_scene
    pull = pull_scene.mean()

    # reg: mean norm of instance means per scene
    norms = torch.linalg.vector_norm(mean, dim=1)
    reg_scene = emb.new_zeros(num_scenes).index_add_(0, seg_scene, norms) / inst_per_scene
    reg = reg_scene.mean()

    # push: unordered pairs of distinct instances of the same scene; segments are sorted by
    # scene, so segment i pairs with i+1 .. (last segment of its scene): O(sum_s C_s^2) pairs
    iu, ju = _same_scene_pairs(seg_scene, inst_per_scene.long())
    pair_dist = torch.linalg.vector_norm(mean[iu] - mean[ju], dim=1)
    pair_hinge = (2.0 * delta_d - pair_dist).clamp_min(0.0) ** 2
    pairs_per_scene = torch.bincount(seg_scene[iu], minlength=num_scenes).to(emb.dtype)
    push_scene = emb.new_zeros(num_scenes).index_add_(0, seg_scene[iu], pair_hinge)
    push_scene = push_scene / pairs_per_scene.clamp_min(1)
    push = _masked_mean(push_scene, inst_per_scene >= 2, embedding)

    total = pull_weight * pull + push_weight * push + reg_weight * reg
    return DiscriminativeTerms(total, pull, push, reg)


class DiscriminativeLoss(nn.Module):
    """Module form of :func:`discriminative_loss`; all constructor arguments are plain numbers."""

    def __init__(
        self,
        delta_v: float = 0.1,
        delta_d: float = 1.5,
        pull_weight: float = 1.0,
        push_weight: float = 1.0,
        reg_weight: float = 0.001,
        stuff_classes: Sequence[int] = STUFF_CLASSES,
        ignore_index: int = IGNORE_INDEX,
    ) -> None:
        super().__init__()
        self.delta_v, self.delta_d = float(delta_v), float(delta_d)
        self.pull_weight, self.push_weight = float(pull_weight), float(push_weight)
        self.reg_weight = float(reg_weight)
        self.stuff_classes = tuple(int(c) for c in stuff_classes)
        self.ignore_index = int(ignore_index)

    def forward(
        self, embedding: Tensor, instance: Tensor, batch: Tensor, semantic: Tensor | None = None
    ) -> DiscriminativeTerms:
        return discriminative_loss(
            embedding, instance, batch, semantic, self.delta_v, self.delta_d,
            self.pull_weight, self.push_weight, self.reg_weight,
            self.stuff_classes, self.ignore_index,
        )
