"""Kernel maps: the (input row, output row) pairs of a sparse convolution, grouped by offset.

A :class:`KernelMap` stores pairs in CSR form by kernel offset: offset ``k`` owns
``in_idx[start_k:end_k]`` / ``out_idx[start_k:end_k]``. Within one offset an output row
appears at most once, so per-offset scatters never collide (deterministic on every device).
"""

from __future__ import annotations

import itertools
import weakref
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from insconv.sparse.coords import CoordIndex, duplicate_row_error, pack_keys, unpack_keys


@dataclass(frozen=True)
class KernelMap:
    """Pairs of a sparse convolution, grouped by kernel offset.

    in_idx, out_idx: int64 ``[P]``, sorted by offset then output row.
    counts: pairs per offset (``K`` Python ints, so no device sync when iterating).
    n_in, n_out: number of input / output rows.
    identity: index of an offset whose pairs are exactly ``(i, i)`` for all rows, or None
    (lets the conv skip gather/scatter for the centre tap of a submanifold conv).

    The map is immutable; derived data (its transpose, the conv execution plan) is cached on
    it, so build a map once and reuse it for every layer that shares it.
    """

    in_idx: Tensor
    out_idx: Tensor
    counts: tuple[int, ...]
    n_in: int
    n_out: int
    identity: int | None = None
    _cache: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def kernel_volume(self) -> int:
        return len(self.counts)

    @property
    def num_pairs(self) -> int:
        return int(self.in_idx.numel())

    @property
    def device(self) -> torch.device:
        return self.in_idx.device

    def offset_slices(self) -> list[tuple[int, int, int]]:
        """``(k, start, end)`` for every offset with at least one pair."""
        out, start = [], 0
        for k, c in enumerate(self.counts):
            if c:
                out.append((k, start, start + c))
            start += c
        return out

    def offset_of_pairs(self) -> Tensor:
        """int64 ``[P]``: the kernel offset of every pair."""
        counts = torch.tensor(self.counts, dtype=torch.int64, device=self.device)
        return torch.repeat_interleave(torch.arange(len(self.counts), device=self.device), counts)

    def transpose(self) -> KernelMap:
        """The map with inputs and outputs swapped (used by backward and transposed convs).

        Cached: repeated calls return the same object, and ``m.transpose().transpose() is m``
        while ``m`` is alive, so execution plans are built once per direction.
        """
        t = self._cache.get("transpose")
        if t is not None:
            return t
        origin = self._cache.get("transpose_of")
        if origin is not None and origin() is not None:
            return origin()
        t = KernelMap(self.out_idx, self.in_idx, self.counts, self.n_out, self.n_in, self.identity)
        t._cache["transpose_of"] = weakref.ref(self)  # no strong cycle: tensors free promptly
        self._cache["transpose"] = t
        return t

    def restrict(self, out_rows: Tensor | None = None, in_mask: Tensor | None = None) -> KernelMap:
        """The sub-map with outputs ``out_rows`` only and inputs where ``in_mask`` is true.

        out_rows: unique int ``[M]`` rows of this map's outputs; output ``j`` of the result is
          output ``out_rows[j]`` of this map (default: all outputs, same numbering).
        in_mask: bool ``[n_in]``; inputs keep their numbering.
        Works for every kind of map (submanifold, downsample, transposed).
        """
        in_mask = _check_in_mask(in_mask, self.n_in, self.device)
        out_rows = _check_out_rows(out_rows, self.n_out, self.device, unique=True)
        keep = torch.ones(self.num_pairs, dtype=torch.bool, device=self.device)
        out_idx = self.out_idx
        n_out = self.n_out
        if in_mask is not None:
            keep &= in_mask[self.in_idx]
        if out_rows is not None:
            n_out = out_rows.numel()
            new_pos = torch.full((self.n_out,), -1, dtype=torch.int64, device=self.device)
            new_pos[out_rows] = torch.arange(n_out, dtype=torch.int64, device=self.device)
            out_idx = new_pos[out_idx]
            keep &= out_idx >= 0
        sel = keep.nonzero().squeeze(1)
        k = self.offset_of_pairs()[sel]
        in_new, out_new = self.in_idx[sel], out_idx[sel]
        if out_rows is not None:  # restore "sorted by offset, then output row"
            order = torch.argsort(k * max(n_out, 1) + out_new)
            k, in_new, out_new = k[order], in_new[order], out_new[order]
        counts = tuple(torch.bincount(k, minlength=self.kernel_volume).tolist())
        identity = self.identity if (out_rows is None and in_mask is None) else None
        return KernelMap(in_new, out_new, counts, self.n_in, n_out, identity)


