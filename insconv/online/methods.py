"""The online methods' input selections: one object per method picks a frame's network input.

:class:`~insconv.online.pipeline.OnlinePipeline` runs tsdf -> ``select`` -> network -> segment;
what differs between the methods of Table 4 is which voxels enter the network and how their
outputs are fused, and that is all here:

- :class:`WholeScene` (``full``): every voxel, every frame; no temporal fusion.
- :class:`Frustum` (``frustum``): the voxels in the current view frustum (+ the changed ones).
- :class:`TouchedBlocks` (``blocks``): every ``block_size``^3 block the frame touched, each
  block re-inferred on its own (blocks are independent batch items); labels are replaced.
- :class:`ChangeSet` (``ins``, ``ins_np``, ``exact``): the changed voxels for an incremental
  network, optionally filtered by uncertainty, optionally with a context ring.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from insconv.online.selection import Selection, changed_only, frustum_mask, select_inputs, voxel_centres
from insconv.online.voxels import VoxelScene, row_buffer
from insconv.sparse.coords import pack_grid

INCREMENTAL_METHODS = ("ins", "ins_np", "exact")
METHODS = ("full", "frustum", "blocks", *INCREMENTAL_METHODS)


@dataclass
class FrameView:
    """What a selection may look at in one frame.

    changed: int64 ``[M]`` scene rows new or changed this frame; frame_blocks: int ``[T, 3]``
    TSDF blocks the frame integrated into; uncertainty: float32 ``[N]`` stored uncertainty per
    scene row (NaN = never predicted); intrinsic ``[3, 3]``, pose ``[4, 4]`` camera-to-world;
    width, height: image pixels; depth_min, depth_max: the reconstruction's depth range (m);
    block_resolution: voxels per TSDF block edge.
    """

    changed: Tensor
    frame_blocks: np.ndarray
    uncertainty: np.ndarray
    intrinsic: np.ndarray
    pose: np.ndarray
    width: int
    height: int
    depth_min: float
    depth_max: float
    block_resolution: int


@dataclass
class NetworkInput:
    """Rows ``[M]`` of the scene fed to the network, their coords int32 ``[M, 4]`` and features
    ``[M, C]``; ``selection``: the uncertainty selection's counts (None for other methods)."""

    rows: Tensor
    coords: Tensor
    feats: Tensor
    selection: Selection | None = None


class InputSelection:
    """One method's input selection. Class attributes say how the pipeline treats its outputs:

    incremental: the network is an ``IncrementalNetwork`` fed with change sets.
    accumulates: outputs are fused into the per-voxel semantic state (False: each replaces the label).
    instance_majority: instance-majority labels apply (with ``force_majority``).
    instances_per_frame: the global instances are re-made from each frame's clusters.
    approximate: outputs may differ from a full forward, so drift is measured.
    coarse_lag: the coarse-lag schedule (``coarse_from`` / ``coarse_every``) applies.
    """

    incremental = False
    accumulates = True
    instance_majority = True
    instances_per_frame = False
    approximate = True
    coarse_lag = False

    def reset(self) -> None:
        """Start a new sequence."""

    def on_apply(self, grid: np.ndarray, is_new: np.ndarray) -> None:
        """The frame's change set was applied: ``grid`` int ``[M, 3]`` voxels, ``is_new`` bool ``[M]``."""

    def nbytes(self) -> int:
        """Bytes of the selection's own per-voxel state."""
        return 0

    def select(self, scene: VoxelScene, view: FrameView) -> NetworkInput:
        raise NotImplementedError

    @staticmethod
    def _of_rows(scene: VoxelScene, rows: Tensor, selection: Selection | None = None) -> NetworkInput:
        return NetworkInput(rows, scene.coords(rows), scene.features(rows), selection)


class WholeScene(InputSelection):
    """``full``: full forward of the whole current scene each frame, no temporal fusion."""

    accumulates = False
    instances_per_frame = True
    approximate = False

    def select(self, scene: VoxelScene, view: FrameView) -> NetworkInput:
        return self._of_rows(scene, torch.arange(len(scene)))


class Frustum(InputSelection):
    """``frustum``: standard sparse conv on the voxels inside the view frustum (the paper's
    "without INS-Conv" row); the changed voxels always enter."""

    def select(self, scene: VoxelScene, view: FrameView) -> NetworkInput:
        inside = frustum_mask(scene.centres, view.intrinsic, view.pose, view.width, view.height, view.depth_min,
                              view.depth_max)  # fmt: skip
        inside[view.changed] = True
        return self._of_rows(scene, torch.nonzero(inside).squeeze(1))


