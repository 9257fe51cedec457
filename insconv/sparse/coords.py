"""Coordinate validation, packing of coordinates into sortable int64 keys, and lookup.

Coordinates are int32 ``[N, 4]`` rows ``(batch, x, y, z)`` in voxel units of their level.
A key packs a row into one int64 so that sorting keys sorts rows lexicographically;
neighbour queries never cross the batch column. Unbatched grids (a reconstruction's voxels,
blocks of voxels: numpy ``[N, 3]``) pack into 21 bits per axis instead (:func:`pack_grid`),
the range a growing reconstruction needs.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

SPATIAL_BITS = 16
SPATIAL_OFFSET = 1 << (SPATIAL_BITS - 1)  # x, y, z must lie in [-32768, 32767]
MAX_BATCH = 1 << 15
GRID_BITS = 21
GRID_OFFSET = 1 << (GRID_BITS - 1)  # unbatched grid coordinates must lie in [-2^20, 2^20)
DENSE_GRID_MAX_CELLS = 1 << 25  # 128 MiB of int32: above this, lookups use binary search


def check_coords(coords: Tensor, name: str = "coords") -> Tensor:
    """Validate ``coords`` and return it as a contiguous int32 ``[N, 4]`` tensor.

    Raises ``ValueError`` for a non-tensor, a non-integer dtype, a wrong shape, a negative
    batch index or spatial values outside the packable range.
    """
    if not isinstance(coords, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(coords).__name__}")
    if coords.dtype.is_floating_point or coords.dtype.is_complex or coords.dtype == torch.bool:
        raise ValueError(f"{name} must have an integer dtype (int32), got {coords.dtype}")
    if coords.dim() != 2 or coords.shape[1] != 4:
        raise ValueError(f"{name} must have shape [N, 4] (batch, x, y, z), got {list(coords.shape)}")
    if coords.device.type == "meta":
        raise ValueError(f"{name} is on the meta device: its values cannot be validated")
    if coords.numel():
        if int(coords[:, 0].min()) < 0 or int(coords[:, 0].max()) >= MAX_BATCH:
            raise ValueError(f"{name}[:, 0] (batch index) must lie in [0, {MAX_BATCH})")
        lo, hi = int(coords[:, 1:].min()), int(coords[:, 1:].max())
        if lo < -SPATIAL_OFFSET or hi >= SPATIAL_OFFSET:
            raise ValueError(
                f"{name}[:, 1:] spatial values must lie in [{-SPATIAL_OFFSET}, {SPATIAL_OFFSET}), "
                f"got [{lo}, {hi}]"
            )
    return coords.to(torch.int32).contiguous()


def pack_keys(coords: Tensor) -> Tensor:
    """Pack int ``[..., 4]`` coordinates into int64 keys ``[...]`` (lexicographic order)."""
    c = coords.to(torch.int64)
    key = c[..., 0]
    for d in range(1, 4):
        key = (key << SPATIAL_BITS) | (c[..., d] + SPATIAL_OFFSET)
    return key


def unpack_keys(keys: Tensor) -> Tensor:
    """Inverse of :func:`pack_keys`: int64 keys ``[M]`` -> int32 coords ``[M, 4]``."""
    mask = (1 << SPATIAL_BITS) - 1
    cols = []
    k = keys
    for _ in range(3):
        cols.append((k & mask) - SPATIAL_OFFSET)
        k = k >> SPATIAL_BITS
    cols.append(k)
    return torch.stack(cols[::-1], dim=1).to(torch.int32)


def duplicate_row_error(coords: Tensor, row: int, first: int) -> ValueError:
    """The error for ``coords[row]`` equal to the earlier ``coords[first]``."""
    return ValueError(f"coords: row {row} {coords[row].tolist()} repeats row {first}; coordinates must be unique")


class CoordIndex:
    """Lookup structure over a set of unique coordinates ``[N, 4]`` (ValueError naming the
    first repeated row otherwise).

    ``lookup(query)`` returns, for each query row, the row index of the equal coordinate or -1.
    A dense int32 grid over the bounding box (padded by ``pad`` cells) is used when it has at
    most ``DENSE_GRID_MAX_CELLS`` cells, otherwise binary search over sorted keys. Both are
    deterministic and device-agnostic. Queries outside the packable coordinate range (or with a
    batch index outside ``[0, MAX_BATCH)``) are never found.
    """

    def __init__(self, coords: Tensor, pad: int = 1) -> None:
        self.n = coords.shape[0]
        self.device = coords.device
        self.pad = int(pad)
        self._grid: Tensor | None = None
        self._keys: Tensor | None = None
        self._order: Tensor | None = None
        if self.n == 0:
            return
        c = coords.to(torch.int64)
        lo = c.min(dim=0).values
        hi = c.max(dim=0).values
        self._core_lo, self._core_hi = lo.clone(), hi.clone()
        lo[1:] -= self.pad
        hi[1:] += self.pad
        dims = (hi - lo + 1).tolist()
        cells = dims[0] * dims[1] * dims[2] * dims[3]
        if cells <= DENSE_GRID_MAX_CELLS:
            self._lo = lo
            self._dims = torch.tensor(dims, device=self.device, dtype=torch.int64)
            strides = [dims[1] * dims[2] * dims[3], dims[2] * dims[3], dims[3], 1]
            self._strides = torch.tensor(strides, device=self.device, dtype=torch.int64)
            # Flat cell numbers fit int32 unless the grid is huge (only if the limit is raised).
            self._flat_dtype = torch.int32 if cells < 2**31 else torch.int64
            grid = torch.full((cells,), -1, dtype=torch.int32, device=self.device)
            flat = self._flat(c)
            rows = torch.arange(self.n, dtype=torch.int32, device=self.device)
            grid[flat] = rows
            lost = grid[flat] != rows  # a row another row with the same cell overwrote
            if bool(lost.any()):
                i = int(torch.nonzero(lost)[0])
                j = int(grid[flat[i]])
                raise duplicate_row_error(coords, max(i, j), min(i, j))
            self._grid = grid
        else:
            keys = pack_keys(c)
            self._keys, self._order = torch.sort(keys, stable=True)
            same = self._keys[1:] == self._keys[:-1]
            if bool(same.any()):
                p = int(torch.nonzero(same)[0])
                raise duplicate_row_error(coords, int(self._order[p + 1]), int(self._order[p]))

    @property
    def uses_dense_grid(self) -> bool:
        """True when lookups go through the dense grid (False: binary search, or empty)."""
        return self._grid is not None

    def _flat(self, c: Tensor) -> Tensor:
        return ((c - self._lo) * self._strides).sum(dim=-1)

    def lookup(self, query: Tensor) -> Tensor:
        """Row index (int64) of each query coordinate ``[..., 4]``, -1 where absent."""
        shape = query.shape[:-1]
        if self.n == 0 or query.numel() == 0:
            return torch.full(shape, -1, dtype=torch.int64, device=query.device)
        q = query.to(torch.int64)
        if self._grid is not None:
            rel = q - self._lo
            inside = ((rel >= 0) & (rel < self._dims)).all(dim=-1)
            flat = (rel * self._strides).sum(dim=-1)
            flat = torch.where(inside, flat, torch.zeros_like(flat))
            found = self._grid[flat].to(torch.int64)
            return torch.where(inside, found, torch.full_like(found, -1))
        # Out-of-range fields would spill into their neighbours when packed: mask them first.
        packable = (q[..., 1:] >= -SPATIAL_OFFSET).all(dim=-1) & (q[..., 1:] < SPATIAL_OFFSET).all(dim=-1)
        packable &= (q[..., 0] >= 0) & (q[..., 0] < MAX_BATCH)
        keys = pack_keys(torch.where(packable[..., None], q, torch.zeros_like(q)))
        pos = torch.searchsorted(self._keys, keys).clamp_(max=self.n - 1)
        hit = (self._keys[pos] == keys) & packable
        return torch.where(hit, self._order[pos], torch.full_like(pos, -1))

    def neighbours(self, base: Tensor, offsets: Tensor, out: Tensor | None = None) -> Tensor:
        """Neighbour table ``[K, M]`` int32: row of ``base[m] + (0, *offsets[k])`` or -1.

        ``base`` int ``[M, 4]``; ``offsets`` int ``[K, 3]`` spatial offsets; ``out`` an optional
        contiguous int32 ``[K, M]`` to fill. When the dense grid is in use, ``base`` lies inside
        the indexed bounding box and every offset stays within the padding, each offset is one
        flat-index gather (no per-query bounds checks).
        """
        k, m = offsets.shape[0], base.shape[0]
        if out is None:
            out = torch.empty((k, m), dtype=torch.int32, device=base.device)
        if self.n == 0 or m == 0 or k == 0:
            return out.fill_(-1)
        if self._grid is not None and int(offsets.abs().max()) <= self.pad:
            b = base.to(torch.int32)
            lo, hi = b.min(dim=0).values.to(torch.int64), b.max(dim=0).values.to(torch.int64)
            if bool((lo >= self._core_lo).all()) and bool((hi <= self._core_hi).all()):
                flat = self._flat_columns(b)
                delta = (offsets.to(torch.int64) * self._strides[1:]).sum(dim=-1).tolist()
                for j in range(k):
                    torch.index_select(self._grid, 0, flat + delta[j], out=out[j])
                return out
        b = base.to(torch.int64)
        zero = torch.zeros(1, dtype=torch.int64, device=base.device)
        for j in range(k):  # one [M, 4] query per offset keeps memory at O(M)
            out[j] = self.lookup(b + torch.cat([zero, offsets[j].to(torch.int64)]))
        return out

    def _flat_columns(self, b: Tensor) -> Tensor:
        """Flat cell numbers of in-box rows ``[M, 4]``, one column at a time (no [M, 4] temps)."""
        lo, st = self._lo.tolist(), self._strides.tolist()
        flat = (b[:, 0].to(self._flat_dtype) - lo[0]) * st[0]
        for d in range(1, 4):
            flat += (b[:, d].to(self._flat_dtype) - lo[d]) * st[d]
        return flat



def pack_grid(grid: np.ndarray) -> np.ndarray:
    """int ``[N, 3]`` unbatched grid coordinates -> int64 ``[N]`` keys whose order is
    lexicographic (x, y, z)."""
    g = grid.astype(np.int64) + GRID_OFFSET
    return (g[:, 0] << (2 * GRID_BITS)) | (g[:, 1] << GRID_BITS) | g[:, 2]


def unpack_grid(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_grid`: int64 ``[N]`` -> int32 ``[N, 3]``."""
    m = (1 << GRID_BITS) - 1
    g = np.stack([(keys >> (2 * GRID_BITS)) & m, (keys >> GRID_BITS) & m, keys & m], axis=1) - GRID_OFFSET
    return g.astype(np.int32)