def _check_out_rows(out_rows: Tensor | None, n: int, device, unique: bool = False) -> Tensor | None:
    if out_rows is None:
        return None
    if not isinstance(out_rows, Tensor) or out_rows.dim() != 1:
        raise ValueError("out_rows must be a 1-D integer tensor of row indices")
    if out_rows.dtype.is_floating_point or out_rows.dtype.is_complex or out_rows.dtype == torch.bool:
        raise ValueError(f"out_rows must have an integer dtype, got {out_rows.dtype}")
    if out_rows.device != device:
        raise ValueError(f"out_rows is on {out_rows.device} but the coordinates are on {device}")
    out_rows = out_rows.to(torch.int64)
    if out_rows.numel():
        if int(out_rows.min()) < 0 or int(out_rows.max()) >= n:
            raise ValueError(f"out_rows values must lie in [0, {n})")
        if unique and out_rows.numel() > 1:
            s = torch.sort(out_rows).values
            if bool((s[1:] == s[:-1]).any()):
                raise ValueError("out_rows must not contain duplicates")
    return out_rows


def _check_in_mask(in_mask: Tensor | None, n: int, device) -> Tensor | None:
    if in_mask is None:
        return None
    if not isinstance(in_mask, Tensor) or in_mask.dtype != torch.bool or in_mask.shape != (n,):
        got = f"{in_mask.dtype} {list(in_mask.shape)}" if isinstance(in_mask, Tensor) else type(in_mask).__name__
        raise ValueError(f"in_mask must be a bool tensor of shape [{n}], got {got}")
    if in_mask.device != device:
        raise ValueError(f"in_mask is on {in_mask.device} but the coordinates are on {device}")
    return in_mask


