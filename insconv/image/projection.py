"""Back-projection of per-pixel vectors onto the voxels the pixels hit, and their aggregate over
views: the Semantic Projection block's 2D -> 3D step.

Camera model as the TSDF integration (:mod:`insconv.data.recon.tsdf`): pinhole intrinsic of the
depth image, pixel (u, v) centred at integer coordinates, camera-to-world pose in OpenCV axes,
depth in metres valid in ``[depth_min, depth_max]``; voxel (i, j, k) is the cube centred at
world position (i, j, k) * voxel_size, so a pixel hits the voxel its surface point rounds to,
the voxel a reconstruction of that surface holds.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from insconv.data.scene import check_intrinsic, check_pose
from insconv.incremental.growth import GrowBuffer, KeyRows
from insconv.sparse.coords import pack_keys


def voxel_keys(grid: Tensor) -> Tensor:
    """int64 [M] keys of int [M, 3] voxels (batch 0 of :func:`insconv.sparse.coords.pack_keys`)."""
    return pack_keys(torch.nn.functional.pad(grid.to(torch.int64), (1, 0)))


def hits_among(grid: Tensor, voxels: Tensor) -> Tensor:
    """bool [P]: which hit voxels int [P, 3] (of :func:`backproject_pixels`) are among ``voxels`` int [K, 3]."""
    return torch.isin(voxel_keys(grid), voxel_keys(torch.as_tensor(voxels).to(grid.device)))


def backproject_pixels(
    depth: Any,
    intrinsic: Any,
    pose: Any,
    voxel_size: float,
    depth_min: float = 0.1,
    depth_max: float = 4.0,
) -> tuple[Tensor, Tensor]:
    """The voxel each pixel with valid depth hits.

    Args:
        depth: float [H, W] metres (0 / non-finite / out of range = no hit), array or tensor.
        intrinsic: [3, 3] pinhole intrinsic of the depth image. pose: [4, 4] camera-to-world.
        voxel_size: grid spacing, metres.
    Returns: (pixel int64 [P]: flat index ``v * W + u``, grid int32 [P, 3]), on depth's device.
    """
    k = torch.as_tensor(check_intrinsic(np.asarray(intrinsic), "backproject_pixels"), dtype=torch.float64)
    p = torch.as_tensor(check_pose(np.asarray(pose), "backproject_pixels"), dtype=torch.float64)
    d = torch.as_tensor(depth)
    if d.dim() != 2:
        raise ValueError(f"backproject_pixels: depth must be [H, W], got {tuple(d.shape)}")
    if not voxel_size > 0:
        raise ValueError(f"backproject_pixels: voxel_size must be > 0, got {voxel_size}")
    d = d.to(torch.float64)
    pix = torch.nonzero((torch.isfinite(d) & (d >= depth_min) & (d <= depth_max)).reshape(-1)).squeeze(1)
    w = d.shape[1]
    z = d.reshape(-1)[pix]
    u, v = (pix % w).to(torch.float64), (pix // w).to(torch.float64)
    k, p = k.to(d.device), p.to(d.device)
    cam = torch.stack([(u - k[0, 2]) * z / k[0, 0], (v - k[1, 2]) * z / k[1, 1], z], 1)
    world = cam @ p[:3, :3].T + p[:3, 3]
    grid = torch.floor(world / voxel_size + 0.5).to(torch.int32)
    return pix, grid


class ViewAggregate:
    """Per-voxel weighted mean and maximum of the vectors of every pixel, in every view, that hit it.

    Pixel i of a view with vector f_i and weight q_i adds q_i f_i to its voxel's sum and q_i to
    its weight, and takes the element-wise max; with unit weights the mean is the plain mean
    over the voxel's pixels, so a view covering a voxel with more pixels (closer, more frontal:
    a better view of it) counts more. Append-only (rows never move), on one device.

    Args:
        channels: C, the length of a pixel's vector.
    """

    def __init__(self, channels: int, device: torch.device | str = "cpu") -> None:
        if channels < 1:
            raise ValueError(f"ViewAggregate: channels must be >= 1, got {channels}")
        self.channels = int(channels)
        self.device = torch.device(device)
        self._index = KeyRows(self.device)
        self._sum = GrowBuffer((self.channels,), torch.float64, self.device, growth=2.0)
        self._max = GrowBuffer((self.channels,), torch.float32, self.device, fill=float("-inf"), growth=2.0)
        self._weight = GrowBuffer((), torch.float64, self.device, growth=2.0)
        self._pixels = GrowBuffer((), torch.int64, self.device, growth=2.0)

    def __len__(self) -> int:
        return self._index.n

    @property
    def nbytes(self) -> int:
        return self._index.nbytes + sum(b.nbytes for b in (self._sum, self._max, self._weight, self._pixels))

    @property
    def out_channels(self) -> int:
        """Channels of :meth:`query`: mean (C), max (C), log(1 + pixels) (1)."""
        return 2 * self.channels + 1

    def add(self, grid: Tensor, values: Tensor, weights: Tensor | None = None) -> Tensor:
        """Add one view's hits.

        Args:
            grid: int [P, 3] hit voxel per pixel; values: float [P, C]; weights: float [P] (> 0), default 1.
        Returns: grid int32 [U, 3] of the voxels the view touched, sorted by key.
        """
        if grid.dim() != 2 or grid.shape[1] != 3:
            raise ValueError(f"ViewAggregate.add: grid must be [P, 3], got {tuple(grid.shape)}")
        if values.shape != (grid.shape[0], self.channels):
            raise ValueError(f"ViewAggregate.add: values must be [{grid.shape[0]}, {self.channels}], "
                             f"got {tuple(values.shape)}")  # fmt: skip
        grid, values = grid.to(self.device), values.to(self.device)
        q = torch.ones(grid.shape[0], dtype=torch.float64, device=self.device) if weights is None else (
            weights.to(self.device, torch.float64))  # fmt: skip
        if q.shape != (grid.shape[0],) or bool((q <= 0).any()):
            raise ValueError("ViewAggregate.add: weights must be [P] and > 0")
        keys, inverse = torch.unique(voxel_keys(grid), return_inverse=True)
        u = keys.numel()
        vsum = torch.zeros(u, self.channels, dtype=torch.float64, device=self.device)
        vsum.index_add_(0, inverse, values.to(torch.float64) * q[:, None])
        vmax = torch.full((u, self.channels), float("-inf"), dtype=torch.float32, device=self.device)
        vmax.scatter_reduce_(0, inverse[:, None].expand(-1, self.channels), values.to(torch.float32), "amax")
        wsum = torch.zeros(u, dtype=torch.float64, device=self.device).index_add_(0, inverse, q)
        npix = torch.bincount(inverse, minlength=u)
        rows = self._index.find(keys)
        new = rows < 0
        if bool(new.any()):
            rows[new] = self._index.add(keys[new])
            n = self._index.n
            for b in (self._sum, self._max, self._weight, self._pixels):
                b.resize(n)
        s, mx, w = self._sum.data, self._max.data, self._weight.data
        s[rows] += vsum
        mx[rows] = torch.maximum(mx[rows], vmax)
        w[rows] += wsum
        self._pixels.data[rows] += npix
        first = torch.zeros(u, dtype=torch.int64, device=self.device).scatter_(
            0, inverse, torch.arange(grid.shape[0], device=self.device))  # a pixel of each touched voxel
        return grid[first].to(torch.int32)

    def _mean(self, rows: Tensor) -> Tensor:
        w = self._weight.data[rows]
        return self._sum.data[rows] / w.clamp_min(1e-300)[:, None]

    def query(self, grid: Tensor, fill_radius: int = 0) -> Tensor:
        """float32 [N, 2C + 1] per voxel of ``grid`` (int [N, 3]): mean, max, log(1 + pixels that hit
        it). A voxel no pixel hit gets, with ``fill_radius`` r > 0, the weighted mean and the max over
        the hit voxels within r (Chebyshev) of it, and 0 pixels; zeros when there are none either."""
        grid = grid.to(self.device)
        rows = self._index.find(voxel_keys(grid))
        out = torch.zeros(grid.shape[0], self.out_channels, dtype=torch.float32, device=self.device)
        seen = rows >= 0
        r = rows[seen]
        c = self.channels
        out[seen, :c] = self._mean(r).to(torch.float32)
        out[seen, c: 2 * c] = self._max.data[r]
        out[seen, 2 * c] = torch.log1p(self._pixels.data[r].to(torch.float32))
        if fill_radius > 0 and not bool(seen.all()):
            out[~seen] = self._neighbourhood(grid[~seen], fill_radius)
        return out

    def _neighbourhood(self, grid: Tensor, radius: int) -> Tensor:
        """float32 [M, 2C + 1]: weighted mean and max over the hit voxels within ``radius`` of each of
        ``grid`` [M, 3], pixel channel 0."""
        if len(self) == 0:
            return torch.zeros(grid.shape[0], self.out_channels, dtype=torch.float32, device=self.device)
        steps = torch.arange(-radius, radius + 1, device=self.device)
        offsets = torch.cartesian_prod(steps, steps, steps)  # [K, 3]
        rows = self._index.find(voxel_keys((grid[:, None, :].to(torch.int64) + offsets).reshape(-1, 3)))
        rows = rows.reshape(grid.shape[0], -1)
        have = rows >= 0
        safe = rows.clamp(min=0)
        c = self.channels
        out = torch.zeros(grid.shape[0], self.out_channels, dtype=torch.float32, device=self.device)
        wsum = (self._weight.data[safe] * have).sum(1)
        mean = (self._sum.data[safe] * have[..., None]).sum(1) / wsum.clamp_min(1e-300)[:, None]
        mx = torch.where(have[..., None], self._max.data[safe], torch.tensor(float("-inf"), device=self.device))
        any_hit = have.any(1)
        out[any_hit, :c] = mean[any_hit].to(torch.float32)
        out[any_hit, c: 2 * c] = mx.amax(1)[any_hit]
        return out
