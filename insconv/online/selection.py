"""Uncertainty-guided input selection and the camera frustum test (INS-Conv Sec. 3.4).

Each frame the reconstruction reports changed voxels (new ones and ones whose features
changed). INS-Conv feeds the network only with

- changed voxels whose *stored* uncertainty (the probability predicted the last time the
  voxel was updated) is at least ``theta``: a voxel already predicted confidently is dropped;
  a voxel never predicted (new, stored value NaN) is always kept;
- unchanged voxels in and around the current view frustum whose stored uncertainty exceeds
  ``theta``; they enter with their current features, i.e. a zero residual with respect to
  what the network last saw of them (a residual accumulated while the voxel was dropped is
  carried along, so no change is ever lost).

A voxel dropped this frame keeps its stale network input until it is selected again or the
next full refresh. Voxel centres follow the fixed grid of :mod:`insconv.data.recon.tsdf`:
``centre = grid * voxel_size + origin`` (metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from insconv.data.scene import check_intrinsic, check_pose
from insconv.online._keys import as_tensor

DEFAULT_THETA = 0.4
"""The paper's uncertainty threshold of the input selection."""


def _camera(intrinsic, pose) -> tuple[Tensor, Tensor]:
    """Checked float64 ``(K [3, 3], camera-to-world [4, 4])`` (see :func:`check_intrinsic` /
    :func:`check_pose`)."""
    k = as_tensor(intrinsic, "intrinsic", torch.float64).cpu().numpy()
    t = as_tensor(pose, "pose", torch.float64).cpu().numpy()
    return torch.from_numpy(check_intrinsic(k, "project")), torch.from_numpy(check_pose(t, "project"))


def voxel_centres(coords, voxel_size: float, origin=(0.0, 0.0, 0.0)) -> Tensor:
    """World positions float64 ``[N, 3]`` of grid voxels ``coords`` int ``[N, 4]`` or ``[N, 3]``."""
    c = as_tensor(coords, "coords")
    if c.dim() != 2 or c.shape[1] not in (3, 4):
        raise ValueError(f"coords must have shape [N, 4] or [N, 3], got {list(c.shape)}")
    if not float(voxel_size) > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    xyz = c[:, -3:].to(torch.float64)
    return xyz * float(voxel_size) + torch.as_tensor(np.asarray(origin, dtype=np.float64))


def project(points, intrinsic, pose) -> tuple[Tensor, Tensor]:
    """Pinhole projection of world points ``[N, 3]`` into a camera (OpenCV axes).

    Args:
        points: float ``[N, 3]`` world positions (metres).
        intrinsic: ``[3, 3]`` (or ``[4, 4]``) pinhole matrix.
        pose: ``[4, 4]`` camera-to-world.

    Returns:
        ``(uv [N, 2], z [N])`` float64: pixel coordinates (pixel centres at integers) and the
        depth along the optical axis; ``uv`` is meaningless where ``z <= 0``.
    """
    p = as_tensor(points, "points", torch.float64)
    if p.dim() != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape [N, 3], got {list(p.shape)}")
    k, t = _camera(intrinsic, pose)
    cam = (p - t[:3, 3]) @ t[:3, :3]  # R^T (p - c) for every row
    z = cam[:, 2]
    zs = torch.where(z > 1e-9, z, torch.ones_like(z))
    u = k[0, 0] * cam[:, 0] / zs + k[0, 1] * cam[:, 1] / zs + k[0, 2]
    v = k[1, 1] * cam[:, 1] / zs + k[1, 2]
    return torch.stack([u, v], dim=1), z


