"""Input checks of the online modules: tensors from arrays, voxel keys (private helper; the
key -> row index itself is :class:`insconv.incremental.growth.KeyRows`)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def as_tensor(x, name: str, dtype: torch.dtype | None = None) -> Tensor:
    """Return ``x`` (tensor, numpy array or sequence) as a CPU-or-same-device tensor."""
    if isinstance(x, Tensor):
        t = x
    elif isinstance(x, np.ndarray | list | tuple):
        t = torch.as_tensor(np.asarray(x))
    else:
        raise ValueError(f"{name} must be a torch.Tensor or numpy array, got {type(x).__name__}")
    if dtype is not None:
        t = t.to(dtype)
    return t


def query_keys(keys, name: str = "keys") -> Tensor:
    """Validate voxel keys: 1-D, integer. Returns a CPU int64 tensor ``[N]``."""
    k = as_tensor(keys, name)
    if k.dtype.is_floating_point or k.dtype.is_complex or k.dtype == torch.bool:
        raise ValueError(f"{name} must have an integer dtype (int64 voxel keys), got {k.dtype}")
    if k.dim() != 1:
        raise ValueError(f"{name} must have shape [N], got {list(k.shape)}")
    return k.to(torch.int64).cpu()


def check_keys(keys, name: str = "keys") -> Tensor:
    """Validate voxel keys: 1-D, integer, unique. Returns a CPU int64 tensor ``[N]``."""
    k = query_keys(keys, name)
    if k.numel() > 1 and torch.unique(k).numel() != k.numel():
        raise ValueError(f"{name} contains duplicate keys; each voxel may appear once per update")
    return k
