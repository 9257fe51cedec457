"""Points -> voxels (average pooling of duplicates) and back."""

from __future__ import annotations

import torch
from torch import Tensor

from insconv.sparse.coords import check_coords, pack_keys, unpack_keys
from insconv.sparse.tensor import SparseTensor


def voxelize(
    points: Tensor, feats: Tensor, voxel_size: float, batch: Tensor | None = None
) -> tuple[SparseTensor, Tensor]:
    """Quantise points ``[N, 3]`` (metres) to voxels of ``voxel_size`` metres.

    feats ``[N, C]`` are averaged over the points of a voxel. ``batch`` int ``[N]`` (default 0)
    becomes the batch column. Returns the SparseTensor (sorted sites) and ``inverse`` int64
    ``[N]``: the voxel row of each point (so ``devoxelize(t.feats, inverse)`` maps back).
    """
    if not isinstance(points, Tensor) or not points.dtype.is_floating_point:
        raise ValueError("points must be a floating-point torch.Tensor [N, 3]")
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape [N, 3], got {list(points.shape)}")
    if not isinstance(feats, Tensor) or feats.dim() != 2:
        got = list(feats.shape) if isinstance(feats, Tensor) else type(feats).__name__
        raise ValueError(f"feats must be a torch.Tensor [N, C], got {got}")
    if feats.shape[0] != points.shape[0]:
        raise ValueError(f"feats has {feats.shape[0]} rows but points has {points.shape[0]}")
    if feats.device != points.device:
        raise ValueError(f"points are on {points.device} but feats on {feats.device}")
    if not feats.dtype.is_floating_point:
        raise ValueError(f"feats are averaged per voxel and must be floating point, got {feats.dtype}")
    if batch is not None and (
        not isinstance(batch, Tensor) or batch.shape != (points.shape[0],) or batch.dtype.is_floating_point
    ):
        raise ValueError(f"batch must be an integer tensor of shape [{points.shape[0]}]")
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    if not torch.isfinite(points).all():
        raise ValueError("points contain non-finite values")
    n = points.shape[0]
    b = torch.zeros(n, dtype=torch.int64, device=points.device) if batch is None else batch.to(torch.int64)
    grid = torch.floor(points / voxel_size).to(torch.int64)
    coords = check_coords(torch.cat([b[:, None], grid], dim=1), "voxel coords")
    keys, inverse = torch.unique(pack_keys(coords), sorted=True, return_inverse=True)
    m = keys.numel()
    counts = torch.zeros(m, dtype=feats.dtype, device=feats.device).index_add_(
        0, inverse, torch.ones(n, dtype=feats.dtype, device=feats.device)
    )
    pooled = torch.zeros(m, feats.shape[1], dtype=feats.dtype, device=feats.device)
    if pooled.device.type == "cpu":
        pooled.index_add_(0, inverse, feats)  # serial on CPU: a fixed summation order
    else:  # CUDA index_add_ sums duplicates with atomics; the accumulate-put path sorts first
        pooled.index_put_((inverse,), feats, accumulate=True)
    pooled /= counts.clamp(min=1)[:, None]
    return SparseTensor(unpack_keys(keys), pooled, _checked=True), inverse


def devoxelize(voxel_feats: Tensor, inverse: Tensor) -> Tensor:
    """Per-point features ``[N, C]`` from voxel features ``[M, C]`` and ``inverse`` ``[N]``."""
    return voxel_feats[inverse]


def voxel_majority(labels: Tensor, inverse: Tensor, num_voxels: int, ignore_index: int = -100) -> Tensor:
    """Majority label per voxel ``[M]`` from point labels ``[N]`` (ignore_index when none valid).

    Ties go to the smaller label.
    """
    valid = labels != ignore_index
    out = torch.full((num_voxels,), ignore_index, dtype=labels.dtype, device=labels.device)
    if not bool(valid.any()):
        return out
    lab, inv = labels[valid].to(torch.int64), inverse[valid]
    lmin = int(lab.min())
    span = int(lab.max()) - lmin + 1
    votes = torch.zeros(num_voxels * span, dtype=torch.int64, device=labels.device)
    votes.index_add_(0, inv * span + (lab - lmin), torch.ones_like(lab))
    votes = votes.view(num_voxels, span)
    best = votes.argmax(dim=1)
    has = votes.sum(dim=1) > 0
    out[has] = (best[has] + lmin).to(labels.dtype)
    return out
