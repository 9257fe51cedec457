"""Sorted int64 key tables shared by the fusion states (private helper).

A table is a strictly increasing int64 tensor ``[M]`` of voxel keys (see
:func:`insconv.sparse.coords.pack_keys`); per-key values live in parallel tensors that the
owner reorders with the index maps returned here. Lookups are ``searchsorted``; inserts are
an O(M + K log M) merge, so a frame costs time linear in the table, never a re-sort.
"""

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


def lookup(table: Tensor, query: Tensor) -> tuple[Tensor, Tensor]:
    """Positions of ``query [N]`` in the sorted ``table [M]``.

    Returns ``(pos [N] int64, found [N] bool)``; ``pos`` is clamped into ``[0, M)`` (0 when
    the table is empty) and only meaningful where ``found``.
    """
    if table.numel() == 0:
        z = torch.zeros(query.shape, dtype=torch.int64, device=query.device)
        return z, torch.zeros(query.shape, dtype=torch.bool, device=query.device)
    pos = torch.searchsorted(table, query).clamp_(max=table.numel() - 1)
    return pos, table[pos] == query


def insert(table: Tensor, new_keys: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Merge keys absent from ``table`` into it.

    ``new_keys [K]`` must be unique and not in ``table``. Returns ``(merged [M+K],
    old_pos [M], new_pos [K])``: ``merged[old_pos] == table`` and ``merged[new_pos] ==
    new_keys``.
    """
    m, k = table.numel(), new_keys.numel()
    if k == 0:
        return table, torch.arange(m, device=table.device), new_keys.new_empty(0)
    sorted_new, order = torch.sort(new_keys)
    ins = torch.searchsorted(table, sorted_new)
    slot_sorted = ins + torch.arange(k, device=table.device)
    is_new = torch.zeros(m + k, dtype=torch.bool, device=table.device)
    is_new[slot_sorted] = True
    merged = torch.empty(m + k, dtype=torch.int64, device=table.device)
    merged[slot_sorted] = sorted_new
    old_pos = torch.nonzero(~is_new).squeeze(1)
    merged[old_pos] = table
    new_pos = torch.empty(k, dtype=torch.int64, device=table.device)
    new_pos[order] = slot_sorted
    return merged, old_pos, new_pos
