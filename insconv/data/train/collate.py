"""Collate groups into one batch by concatenation (never padding).

Every member of every group becomes one batch entry ``b`` (the batch column of ``coords``):
group ``g``'s complete member first, then its partial members. Rows are sorted by
``(b, x, y, z)``, the order of :class:`insconv.sparse.SparseTensor`, so network outputs are
row-aligned with the batch. ``corr`` is the loss contract of :mod:`insconv.losses.total`:
for a partial voxel, the batch row of the same voxel in its group's complete member; -1 for
complete members' voxels and for partial voxels the complete member lacks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor

from insconv.data.train.groups import Group
from insconv.sparse.tensor import SparseTensor


@dataclass
class GroupBatch:
    """A batch of groups (N voxels, B members, G groups).

    coords int32 [N, 4] (member, x, y, z), sorted; feats float32 [N, C];
    semantic int64 [N] (-100 ignore); instance int64 [N] (0 none); corr int64 [N];
    offsets int64 [B + 1] (member b owns rows offsets[b]:offsets[b+1]);
    member_group int64 [B]; member_level float32 [B] (1 = complete); names: G scene names.
    """

    coords: Tensor
    feats: Tensor
    semantic: Tensor
    instance: Tensor
    corr: Tensor
    offsets: Tensor
    member_group: Tensor
    member_level: Tensor
    names: list[str]

    @property
    def batch(self) -> Tensor:
        """int64 [N] member index of each row."""
        return self.coords[:, 0].long()

    @property
    def num_members(self) -> int:
        return int(self.member_group.numel())

    @property
    def num_groups(self) -> int:
        return len(self.names)

    @property
    def member_complete(self) -> Tensor:
        """bool [B]: the member is its group's complete scene."""
        return self.member_level >= 1.0

    @property
    def row_complete(self) -> Tensor:
        """bool [N]: the row belongs to a complete member."""
        return self.member_complete[self.batch]

    def sparse(self) -> SparseTensor:
        """The network input (rows already sorted, so no permutation happens)."""
        return SparseTensor(self.coords, self.feats, _checked=True)

    def to(self, device: torch.device | str) -> GroupBatch:
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        for k, v in kw.items():
            if isinstance(v, Tensor):
                kw[k] = v.to(device, non_blocking=True)
        return GroupBatch(**kw)

    def pin_memory(self) -> GroupBatch:
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        for k, v in kw.items():
            if isinstance(v, Tensor):
                kw[k] = v.pin_memory()
        return GroupBatch(**kw)


def collate_groups(groups: Sequence[Group]) -> GroupBatch:
    """Concatenate groups; see the module docstring for the row order and ``corr``."""
    if len(groups) == 0:
        raise ValueError("collate_groups: empty list of groups")
    c = groups[0].complete.feats.shape[1]
    coords, feats, sem, inst, corr = [], [], [], [], []
    sizes, mgroup, mlevel = [], [], []
    row = 0
    b = 0
    for g, group in enumerate(groups):
        complete_row = row
        for k, m in enumerate(group.members):
            n = len(m)
            if m.feats.shape[1] != c:
                raise ValueError(f"collate_groups: group {group.name!r} has {m.feats.shape[1]} feature channels, "
                                 f"expected {c}")
            coords.append(np.concatenate([np.full((n, 1), b, np.int32), m.grid.astype(np.int32)], 1))
            feats.append(m.feats)
            sem.append(m.semantic)
            inst.append(m.instance)
            if k == 0:
                corr.append(np.full(n, -1, np.int64))
            else:
                corr.append(np.where(m.corr >= 0, m.corr + complete_row, -1))
            sizes.append(n)
            mgroup.append(g)
            mlevel.append(m.level)
            row += n
            b += 1
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    return GroupBatch(
        coords=torch.from_numpy(np.concatenate(coords)),
        feats=torch.from_numpy(np.concatenate(feats).astype(np.float32)),
        semantic=torch.from_numpy(np.concatenate(sem).astype(np.int64)),
        instance=torch.from_numpy(np.concatenate(inst).astype(np.int64)),
        corr=torch.from_numpy(np.concatenate(corr).astype(np.int64)),
        offsets=torch.from_numpy(offsets),
        member_group=torch.tensor(mgroup, dtype=torch.int64),
        member_level=torch.tensor(mlevel, dtype=torch.float32),
        names=[g.name for g in groups],
    )
