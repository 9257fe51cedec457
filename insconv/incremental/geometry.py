"""Growing coordinate pyramid: the active sites of every UNet level and their parent links.

Level ``l`` holds the sites of stride ``2**l`` (coordinates ``floor(fine / 2**l)``) in
append order: a site keeps its row until the next refresh; rows ``>= n_prev`` are the sites
that are new in the current step (``u in B \\ A_prev``). For each row of level ``l < L-1`` the
pyramid stores its parent row at level ``l+1`` and its child offset ``k = 4*ox + 2*oy + oz``
(the weight index of the stride-2 convs), so down / up maps of a residual set need no lookup.
"""

from __future__ import annotations

import torch
from torch import Tensor

from insconv.incremental.growth import GrowBuffer, SiteSet, gather
from insconv.sparse.coords import pack_keys, unpack_keys

CHILD_OFFSETS = torch.tensor([[ox, oy, oz] for ox in (0, 1) for oy in (0, 1) for oz in (0, 1)],
                             dtype=torch.int64)


class Level:
    """Sites of one level: coordinates/index, parent rows and child offsets, ``n_prev``."""

    def __init__(self, device: torch.device) -> None:
        self.sites = SiteSet(device)
        self.parent = GrowBuffer((), torch.int64, device, fill=-1, min_capacity=256)
        self.child_k = GrowBuffer((), torch.int64, device, fill=-1, min_capacity=256)
        self.n_prev = 0
        self.scratch: Tensor | None = None  # Pyramid.positions: int64 [>= n + 1], all -1 between calls

    @property
    def n(self) -> int:
        return self.sites.n

    @property
    def coords(self) -> Tensor:
        return self.sites.coords.data

    @property
    def nbytes(self) -> int:
        scratch = 0 if self.scratch is None else self.scratch.nbytes
        return self.sites.nbytes + self.parent.nbytes + self.child_k.nbytes + scratch


class Pyramid:
    """Active sites of ``num_levels`` levels, grown together from level-0 coordinates."""

    def __init__(self, num_levels: int, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        self.levels = [Level(self.device) for _ in range(num_levels)]

    @property
    def num_levels(self) -> int:
        return len(self.levels)

    def sizes(self) -> list[int]:
        return [lv.n for lv in self.levels]

    def begin_step(self) -> None:
        for lv in self.levels:
            lv.n_prev = lv.n

    def end_step(self) -> None:
        self.begin_step()

    def add_sites(self, coords: Tensor) -> Tensor:
        """Rows (int64 ``[K]``) of unique level-0 ``coords [K, 4]``; absent ones are appended,
        and their missing ancestors are appended at every coarser level."""
        lv0 = self.levels[0]
        rows = lv0.sites.lookup(coords)
        miss = rows < 0
        new = coords[miss]
        rows[miss] = lv0.sites.append(new)
        for lvl in range(self.num_levels - 1):
            if new.shape[0] == 0:
                break
            c = new.to(torch.int64)
            par = c.clone()
            par[:, 1:] = c[:, 1:] >> 1
            o = c[:, 1:] - 2 * par[:, 1:]
            k = o[:, 0] * 4 + o[:, 1] * 2 + o[:, 2]
            coarse = self.levels[lvl + 1]
            prow = coarse.sites.lookup(par)
            pmiss = prow < 0
            new = par.new_zeros((0, 4))
            if bool(pmiss.any()):
                keys, inverse = torch.unique(pack_keys(par[pmiss]), return_inverse=True)
                new = unpack_keys(keys)
                prow[pmiss] = coarse.sites.append(new)[inverse]
            self.levels[lvl].parent.append(prow)
            self.levels[lvl].child_k.append(k)
        return rows

    def neighbours(self, level: int, rows: Tensor, offsets: Tensor) -> Tensor:
        """Rows of the sites at ``coords[rows] + offsets`` on ``level``: int64 ``[M, K]``, -1 absent."""
        return self.levels[level].sites.neighbours(rows, offsets)

    def positions(self, level: int, rows: Tensor, query: Tensor) -> Tensor:
        """Position (int64, ``query``'s shape) of each ``query`` row of ``level`` in ``rows``
        (unique rows of that level, int64 ``[S]``), -1 where absent or where the query is -1.

        O(S + Q) through a per-level scratch array that holds -1 between calls: cell ``r + 1``
        of each of ``rows`` takes its position, the queries read cell ``q + 1`` (cell 0, never
        written, answers -1), the cells are reset (a sorted-set search cost 2-11x more here,
        one-off micro-benchmark).
        """
        lv = self.levels[level]
        if lv.scratch is None or lv.scratch.numel() <= lv.n:
            lv.scratch = torch.full((lv.n + 1 + lv.n // 4,), -1, dtype=torch.int64, device=self.device)
        scratch, cells = lv.scratch, rows + 1
        scratch[cells] = torch.arange(rows.numel(), device=rows.device)
        try:
            return gather(scratch, query + 1)
        finally:
            scratch[cells] = -1

    def shell(self, level: int, rows: Tensor, table: Tensor, pos: Tensor,
              offsets: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor] | None:
        """Active sites outside the set ``rows`` next to it, and their neighbour pairs into it
        (the ``(m, n)`` of Eq. 6). ``table [n, K]``: neighbour rows of some sites (-1: none);
        ``pos``: their :meth:`positions` in ``rows``. Returns the mask ``[n, K]`` of table
        entries outside ``rows``, the sorted unique shell rows ``M``, and ``m_idx`` / ``n_idx``
        ``[E]`` (positions in ``M`` / in ``rows``); None when every neighbour is in ``rows``."""
        outside = (table >= 0) & (pos < 0)
        if not bool(outside.any()):
            return None
        shell = torch.unique(table[outside])
        pm = self.positions(level, rows, self.neighbours(level, shell, offsets))
        m_idx, j = (pm >= 0).nonzero(as_tuple=True)
        return outside, shell, m_idx, gather(pm.reshape(-1), m_idx * pm.shape[1] + j)

    def parents(self, level: int, rows: Tensor) -> tuple[Tensor, Tensor]:
        """Parent rows on ``level + 1`` and child offsets ``k`` of ``rows`` on ``level``."""
        lv = self.levels[level]
        return lv.parent.data.index_select(0, rows), lv.child_k.data.index_select(0, rows)

    def children(self, level: int, rows: Tensor) -> Tensor:
        """Sorted rows on ``level - 1`` whose parent is one of ``rows`` (a level-``level`` set)."""
        fine = self.levels[level - 1]
        if rows.numel() == 0:
            return rows
        q = self.levels[level].coords[rows].to(torch.int64)
        q = q[:, None, :].repeat(1, 8, 1)
        q[:, :, 1:] = 2 * q[:, :, 1:] + CHILD_OFFSETS.to(q.device)[None]
        found = fine.sites.lookup(q)
        return torch.sort(found[found >= 0]).values

    def dilate(self, level: int, rows: Tensor, offsets: Tensor) -> Tensor:
        """Sorted unique active rows within the kernel footprint ``offsets`` of ``rows``."""
        if rows.numel() == 0:
            return rows
        t = self.neighbours(level, rows, offsets)
        return torch.unique(t[t >= 0])

    @property
    def nbytes(self) -> int:
        return sum(lv.nbytes for lv in self.levels)
