"""Kernel maps: the (input row, output row) pairs of a sparse convolution, grouped by offset.

A :class:`KernelMap` stores pairs in CSR form by kernel offset: offset ``k`` owns
``in_idx[start_k:end_k]`` / ``out_idx[start_k:end_k]``. Within one offset an output row
appears at most once, so per-offset scatters never collide (deterministic on every device).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import Tensor

from insconv.sparse.coords import CoordIndex, pack_keys, unpack_keys


@dataclass(frozen=True)
class KernelMap:
    """Pairs of a sparse convolution, grouped by kernel offset.

    in_idx, out_idx: int64 ``[P]``, sorted by offset then output row.
    counts: pairs per offset (``K`` Python ints, so no device sync when iterating).
    n_in, n_out: number of input / output rows.
    identity: index of an offset whose pairs are exactly ``(i, i)`` for all rows, or None
    (lets the conv skip gather/scatter for the centre tap of a submanifold conv).
    """

    in_idx: Tensor
    out_idx: Tensor
    counts: tuple[int, ...]
    n_in: int
    n_out: int
    identity: int | None = None

    @property
    def kernel_volume(self) -> int:
        return len(self.counts)

    @property
    def num_pairs(self) -> int:
        return int(self.in_idx.numel())

    def offset_slices(self) -> list[tuple[int, int, int]]:
        """``(k, start, end)`` for every offset with at least one pair."""
        out, start = [], 0
        for k, c in enumerate(self.counts):
            if c:
                out.append((k, start, start + c))
            start += c
        return out

    def transpose(self) -> KernelMap:
        """The map with inputs and outputs swapped (used by backward and transposed convs)."""
        return KernelMap(self.out_idx, self.in_idx, self.counts, self.n_out, self.n_in, self.identity)


def kernel_offsets(kernel_size: int, dilation: int = 1, centred: bool = True, device=None) -> Tensor:
    """Offsets ``[K, 3]`` int64 in (x, y, z) lexicographic order, matching the flattened
    weight layout of ``torch.nn.functional.conv3d``. Centred offsets span
    ``[-(k//2), k//2] * dilation`` (odd ``k``); uncentred span ``[0, k)`` (strided convs)."""
    if kernel_size < 1:
        raise ValueError(f"kernel_size must be >= 1, got {kernel_size}")
    if centred and kernel_size % 2 == 0:
        raise ValueError(f"a submanifold kernel must have odd size, got {kernel_size}")
    base = range(-(kernel_size // 2), kernel_size // 2 + 1) if centred else range(kernel_size)
    offs = torch.tensor(list(itertools.product(base, base, base)), dtype=torch.int64, device=device)
    return offs * dilation


def _pairs_from_table(table: Tensor, n_in: int, in_mask: Tensor | None) -> tuple[Tensor, Tensor, tuple[int, ...]]:
    """Neighbour table ``[M, K]`` (row of input or -1) -> CSR pairs grouped by offset."""
    if in_mask is not None:
        valid = table >= 0
        table = torch.where(valid & in_mask[table.clamp(min=0)], table, torch.full_like(table, -1))
    tt = table.t()
    k_idx, out_idx = (tt >= 0).nonzero(as_tuple=True)
    in_idx = tt[k_idx, out_idx]
    counts = torch.bincount(k_idx, minlength=table.shape[1]).tolist()
    return in_idx, out_idx, tuple(counts)


def submanifold_map(
    index: CoordIndex,
    coords: Tensor,
    kernel_size: int = 3,
    dilation: int = 1,
    out_rows: Tensor | None = None,
    in_mask: Tensor | None = None,
) -> KernelMap:
    """Kernel map of a submanifold conv on ``coords`` ``[N, 4]`` (indexed by ``index``).

    out_rows: optional int64 ``[M]`` subset of rows to compute outputs for; output row ``j``
      of the map is ``coords[out_rows[j]]`` (default: all ``N`` rows).
    in_mask: optional bool ``[N]``: only inputs with ``in_mask`` true contribute.
    """
    n = coords.shape[0]
    offs = kernel_offsets(kernel_size, dilation, centred=True, device=coords.device)
    centre = offs.shape[0] // 2
    base = coords if out_rows is None else coords[out_rows]
    m = base.shape[0]
    if m == 0 or n == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=coords.device)
        return KernelMap(empty, empty, (0,) * offs.shape[0], n, m)
    query = base.to(torch.int64).unsqueeze(1).repeat(1, offs.shape[0], 1)
    query[:, :, 1:] += offs.unsqueeze(0)
    table = index.lookup(query)
    in_idx, out_idx, counts = _pairs_from_table(table, n, in_mask)
    identity = centre if (out_rows is None and in_mask is None) else None
    return KernelMap(in_idx, out_idx, counts, n, m, identity)


def downsample(coords: Tensor) -> tuple[Tensor, KernelMap]:
    """Stride-2, kernel-2 downsampling of ``coords`` ``[N, 4]``.

    Returns the sorted unique parent cells ``[M, 4]`` (``floor(x / 2)``) and the map from the
    ``N`` fine rows to the ``M`` parents; offset ``k = 4*ox + 2*oy + oz`` with
    ``o = x - 2 * parent`` in ``{0, 1}^3``, matching ``conv3d(kernel_size=2, stride=2)``.
    The transposed map restores exactly the fine sites (``conv_transpose3d``).
    """
    n = coords.shape[0]
    if n == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=coords.device)
        return coords.new_zeros((0, 4)), KernelMap(empty, empty, (0,) * 8, 0, 0)
    c = coords.to(torch.int64)
    parent = c.clone()
    parent[:, 1:] = torch.div(c[:, 1:], 2, rounding_mode="floor")
    o = c[:, 1:] - 2 * parent[:, 1:]
    k = o[:, 0] * 4 + o[:, 1] * 2 + o[:, 2]
    keys, inverse = torch.unique(pack_keys(parent), sorted=True, return_inverse=True)
    order = torch.argsort(k * n + inverse)
    counts = torch.bincount(k, minlength=8).tolist()
    kmap = KernelMap(order, inverse[order], tuple(counts), n, keys.numel())
    return unpack_keys(keys), kmap
