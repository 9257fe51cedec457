"""Map-style dataset of groups and the epoch-aware sampler that makes training reproducible.

The sampler yields ``(scene index, epoch)`` keys; the dataset draws everything random of a
group (levels, augmentation, crop) from ``np.random.default_rng([seed, epoch, index])``. So a
sample depends on neither the worker that loads it nor the history of the process: a run
resumed at epoch e sees exactly the batches an uninterrupted run sees.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler

from insconv.data.train.groups import Group, GroupBuilder, SceneSource


class GroupDataset(Dataset):
    """Groups of ``sources`` built by ``builder``.

    train=True: sampled levels and augmentation, randomness keyed by (seed, epoch, index).
    train=False: fixed ``levels`` (default: none sampled -- ``builder.num_partial`` evenly
    spaced in (0, 1)), no augmentation, no crop unless ``crop``; keyed by (seed, index).
    """

    def __init__(
        self,
        sources: Sequence[SceneSource],
        builder: GroupBuilder,
        train: bool = True,
        seed: int = 0,
        levels: Sequence[float] | None = None,
        crop: bool | None = None,
    ) -> None:
        self.sources = list(sources)
        self.builder = builder
        self.train = bool(train)
        self.seed = int(seed)
        if levels is None and not train:
            k = builder.num_partial
            levels = [(i + 1) / (k + 1) for i in range(k)]
        self.levels = None if levels is None else [float(v) for v in levels]
        self.crop = self.train if crop is None else bool(crop)

    def __len__(self) -> int:
        return len(self.sources)

    def rng(self, index: int, epoch: int = 0) -> np.random.Generator:
        key = [self.seed, epoch, index] if self.train else [self.seed, index]
        return np.random.default_rng(key)

    def __getitem__(self, key: int | tuple[int, int]) -> Group:
        index, epoch = (int(key[0]), int(key[1])) if isinstance(key, tuple) else (int(key), 0)
        if not 0 <= index < len(self.sources):
            raise IndexError(f"GroupDataset: index {index} out of range 0..{len(self.sources) - 1}")
        return self.builder.build(
            self.sources[index], self.rng(index, epoch), levels=self.levels,
            augment=self.train, crop=self.crop,
        )  # fmt: skip


class GroupSampler(DistributedSampler):
    """Deterministic (optionally shuffled) order per epoch, split across ``num_replicas`` ranks.

    Yields ``(index, epoch)`` keys for :class:`GroupDataset`. Training pads the order to a
    multiple of the world size (every rank takes the same number of steps); with
    ``pad=False`` (validation) rank r takes every world-size-th scene and nothing repeats.
    Lightning calls ``set_epoch`` and, this being a ``DistributedSampler``, leaves it unwrapped.
    """

    def __init__(
        self,
        length: int,
        shuffle: bool = True,
        seed: int = 0,
        num_replicas: int = 1,
        rank: int = 0,
        pad: bool = True,
    ) -> None:
        if not 0 <= rank < num_replicas:
            raise ValueError(f"GroupSampler: rank {rank} outside 0..{num_replicas - 1}")
        # DistributedSampler only needs len(dataset); avoid touching torch.distributed
        super().__init__(range(length), num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed)
        self.length = int(length)
        self.pad = bool(pad)

    def order(self) -> list[int]:
        """This rank's scene indices for the current epoch."""
        idx = list(range(self.length))
        if self.shuffle:
            g = torch.Generator()
            g.manual_seed(self.seed + self.epoch)
            idx = torch.randperm(self.length, generator=g).tolist()
        if self.pad and self.length:
            total = -(-self.length // self.num_replicas) * self.num_replicas
            idx = (idx * (total // self.length + 1))[:total]
        return idx[self.rank :: self.num_replicas]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        return iter([(i, self.epoch) for i in self.order()])

    def __len__(self) -> int:
        if self.pad:
            return -(-self.length // self.num_replicas) if self.length else 0
        return len(range(self.rank, self.length, self.num_replicas))
