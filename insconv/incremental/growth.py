"""Append-only state: the growth buffer, the key index, a growing coordinate index.

Incremental inference and the online states never re-sort or rebuild scene-sized structures
per frame: rows are appended (row ids stay stable until the next refresh), buffers grow
geometrically (amortised O(1) per appended row, :class:`GrowBuffer`), int64 keys map to rows
through one append-only index (:class:`KeyRows`), and the coordinate index (:class:`SiteSet`)
is a dense grid or voxel blocks whose block directory is such an index.
"""

from __future__ import annotations

import torch
from torch import Tensor

from insconv.sparse.coords import DENSE_GRID_MAX_CELLS, pack_keys

BLOCK_BITS = 3  # index blocks of 8^3 cells
BLOCK_CELLS = 1 << (3 * BLOCK_BITS)
_LOCAL_MASK = (1 << BLOCK_BITS) - 1


class GrowBuffer:
    """Rows ``[n, *row_shape]`` stored in a tensor with spare capacity.

    ``resize(n)`` / ``append(values)`` grow the row count; rows past the old count read as
    ``fill``. Reallocation happens only when capacity runs out and multiplies it by
    ``growth``, so appending is amortised O(1) per row.
    """

    def __init__(self, row_shape: tuple[int, ...], dtype: torch.dtype, device: torch.device | str,
                 fill: float | int = 0, growth: float = 1.5, min_capacity: int = 64) -> None:
        self.row_shape = tuple(row_shape)
        self.dtype = dtype
        self.device = torch.device(device)
        self.fill = fill
        self.growth = growth
        self.min_capacity = min_capacity
        self.n = 0
        self.reallocations = 0
        self._buf = torch.full((0, *self.row_shape), fill, dtype=dtype, device=self.device)

    @property
    def capacity(self) -> int:
        return self._buf.shape[0]

    @property
    def data(self) -> Tensor:
        """View of the ``n`` used rows (writes go to the buffer)."""
        return self._buf[: self.n]

    @property
    def nbytes(self) -> int:
        """Allocated bytes (capacity, not just used rows)."""
        return self._buf.numel() * self._buf.element_size()

    def _reserve(self, n: int) -> None:
        if n <= self.capacity:
            return
        cap = max(n, int(self.capacity * self.growth), self.min_capacity)
        buf = torch.empty((cap, *self.row_shape), dtype=self.dtype, device=self.device)
        buf[: self.n] = self._buf[: self.n]
        buf[self.n:] = self.fill
        self._buf = buf
        self.reallocations += 1

    def resize(self, n: int) -> None:
        """Grow to ``n`` rows (new rows hold ``fill``); shrinking raises ``ValueError``."""
        if n < self.n:
            raise ValueError(f"GrowBuffer only grows: has {self.n} rows, asked for {n}")
        self._reserve(n)
        self.n = n

    def append(self, values: Tensor) -> Tensor:
        """Append ``values [k, *row_shape]``; returns their row ids int64 ``[k]``."""
        k = values.shape[0]
        start = self.n
        self.resize(start + k)
        self._buf[start: start + k] = values.to(self.dtype)
        return torch.arange(start, start + k, dtype=torch.int64, device=self.device)


def _sorted_lookup(table: Tensor, query: Tensor) -> tuple[Tensor, Tensor]:
    """Positions of ``query [N]`` in the sorted ``table [M]``.

    Returns ``(pos [N] int64, found [N] bool)``; ``pos`` is clamped into ``[0, M)`` (0 when
    the table is empty) and only meaningful where ``found``.
    """
    if table.numel() == 0:
        z = torch.zeros(query.shape, dtype=torch.int64, device=query.device)
        return z, torch.zeros(query.shape, dtype=torch.bool, device=query.device)
    pos = torch.searchsorted(table, query).clamp_(max=table.numel() - 1)
    return pos, table[pos] == query