def kernel_offsets(kernel_size: int, dilation: int = 1, centred: bool = True, device=None) -> Tensor:
    """Offsets ``[K, 3]`` int64 in (x, y, z) lexicographic order, matching the flattened
    weight layout of ``torch.nn.functional.conv3d``. Centred offsets span
    ``[-(k//2), k//2] * dilation`` (odd ``k``); uncentred span ``[0, k)`` (strided convs)."""
    if kernel_size < 1:
        raise ValueError(f"kernel_size must be >= 1, got {kernel_size}")
    if dilation < 1:
        raise ValueError(f"dilation must be >= 1, got {dilation}")
    if centred and kernel_size % 2 == 0:
        raise ValueError(f"a submanifold kernel must have odd size, got {kernel_size}")
    base = range(-(kernel_size // 2), kernel_size // 2 + 1) if centred else range(kernel_size)
    offs = torch.tensor(list(itertools.product(base, base, base)), dtype=torch.int64, device=device)
    return offs * dilation


def _pattern_dtype(kv: int) -> torch.dtype | None:
    """Integer dtype holding one bit per offset (None: too many offsets to group by pattern)."""
    return torch.int32 if kv <= 31 else torch.int64 if kv <= 62 else None


def _pairs_from_table(
    table: Tensor, symmetric: bool = False
) -> tuple[Tensor, Tensor, tuple[int, ...], Tensor | None]:
    """Neighbour table ``[K, M]`` int32 (input row or -1) -> CSR pairs sorted by offset, output.

    Also returns each output's pattern (bit ``k`` set when it has a pair at offset ``k``), or
    None when ``K > 62``. ``symmetric``: the table of a full submanifold map on key-sorted
    coordinates, where rows ``K-1-k`` are not filled in yet. Pairs of offset ``K-1-k`` are the
    swapped pairs of offset ``k`` (and already sorted by output, since ``o -> o + d`` is
    monotone in the key order), so only half of the offsets are searched; the mirrored rows of
    ``table`` are filled in place.
    """
    kv, m = table.shape
    dev = table.device
    pdt = _pattern_dtype(kv)
    pattern = torch.zeros(m, dtype=pdt, device=dev) if pdt is not None else None
    ins: list[Tensor | None] = [None] * kv
    outs: list[Tensor | None] = [None] * kv
    half = kv // 2 if symmetric else kv
    for k in range(half):  # per offset: O(M) temporaries, outputs come out sorted
        valid = table[k] >= 0
        o = valid.nonzero().squeeze(1)
        outs[k], ins[k] = o, table[k].index_select(0, o).to(torch.int64)
        if pattern is not None:
            pattern.add_(valid, alpha=1 << k)
    if symmetric:
        centre = kv // 2
        ins[centre] = outs[centre] = torch.arange(m, device=dev)
        table[centre] = torch.arange(m, dtype=torch.int32, device=dev)
        if pattern is not None:
            pattern += 1 << centre
        for k in range(half):
            mk, i, o = kv - 1 - k, ins[k], outs[k]
            if i.numel() > 1 and not bool((i[1:] > i[:-1]).all()):  # coords not key-sorted
                order = torch.argsort(i)
                i, o = i[order], o[order]
            ins[mk], outs[mk] = o, i
            table[mk].index_copy_(0, i, o.to(torch.int32))
            if pattern is not None:
                pattern.add_(table[mk] >= 0, alpha=1 << mk)
    counts = tuple(int(t.numel()) for t in outs)
    return torch.cat(ins), torch.cat(outs), counts, pattern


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
    if index.n != n:
        raise ValueError(f"index holds {index.n} coordinates but coords has {n} rows")
    offs = kernel_offsets(kernel_size, dilation, centred=True, device=coords.device)
    out_rows = _check_out_rows(out_rows, n, coords.device)
    in_mask = _check_in_mask(in_mask, n, coords.device)
    centre = offs.shape[0] // 2
    base = coords if out_rows is None else coords[out_rows]
    m = base.shape[0]
    if m == 0 or n == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=coords.device)
        return KernelMap(empty, empty, (0,) * offs.shape[0], n, m)
    full = out_rows is None and in_mask is None
    if full:  # search only offsets before the centre; the rest are their mirror images
        table = torch.full((offs.shape[0], m), -1, dtype=torch.int32, device=coords.device)
        index.neighbours(base, offs[:centre], out=table[:centre])
    else:
        table = index.neighbours(base, offs)  # int32 [K, M]
    if in_mask is not None:
        table = torch.where(in_mask[table.clamp(min=0)], table, torch.full_like(table, -1))
    in_idx, out_idx, counts, pattern = _pairs_from_table(table, symmetric=full)
    kmap = KernelMap(in_idx, out_idx, counts, n, m, centre if full else None)
    # Hand the table to the conv's plan builder (it pops them), saving a rebuild from pairs.
    kmap._cache["table"] = table
    if pattern is not None:
        kmap._cache["pattern"] = pattern
    if full:  # pairs of offset k are the swapped pairs of offset K-1-k
        kmap._cache["symmetric"] = True
    return kmap


def downsample(coords: Tensor) -> tuple[Tensor, KernelMap]:
    """Stride-2, kernel-2 downsampling of ``coords`` ``[N, 4]``.

    Returns the sorted unique parent cells ``[M, 4]`` (``floor(x / 2)``) and the map from the
    ``N`` fine rows to the ``M`` parents; offset ``k = 4*ox + 2*oy + oz`` with
    ``o = x - 2 * parent`` in ``{0, 1}^3``, matching ``conv3d(kernel_size=2, stride=2)``;
    ValueError naming the first repeated row of ``coords``. The transposed map restores exactly
    the fine sites (``conv_transpose3d``). Restrict either
    to subsets with :meth:`KernelMap.restrict`.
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
    pair = k * n + inverse  # equal for two rows exactly when they are the same voxel
    order = torch.argsort(pair, stable=True)
    same = pair[order[1:]] == pair[order[:-1]]
    if bool(same.any()):
        p = int(torch.nonzero(same)[0])
        raise duplicate_row_error(coords, int(order[p + 1]), int(order[p]))
    counts = torch.bincount(k, minlength=8).tolist()
    kmap = KernelMap(order, inverse[order], tuple(counts), n, keys.numel())
    return unpack_keys(keys), kmap
