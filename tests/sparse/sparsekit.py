"""Helpers for the sparse engine tests: random sparse grids and dense reference convolutions.

Every reference scatters the sparse features into a dense ``[B, C, X, Y, Z]`` grid, runs
``torch.nn.functional.conv3d`` / ``conv_transpose3d`` and reads the result back at the
sites of interest, so gradients flow through the reference with plain dense autograd.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])  # the device-agnostic tests run on each


def random_coords(
    n: int, extent: int, batch: int = 1, low: int = 0, device="cpu", generator=None
) -> torch.Tensor:
    """Up to ``n`` unique random sites ``[M, 4]`` int32 in ``[low, low + extent)^3``, sorted."""
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    b = torch.randint(0, batch, (n, 1), generator=g)
    xyz = torch.randint(low, low + extent, (n, 3), generator=g)
    return torch.unique(torch.cat([b, xyz], dim=1), dim=0).to(torch.int32).to(device)


def surface_coords(size: int = 24, batch: int = 1, device="cpu") -> torch.Tensor:
    """Sites of a few tilted planes (surface-like neighbourhoods, as in real scans)."""
    u = torch.arange(size)
    gu, gv = torch.meshgrid(u, u, indexing="ij")
    gu, gv = gu.reshape(-1), gv.reshape(-1)
    planes = [
        torch.stack([gu, gv, torch.zeros_like(gu)], 1),  # floor
        torch.stack([gu, torch.zeros_like(gu), gv], 1),  # wall
        torch.stack([gu, gv, (gu + gv) // 3 + 2], 1),  # tilted
        torch.stack([(gv * 2) // 5 + 4, gu, gv], 1),  # tilted wall
    ]
    xyz = torch.cat(planes)
    rows = [torch.cat([torch.full((xyz.shape[0], 1), b), xyz], 1) for b in range(batch)]
    return torch.unique(torch.cat(rows), dim=0).to(torch.int32).to(device)


def _grid(coords: torch.Tensor, even: bool = False):
    """Shift making coordinates non-negative (even shift keeps stride-2 parity)."""
    lo = coords[:, 1:].to(torch.int64).min(dim=0).values
    if even:
        lo = lo - (lo % 2)
    rel = coords[:, 1:].to(torch.int64) - lo
    size = (rel.max(dim=0).values + 1).tolist()
    return lo, rel, size


def scatter_dense(coords, rel, feats, batch: int, size) -> torch.Tensor:
    dense = torch.zeros(batch, feats.shape[1], *size, dtype=feats.dtype, device=feats.device)
    b = coords[:, 0].long()
    dense[b, :, rel[:, 0], rel[:, 1], rel[:, 2]] = feats
    return dense


def dense_subm(coords, feats, weight, kernel_size=3, dilation=1, out_coords=None):
    """Reference submanifold conv: outputs at ``out_coords`` (default ``coords``)."""
    out_coords = coords if out_coords is None else out_coords
    batch = int(coords[:, 0].max()) + 1
    lo, rel, size = _grid(coords)
    x = scatter_dense(coords, rel, feats, batch, size)
    k, cin, cout = kernel_size, weight.shape[1], weight.shape[2]
    w = weight.reshape(k, k, k, cin, cout).permute(4, 3, 0, 1, 2)
    y = F.conv3d(x, w, padding=dilation * (k // 2), dilation=dilation)
    r = out_coords[:, 1:].to(torch.int64) - lo
    return y[out_coords[:, 0].long(), :, r[:, 0], r[:, 1], r[:, 2]]


def parents_of(coords: torch.Tensor) -> torch.Tensor:
    """Sorted unique ``floor(x / 2)`` cells (independent of the engine's implementation)."""
    p = coords.to(torch.int64).clone()
    p[:, 1:] = torch.floor(p[:, 1:].double() / 2).to(torch.int64)
    return torch.unique(p, dim=0).to(torch.int32)


def dense_down(coords, feats, weight, out_coords=None):
    """Reference stride-2 kernel-2 conv evaluated at ``out_coords`` (default: all parents)."""
    out_coords = parents_of(coords).to(coords.device) if out_coords is None else out_coords
    batch = int(coords[:, 0].max()) + 1
    lo, rel, size = _grid(coords, even=True)
    size = [s + (s % 2) for s in size]
    x = scatter_dense(coords, rel, feats, batch, size)
    cin, cout = weight.shape[1], weight.shape[2]
    w = weight.reshape(2, 2, 2, cin, cout).permute(4, 3, 0, 1, 2)
    y = F.conv3d(x, w, stride=2)
    r = out_coords[:, 1:].to(torch.int64) - lo // 2
    return y[out_coords[:, 0].long(), :, r[:, 0], r[:, 1], r[:, 2]]


def dense_up(coarse_coords, coarse_feats, weight, fine_coords):
    """Reference transposed stride-2 kernel-2 conv evaluated at ``fine_coords``."""
    batch = int(fine_coords[:, 0].max()) + 1
    lo, _, _ = _grid(fine_coords, even=True)
    rel = coarse_coords[:, 1:].to(torch.int64) - lo // 2
    size = (rel.max(dim=0).values + 1).tolist()
    x = scatter_dense(coarse_coords, rel, coarse_feats, batch, size)
    cin, cout = weight.shape[1], weight.shape[2]
    w = weight.reshape(2, 2, 2, cin, cout).permute(3, 4, 0, 1, 2)
    y = F.conv_transpose3d(x, w, stride=2)
    r = fine_coords[:, 1:].to(torch.int64) - lo
    return y[fine_coords[:, 0].long(), :, r[:, 0], r[:, 1], r[:, 2]]
