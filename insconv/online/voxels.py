"""The growing voxel scene of an online run, fed by per-frame change sets.

Rows are voxels in order of first appearance (row ids never change, so per-voxel state can
live in append-only buffers, :class:`insconv.incremental.growth.GrowBuffer`). The fusion
modules' key index (:class:`insconv.incremental.growth.KeyRows`) maps voxel keys
(:func:`insconv.sparse.pack_keys` of ``(0, x, y, z)``) to rows. Storage grows geometrically, so
a frame costs time proportional to its change set plus an amortised copy, and memory is
proportional to the number of voxels only.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from insconv.data.labels import IGNORE_INDEX
from insconv.data.scene import IMAGE2D_CHANNELS
from insconv.data.train.groups import change_set_channels, change_set_features
from insconv.incremental.growth import GrowBuffer, KeyRows
from insconv.sparse.coords import SPATIAL_BITS, pack_keys


def row_buffer(row_shape: tuple[int, ...], dtype: torch.dtype, fill: float | int = 0) -> GrowBuffer:
    """A CPU buffer of per-voxel rows of an online run (doubling capacity, numpy views via ``.data.numpy()``)."""
    return GrowBuffer(row_shape, dtype, "cpu", fill=fill, growth=2.0, min_capacity=16)


class VoxelScene:
    """All surface voxels reconstructed so far with their latest features and labels.

    Args:
        voxel_size: grid spacing in metres (voxel centre = grid * voxel_size).
        feature_names: network input features (see :func:`insconv.data.train.groups.change_set_features`).
    """

    def __init__(self, voxel_size: float, feature_names: Sequence[str] = ("color",)) -> None:
        if not float(voxel_size) > 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
        change_set_channels(feature_names)  # refuses names an online scene does not carry
        self.voxel_size = float(voxel_size)
        self.feature_names = tuple(feature_names)
        self._grid = row_buffer((3,), torch.int32)
        self._colors = row_buffer((3,), torch.uint8)
        self._tsdf = row_buffer((), torch.float32)
        self._semantic = row_buffer((), torch.int64, fill=IGNORE_INDEX)
        self._instance = row_buffer((), torch.int64)
        self._image2d = row_buffer((IMAGE2D_CHANNELS,), torch.float32) if "image2d" in self.feature_names else None
        self._index = KeyRows()

    def __len__(self) -> int:
        return self._index.n

    # ------------------------------------------------------------------ views
    @property
    def grid(self) -> np.ndarray:
        """int32 ``[N, 3]`` voxel grid coordinates (row order)."""
        return self._grid.data.numpy()

    @property
    def colors(self) -> np.ndarray:
        """uint8 ``[N, 3]`` latest colours."""
        return self._colors.data.numpy()

    @property
    def gt_semantic(self) -> np.ndarray:
        """int64 ``[N]`` ground-truth ScanNet-20 labels (-100 = unknown / ignore)."""
        return self._semantic.data.numpy()

    @property
    def gt_instance(self) -> np.ndarray:
        """int64 ``[N]`` ground-truth instance ids (0 = none)."""
        return self._instance.data.numpy()

    @property
    def centres(self) -> np.ndarray:
        """float64 ``[N, 3]`` voxel centres in metres."""
        return self.grid.astype(np.float64) * self.voxel_size

    def coords(self, rows: Tensor | None = None) -> Tensor:
        """int32 ``[M, 4]`` sparse-tensor coordinates ``(0, x, y, z)`` of ``rows`` (default all)."""
        g = torch.from_numpy(self.grid if rows is None else self.grid[rows.numpy()])
        return torch.cat([torch.zeros(len(g), 1, dtype=torch.int32), g], dim=1)

    def keys(self, rows: Tensor | None = None) -> Tensor:
        """int64 ``[M]`` voxel keys of ``rows`` (default all)."""
        return pack_keys(self.coords(rows))

    def features(self, rows: Tensor | None = None) -> Tensor:
        """float32 ``[M, C]`` network input features of ``rows`` (default all)."""
        idx = slice(None) if rows is None else rows.numpy()
        image2d = None if self._image2d is None else self.image2d[idx]
        return change_set_features(self.feature_names, self.colors[idx], self._tsdf.data.numpy()[idx], image2d)

    def _image_buffer(self) -> GrowBuffer:
        if self._image2d is None:
            raise ValueError("this scene has no image features (feature 'image2d' not among its inputs)")
        self._image2d.resize(len(self))
        return self._image2d

    @property
    def image2d(self) -> np.ndarray:
        """float32 ``[N, IMAGE2D_CHANNELS]`` image features as last set (zeros before; only with the
        ``image2d`` input)."""
        return self._image_buffer().data.numpy()

    def set_image2d(self, rows: Tensor, values: Tensor) -> None:
        """Set the image features of ``rows`` int64 ``[M]`` to ``values`` float ``[M, IMAGE2D_CHANNELS]``."""
        self._image_buffer().data[rows] = values.to(torch.float32)

    def rows_of(self, keys: Tensor) -> Tensor:
        """Row (int64 ``[M]``) of each voxel key, -1 where unknown."""
        return self._index.find(keys.to(torch.int64))

    def neighbourhood(self, rows: Tensor, radius: int) -> Tensor:
        """Sorted unique rows int64 ``[M']`` of the voxels within Chebyshev distance ``radius``
        (voxels) of ``rows [M]``, ``rows`` included; only voxels of the scene."""
        if radius < 0:
            raise ValueError(f"radius must be >= 0, got {radius}")
        if radius == 0 or rows.numel() == 0:
            return torch.unique(rows)
        # the ball is a box: dilate the keys one axis at a time (key arithmetic, 3 (2r + 1)
        # candidates per voxel of each pass instead of (2r + 1)^3), then keep the scene's voxels
        steps = torch.arange(-radius, radius + 1, dtype=torch.int64)
        keys = self.keys(rows)
        for shift in (0, SPATIAL_BITS, 2 * SPATIAL_BITS):
            keys = torch.unique((keys[:, None] + (steps << shift)[None, :]).view(-1))
        found = self.rows_of(keys)
        return torch.unique(torch.cat([rows, found[found >= 0]]))

    def rows_of_coords(self, coords: Tensor) -> Tensor:
        """Row of each sparse coordinate ``[M, 4]`` (batch column ignored), -1 where unknown."""
        c = coords.clone()
        c[:, 0] = 0
        return self.rows_of(pack_keys(c))

    # ----------------------------------------------------------------- update
    def apply(self, grid: np.ndarray, colors: np.ndarray, tsdf: np.ndarray, semantic: np.ndarray,
              instance: np.ndarray) -> tuple[Tensor, Tensor]:
        """Insert or update voxels (one change set).

        Args: grid int32 ``[M, 3]`` unique; colors uint8 ``[M, 3]``; tsdf float ``[M]``;
        semantic, instance int64 ``[M]`` (kept from a voxel's first appearance).

        Returns:
            ``(rows int64 [M], is_new bool [M])`` aligned with the given voxels.
        """
        m = len(grid)
        if m == 0:
            return torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.bool)
        coords = torch.cat([torch.zeros(m, 1, dtype=torch.int32), torch.from_numpy(np.asarray(grid, np.int32))], 1)
        keys = pack_keys(coords)
        rows = self.rows_of(keys)
        is_new = rows < 0
        if bool(is_new.any()):
            rows[is_new] = self._index.add(keys[is_new])
            sel = is_new.numpy()
            for buf, values in ((self._grid, grid), (self._colors, colors), (self._tsdf, tsdf),
                                (self._semantic, semantic), (self._instance, instance)):  # fmt: skip
                buf.append(torch.from_numpy(np.asarray(values)[sel]))
        old = ~is_new
        if bool(old.any()):
            r, sel = rows[old].numpy(), old.numpy()
            self._colors.data.numpy()[r] = np.asarray(colors)[sel]
            self._tsdf.data.numpy()[r] = np.asarray(tsdf)[sel]
        return rows, is_new

    def nbytes(self) -> int:
        """Bytes held by the voxel arrays and the key table."""
        arrays = (self._grid, self._colors, self._tsdf, self._semantic, self._instance, self._image2d)
        return sum(a.nbytes for a in arrays if a is not None) + self._index.nbytes
