"""Temporal consistency loss, INS-Conv Eq. 9.

    L_con = 1/K sum_k 1/C sum_c 1/N_c^k sum_{i in c, scene k} [||u_c - e_i^k|| - delta_v]_+^2

u_c is the mean embedding of instance c over *all* its voxels in the complete scene;
e_i^k are the embeddings of the voxels of partial scene k whose corresponding complete
voxel (``corr``) belongs to c. Unmatched partial voxels and stuff / ignored instances are
excluded. The mean over c runs over the instances present in partial scene k (an instance
not yet reconstructed has N_c^k = 0), the mean over k over the partial scenes of a group
that contain any instance voxel, then the loss is averaged over groups (complete scenes).

Gradients reach both sides by default (``detach_complete=False``). Detaching ``u_c`` (Eq. 9
read as "the partial scenes predict what the complete scene predicts") looks natural but is
unstable: a systematic offset between partial and complete embeddings cannot be closed by a
parameter that moves every embedding alike (the embedding head's bias, a common feature
direction), yet the detached loss keeps pushing such parameters the same way every step, and
Adam turns that into a steady drift. Measured on the main job (80 epochs): embedding norm 266
with detached targets against ~2 without (``val/disc_reg`` 268 vs 2.2), val mIoU 10.6 % against
16.5 % for the symmetric variant, and online instance fusion, which compares embeddings
by ``exp(-d^2)``, failed on the drifted network. The symmetric loss is invariant to a common
offset, so that gradient vanishes. ``detach_complete=True`` keeps the detached variant.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from insconv.losses._common import (
    IGNORE_INDEX,
    STUFF_CLASSES,
    check_corr,
    check_voxel_inputs,
    instance_voxel_mask,
    segment_ids,
    segment_mean,
    zero_like_graph,
)


def consistency_loss(
    embedding: Tensor,
    instance: Tensor,
    batch: Tensor,
    corr: Tensor,
    semantic: Tensor | None = None,
    delta_v: float = 0.1,
    detach_complete: bool = False,
    stuff_classes: Sequence[int] = STUFF_CLASSES,
    ignore_index: int = IGNORE_INDEX,
) -> Tensor:
    """Eq. 9 over a batch of groups (complete scene + its partial scenes), rows concatenated.

    Args:
        embedding: float [N, D]; instance, batch: int64 [N] (instance ids of the complete
            scenes are used; partial voxels take the instance of their ``corr`` row).
        corr: int64 [N]; for a voxel of a partial scene the row of the voxel at the same
            coordinate in its group's complete scene, else -1 (complete voxels, no match).
        semantic: optional int64 [N] labels (stuff / ignored instances excluded).
    Returns: scalar; 0 with zero gradient when no partial voxel maps to an instance.
    """
    n = check_voxel_inputs(embedding, instance, batch, semantic)
    check_corr(corr, batch)

    src = torch.nonzero(corr >= 0).squeeze(1)  # partial voxels with a match
    if src.numel() == 0:
        return zero_like_graph(embedding)
    tgt = corr[src]

    # instances of the complete scenes that partial voxels point into
    complete_scenes = torch.unique(batch[tgt])
    in_complete = torch.isin(batch, complete_scenes)
    crow = torch.nonzero(in_complete & instance_voxel_mask(instance, semantic, stuff_classes, ignore_index)).squeeze(1)
    if crow.numel() == 0:
        return zero_like_graph(embedding)
    seg, seg_scene = segment_ids(batch[crow], instance[crow])
    num_seg = int(seg_scene.numel())
    u, _ = segment_mean(embedding[crow], seg, num_seg)  # [M, D]
    if detach_complete:
        u = u.detach()
    row_seg = torch.full((n,), -1, dtype=torch.long, device=embedding.device)
    row_seg[crow] = seg

    pseg = row_seg[tgt]
    keep = pseg >= 0
    src, pseg = src[keep], pseg[keep]
    if src.numel() == 0:
        return zero_like_graph(embedding)

    dist = torch.linalg.vector_norm(embedding[src] - u[pseg], dim=1)
    hinge = (dist - delta_v).clamp_min(0.0) ** 2

    # mean per (partial scene, instance) -> per partial scene -> per group -> over groups
    pscene = batch[src].long()
    pair_key, pair = torch.unique(pscene * num_seg + pseg, return_inverse=True)
    num_pair = int(pair_key.numel())
    per_pair, _ = segment_mean(hinge, pair, num_pair)
    pair_scene = pair_key // num_seg
    pair_group = seg_scene[pair_key % num_seg]
    scenes_k, pk = torch.unique(pair_scene, return_inverse=True)
    num_k = int(scenes_k.numel())
    per_k, _ = segment_mean(per_pair, pk, num_k)
    # check_corr guarantees one complete scene per partial scene, so this scatter is exact
    group_of_k = torch.zeros(num_k, dtype=torch.long, device=pk.device).scatter_(0, pk, pair_group)
    groups, gk = torch.unique(group_of_k, return_inverse=True)
    per_group, _ = segment_mean(per_k, gk, int(groups.numel()))
    return per_group.mean()


class ConsistencyLoss(nn.Module):
    """Module form of :func:`consistency_loss`."""

    def __init__(
        self,
        delta_v: float = 0.1,
        detach_complete: bool = False,
        stuff_classes: Sequence[int] = STUFF_CLASSES,
        ignore_index: int = IGNORE_INDEX,
    ) -> None:
        super().__init__()
        self.delta_v = float(delta_v)
        self.detach_complete = bool(detach_complete)
        self.stuff_classes = tuple(int(c) for c in stuff_classes)
        self.ignore_index = int(ignore_index)

    def forward(
        self,
        embedding: Tensor,
        instance: Tensor,
        batch: Tensor,
        corr: Tensor,
        semantic: Tensor | None = None,
    ) -> Tensor:
        return consistency_loss(
            embedding, instance, batch, corr, semantic, self.delta_v, self.detach_complete,
            self.stuff_classes, self.ignore_index,
        )