def frustum_mask(
    points,
    intrinsic,
    pose,
    width: int,
    height: int,
    depth_min: float = 0.1,
    depth_max: float = 4.0,
    pixel_margin: float = 0.0,
    depth_margin: float = 0.0,
) -> Tensor:
    """Which world points ``[N, 3]`` lie in the (optionally enlarged) view frustum.

    A point is inside when its depth is in ``[depth_min, depth_max + depth_margin]`` and its
    projection lies in the image enlarged by ``pixel_margin`` times its size on every side
    (``pixel_margin = 0.25`` widens a 640-pixel image by 160 pixels left and right).

    Returns:
        bool ``[N]``.
    """
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    if not 0 <= float(depth_min) < float(depth_max):
        raise ValueError(f"need 0 <= depth_min < depth_max, got {depth_min}, {depth_max}")
    if float(pixel_margin) < 0 or float(depth_margin) < 0:
        raise ValueError(f"margins must be >= 0, got {pixel_margin}, {depth_margin}")
    uv, z = project(points, intrinsic, pose)
    mu, mv = float(pixel_margin) * width, float(pixel_margin) * height
    return (
        (z >= max(float(depth_min), 1e-9))
        & (z <= float(depth_max) + float(depth_margin))
        & (uv[:, 0] >= -0.5 - mu)
        & (uv[:, 0] < width - 0.5 + mu)
        & (uv[:, 1] >= -0.5 - mv)
        & (uv[:, 1] < height - 0.5 + mv)
    )


@dataclass(frozen=True)
class Selection:
    """Network input of one frame, as rows of the current scene's ``N`` voxels.

    - ``rows`` int64 ``[M]`` sorted: the selected voxels.
    - ``added`` bool ``[M]``: selected for uncertainty only (not changed this frame).
    - ``num_changed``: changed voxels this frame; ``num_dropped``: those left out.
    """

    rows: Tensor
    added: Tensor
    num_changed: int
    num_dropped: int

    @property
    def num_selected(self) -> int:
        return int(self.rows.numel())

    @property
    def num_added(self) -> int:
        return int(self.added.sum())


def _bool_mask(x, n: int, name: str) -> Tensor:
    m = as_tensor(x, name)
    if m.dtype != torch.bool:
        if m.dtype.is_floating_point or m.dim() != 1:
            raise ValueError(f"{name} must be a bool [N] mask or int64 row indices")
        rows = m.to(torch.int64)
        if rows.numel() and (int(rows.min()) < 0 or int(rows.max()) >= n):
            raise ValueError(f"{name} row indices must lie in [0, {n})")
        out = torch.zeros(n, dtype=torch.bool)
        out[rows] = True
        return out
    if m.shape != (n,):
        raise ValueError(f"{name} must have shape [N={n}], got {list(m.shape)}")
    return m.cpu()


def select_inputs(changed, uncertainty, surround=None, theta: float = DEFAULT_THETA) -> Selection:
    """Uncertainty-guided selection among the ``N`` voxels of the current scene.

    Args:
        changed: bool ``[N]`` (or int row indices): new voxels and voxels whose features
            changed this frame.
        uncertainty: float ``[N]`` stored uncertainty probability per voxel, NaN where the
            voxel was never predicted (always selected when changed).
        surround: bool ``[N]`` (or rows): voxels in and around the current frustum that may
            be added when uncertain; None adds nothing.
        theta: threshold (paper: 0.4).

    Returns:
        :class:`Selection`: ``changed & ~(uncertainty < theta)`` plus
        ``surround & ~changed & (uncertainty > theta)``.
    """
    unc = as_tensor(uncertainty, "uncertainty")
    if not unc.dtype.is_floating_point or unc.dim() != 1:
        raise ValueError(f"uncertainty must be a float [N] tensor, got {unc.dtype} {list(unc.shape)}")
    unc = unc.cpu()
    n = unc.numel()
    if not 0.0 <= float(theta) <= 1.0:
        raise ValueError(f"theta must lie in [0, 1], got {theta}")
    ch = _bool_mask(changed, n, "changed")
    keep = ch & ~(unc < float(theta))
    if surround is not None:
        add = _bool_mask(surround, n, "surround") & ~ch & (unc > float(theta))
    else:
        add = torch.zeros(n, dtype=torch.bool)
    sel = keep | add
    rows = torch.nonzero(sel).squeeze(1)
    return Selection(rows, add[rows], int(ch.sum()), int((ch & ~keep).sum()))


def changed_only(changed, n: int) -> Selection:
    """The selection without uncertainty: every changed voxel ``[N]`` is input."""
    ch = _bool_mask(changed, n, "changed")
    rows = torch.nonzero(ch).squeeze(1)
    return Selection(rows, torch.zeros(rows.numel(), dtype=torch.bool), int(rows.numel()), 0)