def _sorted_insert(table: Tensor, new_keys: Tensor) -> tuple[Tensor, Tensor, Tensor]:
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
    """The append-only key index: int64 keys -> dense rows ``0..n-1`` in insertion order (voxel
    keys of the online states, block keys of :class:`SiteSet`).

    Two sorted tables: the main one and one of recently added keys, merged into the main one
    when it holds more than ``1 / MERGE_FRACTION`` of it (at least :attr:`MIN_RECENT` keys).
    A frame adding ``K`` keys costs O(K log M) plus the amortised merges (O(MERGE_FRACTION)
    per key), not O(M): values indexed by row never move.
    """

    MERGE_FRACTION = 8
    MIN_RECENT = 4096

    def __init__(self, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        empty = torch.zeros(0, dtype=torch.int64, device=self.device)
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
        rows = torch.full(keys.shape, -1, dtype=torch.int64, device=keys.device)
        for table, table_rows in (self._main, self._recent):
            pos, found = _sorted_lookup(table, keys)
            if table.numel():
                rows = torch.where(found, table_rows[pos], rows)
        return rows

    def add(self, keys: Tensor) -> Tensor:
        """Append unique keys ``[K]`` that are absent; returns their rows ``n..n+K-1``."""
        rows = torch.arange(self.n, self.n + keys.numel(), dtype=torch.int64, device=self.device)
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
    merged, old_pos, new_pos = _sorted_insert(a[0], b[0])
    rows = torch.empty(merged.numel(), dtype=torch.int64, device=merged.device)
    rows[old_pos] = a[1]
    rows[new_pos] = b[1]
    return merged, rows


class SiteSet:
    """Append-only set of unique coordinates ``[n, 4]`` (batch, x, y, z) with stable rows.

    ``append`` adds new coordinates as rows ``n..n+k-1``; ``lookup`` maps coordinates to rows
    (-1 when absent). While the padded bounding box has at most ``max_dense_cells`` cells the
    index is a dense int32 grid whose box grows by ``margin`` of its extent on each side that
    overflows (amortised: O(log extent) regrowths), so neighbour queries are one add and one
    gather. Beyond that it switches to 8^3 voxel blocks: a block directory (a
    :class:`KeyRows` of block keys) plus a dense table per block (2 KiB per block).
    """

    def __init__(self, device: torch.device | str = "cpu", max_dense_cells: int = DENSE_GRID_MAX_CELLS,
                 margin: float = 0.25, pad: int = 2) -> None:
        self.device = torch.device(device)
        self.coords = GrowBuffer((4,), torch.int32, self.device, min_capacity=256)
        self.max_dense_cells = max_dense_cells
        self.margin = margin
        self.pad = pad
        self.regrids = 0
        self._grid: Tensor | None = None
        self._lo = self._hi = self._strides = None
        self._blocks: KeyRows | None = None
        self._table: GrowBuffer | None = None

    @property
    def n(self) -> int:
        return self.coords.n

    @property
    def dense(self) -> bool:
        return self._grid is not None

    @property
    def nbytes(self) -> int:
        """Bytes of the coordinates and the index."""
        b = self.coords.nbytes
        if self._grid is not None:
            b += self._grid.numel() * 4
        if self._table is not None:
            b += self._table.nbytes + self._blocks.nbytes
        return b

    # -- dense grid -------------------------------------------------------------------
    def _flat(self, c: Tensor) -> Tensor:
        return ((c - self._lo) * self._strides).sum(dim=-1)

    def _regrid(self, lo: Tensor, hi: Tensor) -> bool:
        """Dense grid over ``[lo, hi]`` (int64 [4]); False (no change) if it has too many cells."""
        dims = (hi - lo + 1).tolist()
        cells = dims[0] * dims[1] * dims[2] * dims[3]
        if cells > self.max_dense_cells:
            return False
        self._lo, self._hi = lo, hi
        self._strides = torch.tensor([dims[1] * dims[2] * dims[3], dims[2] * dims[3], dims[3], 1],
                                     dtype=torch.int64, device=self.device)
        self._grid = torch.full((cells,), -1, dtype=torch.int32, device=self.device)
        if self.n:
            self._grid[self._flat(self.coords.data.to(torch.int64))] = torch.arange(
                self.n, dtype=torch.int32, device=self.device)
        self.regrids += 1
        return True

    def _fit_box(self, new: Tensor) -> bool:
        """Make the dense box cover ``new`` (int64 [k, 4]) with padding; False if too large."""
        nlo, nhi = new.min(dim=0).values, new.max(dim=0).values
        nlo[1:] -= self.pad
        nhi[1:] += self.pad
        if self._grid is None:
            lo, hi = nlo, nhi
        else:
            if bool((nlo >= self._lo).all() and (nhi <= self._hi).all()):
                return True
            ext = (self._hi - self._lo + 1).to(torch.float64)
            grow = torch.ceil(ext * self.margin).to(torch.int64)
            grow[0] = 0
            lo = torch.where(nlo < self._lo, torch.minimum(nlo, self._lo - grow), self._lo)
            hi = torch.where(nhi > self._hi, torch.maximum(nhi, self._hi + grow), self._hi)
        return self._regrid(lo, hi)

    # -- voxel blocks -----------------------------------------------------------------
    @staticmethod
    def _split(c: Tensor) -> tuple[Tensor, Tensor]:
        blk = c.clone()
        blk[..., 1:] = c[..., 1:] >> BLOCK_BITS
        local = (((c[..., 1] & _LOCAL_MASK) << (2 * BLOCK_BITS))
                 | ((c[..., 2] & _LOCAL_MASK) << BLOCK_BITS) | (c[..., 3] & _LOCAL_MASK))
        return pack_keys(blk), local

    def _to_blocks(self) -> None:
        self._grid = None
        self._blocks = KeyRows(self.device)
        self._table = GrowBuffer((BLOCK_CELLS,), torch.int32, self.device, fill=-1, min_capacity=16)
        if self.n:
            self._block_insert(self.coords.data.to(torch.int64),
                               torch.arange(self.n, dtype=torch.int64, device=self.device))

    def _block_insert(self, c: Tensor, rows: Tensor) -> None:
        bkey, local = self._split(c)
        bid = self._blocks.find(bkey)
        miss = bid < 0
        if bool(miss.any()):
            new_keys, inverse = torch.unique(bkey[miss], return_inverse=True)
            ids = self._blocks.add(new_keys)  # block ids = rows of the block table
            self._table.resize(self._blocks.n)
            bid[miss] = ids[inverse]
        self._table.data[bid, local] = rows.to(torch.int32)

    # -- public -----------------------------------------------------------------------
    def append(self, new_coords: Tensor) -> Tensor:
        """Append coordinates ``[k, 4]`` that are unique and absent; returns rows int64 ``[k]``."""
        k = new_coords.shape[0]
        if k == 0:
            return torch.zeros(0, dtype=torch.int64, device=self.device)
        c = new_coords.to(torch.int64)
        if self._table is None and not self._fit_box(c):
            self._to_blocks()
        rows = self.coords.append(new_coords.to(torch.int32))
        if self._grid is not None:
            self._grid[self._flat(c)] = rows.to(torch.int32)
        else:
            self._block_insert(c, rows)
        return rows

    def lookup(self, query: Tensor) -> Tensor:
        """Row (int64) of each coordinate ``[..., 4]``, -1 where absent."""
        shape = query.shape[:-1]
        if self.n == 0 or query.numel() == 0:
            return torch.full(shape, -1, dtype=torch.int64, device=query.device)
        q = query.to(torch.int64)
        if self._grid is not None:
            inside = ((q >= self._lo) & (q <= self._hi)).all(dim=-1)
            flat = torch.where(inside, self._flat(q), torch.zeros((), dtype=torch.int64, device=q.device))
            found = gather(self._grid, flat).to(torch.int64)
            return torch.where(inside, found, torch.full_like(found, -1))
        bkey, local = self._split(q)
        bid = self._blocks.find(bkey)
        found = self._table.data[bid.clamp(min=0), local].to(torch.int64)
        return torch.where(bid >= 0, found, torch.full_like(found, -1))

    def neighbours(self, rows: Tensor, offsets: Tensor) -> Tensor:
        """Rows of ``coords[rows] + offsets``: int64 ``[M, K]`` (-1 absent); offsets ``[K, 3]``."""
        base = self.coords.data.index_select(0, rows).to(torch.int64)
        if self._grid is not None and int(offsets.abs().max()) <= self.pad:
            # every base row lies inside the box shrunk by `pad`, so no bounds check is needed
            off = (offsets.to(torch.int64) * self._strides[1:]).sum(dim=1)
            return gather(self._grid, self._flat(base)[:, None] + off[None, :]).to(torch.int64)
        q = base[:, None, :].repeat(1, offsets.shape[0], 1)
        q[:, :, 1:] += offsets.to(torch.int64)[None]
        return self.lookup(q)


def gather(table: Tensor, index: Tensor) -> Tensor:
    """``table[index]`` for a 1-D ``table`` and an integer ``index`` of any shape, through
    ``index_select``: 3-4x faster than advanced indexing on CPU at the sizes of a step (one-off
    micro-benchmark, 15 k indices)."""
    return table.index_select(0, index.reshape(-1)).view(index.shape)
