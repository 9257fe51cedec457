"""Shared helpers of the losses: argument checks and per-(scene, instance) segments."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from insconv.data.labels import IGNORE_INDEX, STUFF_CLASSES

__all__ = ["IGNORE_INDEX", "STUFF_CLASSES"]


def check_rows(name: str, t: Tensor, n: int, ndim: int) -> None:
    """Raise ``ValueError`` unless ``t`` has ``ndim`` dims and ``n`` rows."""
    if not isinstance(t, Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.dim() != ndim or t.shape[0] != n:
        want = f"[{n}]" if ndim == 1 else f"[{n}, ...] ({ndim} dims)"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(t.shape)}")


def check_int(name: str, t: Tensor) -> None:
    if t.dtype.is_floating_point or t.dtype == torch.bool or t.is_complex():
        raise ValueError(f"{name}: expected an integer tensor, got {t.dtype}")


def check_voxel_inputs(embedding: Tensor, instance: Tensor, batch: Tensor, semantic: Tensor | None) -> int:
    """Validate embedding [N, D] and the int64 [N] instance / batch / optional semantic; return N."""
    if embedding.dim() != 2:
        raise ValueError(f"embedding: expected shape [N, D], got {tuple(embedding.shape)}")
    n = embedding.shape[0]
    check_rows("instance", instance, n, 1)
    check_rows("batch", batch, n, 1)
    check_int("instance", instance)
    check_int("batch", batch)
    if semantic is not None:
        check_rows("semantic", semantic, n, 1)
        check_int("semantic", semantic)
    return n


def zero_like_graph(*tensors: Tensor) -> Tensor:
    """A scalar 0 connected to the graph of ``tensors`` (so ``backward`` works, grads are 0)."""
    out = None
    for t in tensors:
        if t is None:
            continue
        z = t.sum() * 0.0
        out = z if out is None else out + z
    if out is None:
        raise ValueError("zero_like_graph: no tensor given")
    return out


def instance_voxel_mask(
    instance: Tensor,
    semantic: Tensor | None,
    stuff_classes: Sequence[int] = STUFF_CLASSES,
    ignore_index: int = IGNORE_INDEX,
) -> Tensor:
    """bool [N]: voxels that belong to a thing instance.

    ``instance > 0`` and, when ``semantic`` is given, its label is neither ``ignore_index``
    nor one of ``stuff_classes`` (ScanNet annotates walls/floors with object ids too).
    """
    mask = instance > 0
    if semantic is not None:
        mask &= semantic != ignore_index
        if len(stuff_classes) > 0:
            stuff = torch.as_tensor(list(stuff_classes), dtype=semantic.dtype, device=semantic.device)
            mask &= ~torch.isin(semantic, stuff)
    return mask


def segment_ids(batch: Tensor, instance: Tensor) -> tuple[Tensor, Tensor]:
    """Dense ids of the (scene, instance) pairs of the given voxels.

    Args: batch, instance: int64 [V] (voxels already restricted to instance voxels).
    Returns: seg int64 [V] in 0..M-1 and seg_scene int64 [M] (scene of each segment),
    segments ordered by (scene, instance id).
    """
    if batch.numel() == 0:
        empty = batch.new_zeros(0, dtype=torch.long)
        return empty, empty
    stride = int(instance.max().item()) + 1
    key = batch.long() * stride + instance.long()
    uniq, seg = torch.unique(key, return_inverse=True)
    return seg, uniq // stride


def segment_mean(values: Tensor, seg: Tensor, num_segments: int) -> tuple[Tensor, Tensor]:
    """Mean of the rows of ``values`` [V, ...] per segment; returns (mean [M, ...], count [M])."""
    count = torch.bincount(seg, minlength=num_segments).to(values.dtype)
    total = values.new_zeros((num_segments, *values.shape[1:])).index_add_(0, seg, values)
    shape = (num_segments,) + (1,) * (values.dim() - 1)
    return total / count.clamp_min(1).view(shape), count


def check_corr(corr: Tensor, batch: Tensor) -> None:
    """Validate the batch-level correspondence ``corr`` [N] (see :mod:`insconv.losses.total`).

    Each entry is -1 or the row of a voxel of *another* scene whose own ``corr`` is -1
    (a complete scene's voxel), and all matched voxels of a scene point into one scene.
    """
    n = batch.shape[0]
    check_rows("corr", corr, n, 1)
    check_int("corr", corr)
    if bool(((corr < -1) | (corr >= n)).any()):
        raise ValueError(f"corr: rows must be in -1..{n - 1}")
    src = torch.nonzero(corr >= 0).squeeze(1)
    tgt = corr[src]
    if bool((corr[tgt] != -1).any()):
        raise ValueError("corr: a partial voxel points to a row that is itself partial (corr != -1)")
    if bool((batch[tgt] == batch[src]).any()):
        raise ValueError("corr: a voxel points to a row of its own scene")
    if src.numel() > 0:
        num_scenes = int(batch.max().item()) + 1
        lo = torch.full((num_scenes,), torch.iinfo(torch.long).max, device=batch.device)
        hi = torch.full((num_scenes,), -1, dtype=torch.long, device=batch.device)
        lo = lo.scatter_reduce(0, batch[src].long(), batch[tgt].long(), reduce="amin")
        hi = hi.scatter_reduce(0, batch[src].long(), batch[tgt].long(), reduce="amax")
        touched = hi >= 0
        if bool((lo[touched] != hi[touched]).any()):
            raise ValueError("corr: a partial scene points into more than one complete scene")
