"""SparseTensor: sorted unique coordinates, features, tensor stride and a shared kernel-map cache."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from insconv.sparse.coords import CoordIndex, check_coords, pack_keys
from insconv.sparse.kernel_map import KernelMap, downsample, submanifold_map


class KernelMapCache:
    """Kernel maps and coordinate indices shared by every tensor derived from one input.

    Keys are tuples such as ``("subm", stride, kernel_size, dilation)`` or ``("down", stride)``.
    """

    def __init__(self) -> None:
        self._store: dict[tuple, Any] = {}

    def get(self, key: tuple, build: Callable[[], Any]) -> Any:
        if key not in self._store:
            self._store[key] = build()
        return self._store[key]

    def __len__(self) -> int:
        return len(self._store)

    def clear(self) -> None:
        self._store.clear()


class SparseTensor:
    """Features on sparse voxel sites.

    coords: int32 ``[N, 4]`` (batch, x, y, z), in units of this tensor's ``stride`` (level
      ``l`` of a UNet has stride ``2**l``; its coordinates are ``floor(fine / 2**l)``).
      Rows are kept sorted by packed key; unsorted input is sorted and ``input_order`` holds
      the permutation (``coords_sorted = coords_given[input_order]``).
    feats: ``[N, C]`` on the same device as ``coords``.
    Duplicate coordinates raise ``ValueError``.
    """

    def __init__(
        self,
        coords: Tensor,
        feats: Tensor,
        stride: int = 1,
        cache: KernelMapCache | None = None,
        *,
        _checked: bool = False,
    ) -> None:
        self.input_order: Tensor | None = None
        if not _checked:
            if not isinstance(feats, Tensor):
                raise ValueError(f"feats must be a torch.Tensor, got {type(feats).__name__}")
            if isinstance(coords, Tensor) and feats.device != coords.device:
                raise ValueError(f"coords are on {coords.device} but feats on {feats.device}")
            coords = check_coords(coords)
            if feats.dim() != 2:
                raise ValueError(f"feats must have shape [N, C], got {list(feats.shape)}")
            if feats.shape[0] != coords.shape[0]:
                raise ValueError(
                    f"feats has {feats.shape[0]} rows but coords has {coords.shape[0]}: lengths must match"
                )
            if coords.shape[0] > 1:
                keys = pack_keys(coords)
                if bool((keys[1:] <= keys[:-1]).any()):
                    keys, order = torch.sort(keys, stable=True)
                    if bool((keys[1:] == keys[:-1]).any()):
                        dup = coords[order[1:][keys[1:] == keys[:-1]][0]].tolist()
                        raise ValueError(f"coords contain duplicate rows, e.g. {dup}")
                    coords, feats, self.input_order = coords[order], feats[order], order
        self.coords = coords
        self.feats = feats
        self.stride = int(stride)
        self.cache = cache if cache is not None else KernelMapCache()

    def __len__(self) -> int:
        return self.coords.shape[0]

    def __repr__(self) -> str:
        return (f"SparseTensor(n={len(self)}, channels={self.feats.shape[1]}, stride={self.stride}, "
                f"device={self.device})")

    @property
    def device(self) -> torch.device:
        return self.coords.device

    @property
    def num_channels(self) -> int:
        return self.feats.shape[1]

    @property
    def batch_size(self) -> int:
        return int(self.coords[:, 0].max()) + 1 if len(self) else 0

    def replace(self, feats: Tensor) -> SparseTensor:
        """Same sites, stride and cache with new features ``[N, C']``."""
        if feats.shape[0] != len(self):
            raise ValueError(f"replacement feats have {feats.shape[0]} rows, tensor has {len(self)}")
        return SparseTensor(self.coords, feats, self.stride, self.cache, _checked=True)

    @property
    def index(self) -> CoordIndex:
        """Coordinate lookup for this stride (cached)."""
        return self.cache.get(("index", self.stride), lambda: CoordIndex(self.coords, pad=2))

    def submanifold_map(self, kernel_size: int = 3, dilation: int = 1) -> KernelMap:
        """Full submanifold kernel map at this stride (cached)."""
        return self.cache.get(
            ("subm", self.stride, kernel_size, dilation),
            lambda: submanifold_map(self.index, self.coords, kernel_size, dilation),
        )

    def down(self) -> tuple[Tensor, KernelMap]:
        """Parent coordinates ``[M, 4]`` and the fine -> parent map at this stride (cached)."""
        return self.cache.get(("down", self.stride), lambda: downsample(self.coords))


def same_sites(a: SparseTensor, b: SparseTensor) -> bool:
    """True when ``a`` and ``b`` have identical coordinates and stride."""
    if a.stride != b.stride or len(a) != len(b):
        return False
    return a.coords is b.coords or bool(torch.equal(a.coords, b.coords))


def cat(tensors: list[SparseTensor]) -> SparseTensor:
    """Concatenate features of tensors with equal coordinates along channels."""
    first = tensors[0]
    for t in tensors[1:]:
        if not same_sites(first, t):
            raise ValueError("cat needs tensors with identical coordinates and stride")
    return first.replace(torch.cat([t.feats for t in tensors], dim=1))


def add(a: SparseTensor, b: SparseTensor) -> SparseTensor:
    """Element-wise sum of two tensors with equal coordinates."""
    if not same_sites(a, b):
        raise ValueError("add needs tensors with identical coordinates and stride")
    return a.replace(a.feats + b.feats)