class TouchedBlocks(InputSelection):
    """``blocks``: map-based block re-inference; ``block_size``: block edge in voxels."""

    accumulates = False
    instance_majority = False

    def __init__(self, block_size: int) -> None:
        if block_size < 1:
            raise ValueError(f"block_size must be >= 1, got {block_size}")
        self.block_size = int(block_size)
        self.reset()

    def reset(self) -> None:
        self._block_keys = row_buffer((), torch.int64)  # block key of each scene row, in row order

    def _block_key(self, grid: np.ndarray) -> np.ndarray:
        return pack_grid(np.floor_divide(grid.astype(np.int64), self.block_size))

    def on_apply(self, grid: np.ndarray, is_new: np.ndarray) -> None:
        if len(grid):
            self._block_keys.append(torch.from_numpy(self._block_key(grid[is_new])))

    def nbytes(self) -> int:
        return self._block_keys.nbytes

    def _touched(self, frame_blocks: np.ndarray, resolution: int) -> np.ndarray:
        """Blocks (int64 ``[B, 3]``, unique) overlapped by TSDF blocks ``[T, 3]`` of ``resolution`` voxels."""
        lo = np.floor_divide(frame_blocks.astype(np.int64) * resolution, self.block_size)
        hi = np.floor_divide((frame_blocks.astype(np.int64) + 1) * resolution - 1, self.block_size)
        out = [lo]
        span = int((hi - lo).max(initial=0))
        for dx in range(span + 1):
            for dy in range(span + 1):
                for dz in range(span + 1):
                    if dx or dy or dz:
                        out.append(np.minimum(lo + np.array([dx, dy, dz]), hi))
        return np.unique(np.concatenate(out), axis=0)

    def select(self, scene: VoxelScene, view: FrameView) -> NetworkInput:
        tkeys = pack_grid(self._touched(view.frame_blocks, view.block_resolution))
        rows = torch.from_numpy(np.flatnonzero(np.isin(self._block_keys.data.numpy(), tkeys)))
        if view.changed.numel():
            rows = torch.unique(torch.cat([rows, view.changed]))
        grid = scene.grid[rows.numpy()].astype(np.int64)
        blk = np.floor_divide(grid, self.block_size)
        _, batch = np.unique(self._block_key(grid), return_inverse=True)
        local = grid - blk * self.block_size
        coords = torch.from_numpy(np.concatenate([batch.reshape(-1, 1), local], 1).astype(np.int32))
        return NetworkInput(rows, coords, scene.features(rows))


class ChangeSet(InputSelection):
    """``ins`` / ``ins_np`` / ``exact``: the frame's changed voxels for an incremental network.

    uncertainty: the paper's uncertainty-guided selection with threshold ``theta`` and the
    frustum enlarged by ``surround_pixel_margin`` (image fraction) / ``surround_depth_margin``
    (m) for the uncertain unchanged voxels (:func:`insconv.online.selection.select_inputs`).
    context_radius: ``ins`` / ``ins_np`` only: voxels within this many voxels (Chebyshev) of the
    input join it with their current features (0 = the paper's selection).
    """

    incremental = True

    def __init__(self, mode: str, uncertainty: bool, theta: float, surround_pixel_margin: float,
                 surround_depth_margin: float, context_radius: int) -> None:  # fmt: skip
        if mode not in INCREMENTAL_METHODS:
            raise ValueError(f"mode must be one of {INCREMENTAL_METHODS}, got {mode!r}")
        self.mode = mode
        self.uncertainty, self.theta = bool(uncertainty), float(theta)
        self.surround_pixel_margin, self.surround_depth_margin = surround_pixel_margin, surround_depth_margin
        # exact stays equal to a full forward every frame: no context ring, no coarse lag
        self.context_radius = 0 if mode == "exact" else int(context_radius)
        self.coarse_lag = mode != "exact"

    def select(self, scene: VoxelScene, view: FrameView) -> NetworkInput:
        n = len(scene)
        if self.uncertainty:
            unc = torch.from_numpy(view.uncertainty)
            cand = torch.nonzero(unc > self.theta).squeeze(1)
            surround = torch.zeros(n, dtype=torch.bool)
            if cand.numel():
                pts = voxel_centres(torch.from_numpy(scene.grid[cand.numpy()]), scene.voxel_size)
                surround[cand] = frustum_mask(
                    pts, view.intrinsic, view.pose, view.width, view.height, view.depth_min, view.depth_max,
                    self.surround_pixel_margin, self.surround_depth_margin,
                )  # fmt: skip
            sel = select_inputs(view.changed, unc, surround, self.theta)
        else:
            sel = changed_only(view.changed, n)
        rows = sel.rows
        if self.context_radius:
            rows = scene.neighbourhood(rows, self.context_radius)
        return self._of_rows(scene, rows, sel)


def build_selection(method: str, *, uncertainty: bool, theta: float, surround_pixel_margin: float,
                    surround_depth_margin: float, context_radius: int, block_size: int) -> InputSelection:  # fmt: skip
    """The input selection of ``method`` (one of :data:`METHODS`)."""
    if method == "full":
        return WholeScene()
    if method == "frustum":
        return Frustum()
    if method == "blocks":
        return TouchedBlocks(block_size)
    if method in INCREMENTAL_METHODS:
        return ChangeSet(method, uncertainty, theta, surround_pixel_margin, surround_depth_margin, context_radius)
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")
