"""Sorted int64 key tables shared by the fusion states (private helper).

A table is a strictly increasing int64 tensor ``[M]`` of voxel keys (see
:func:`insconv.sparse.coords.pack_keys`). Lookups are ``searchsorted``; :func:`insert` is an
O(M + K log M) merge. :class:`KeyRows` maps keys to rows in insertion order, so per-voxel
values can live in append-only buffers that are never copied on insert.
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


class KeyRows:
    """Voxel keys -> dense rows ``0..n-1`` in insertion order.

    Two sorted tables: the main one and one of recently added keys, merged into the main one
    when it holds more than ``1 / MERGE_FRACTION`` of it (at least :attr:`MIN_RECENT` keys).
    A frame adding ``K`` keys costs O(K log M) plus the amortised merges (O(MERGE_FRACTION)
    per key), not O(M): values indexed by row never move.
    """

    MERGE_FRACTION = 8
    MIN_RECENT = 4096

    def __init__(self) -> None:
        empty = torch.zeros(0, dtype=torch.int64)
        self._main = (empty, empty)  # (sorted keys, their rows)
        self._recent = (empty, empty)
        self.n = 0

    def __len__(self) -> int:
        return self.n

    @property
    def nbytes(self) -> int:
        """Bytes of the key and row tables."""
        return sum(t.numel() * t.element_size() for t in (*self._main, *self._recent))

    def find(self, keys: Tensor) -> Tensor:
        """Row of each key ``[N]`` (int64), -1 where absent."""
        rows = torch.full(keys.shape, -1, dtype=torch.int64)
        for table, table_rows in (self._main, self._recent):
            pos, found = lookup(table, keys)
            if table.numel():
                rows = torch.where(found, table_rows[pos], rows)
        return rows

    def add(self, keys: Tensor) -> Tensor:
        """Append unique keys ``[K]`` that are absent; returns their rows ``n..n+K-1``."""
        rows = torch.arange(self.n, self.n + keys.numel(), dtype=torch.int64)
        if keys.numel() == 0:
            return rows
        self.n += keys.numel()
        self._recent = _merge(self._recent, (keys, rows))
        if self._recent[0].numel() > max(self.MIN_RECENT, self._main[0].numel() // self.MERGE_FRACTION):
            self._main = _merge(self._main, self._recent)
            self._recent = (self._recent[0][:0], self._recent[1][:0])
        return rows

    def sorted(self) -> tuple[Tensor, Tensor]:
        """Every key, sorted ``[n]``, and its row ``[n]``."""
        return _merge(self._main, self._recent)


def _merge(a: tuple[Tensor, Tensor], b: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
    """Union of two sorted ``(keys, rows)`` tables with disjoint keys (``b``'s keys in any order)."""
    if b[0].numel() == 0:
        return a
    merged, old_pos, new_pos = insert(a[0], b[0])
    rows = torch.empty(merged.numel(), dtype=torch.int64)
    rows[old_pos] = a[1]
    rows[new_pos] = b[1]
    return merged, rows
