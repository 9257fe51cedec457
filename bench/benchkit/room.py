"""The reference room of the engine and training benchmarks: 4.0 x 3.5 x 2.5 m, floor + 4 walls
+ 5 boxes, rotated 15 degrees about z, surfaces sampled on a 5 mm grid (voxelized at 2 cm by
default)."""

from __future__ import annotations

import math

import torch

from insconv.sparse import SparseTensor, voxelize

ROOM = (4.0, 3.5, 2.5)
VOXEL = 0.02
SAMPLE_STEP = 0.005
BOXES = (  # (x0, y0, x1, y1, height) in metres, room frame
    (0.3, 0.3, 1.5, 1.1, 0.75),
    (2.6, 0.2, 3.8, 0.8, 2.0),
    (1.8, 2.2, 3.0, 3.3, 0.45),
    (0.2, 2.0, 0.8, 3.3, 1.2),
    (1.6, 1.3, 2.2, 1.9, 1.0),
)


def _rect(origin, u, v, step: float) -> torch.Tensor:
    o, u, v = (torch.tensor(t, dtype=torch.float64) for t in (origin, u, v))
    nu = max(1, math.ceil(float(u.norm()) / step))
    nv = max(1, math.ceil(float(v.norm()) / step))
    a = torch.arange(nu + 1, dtype=torch.float64) / nu
    b = torch.arange(nv + 1, dtype=torch.float64) / nv
    ga, gb = torch.meshgrid(a, b, indexing="ij")
    return o + ga.reshape(-1, 1) * u + gb.reshape(-1, 1) * v


def room_points(step: float = SAMPLE_STEP, angle_deg: float = 15.0) -> torch.Tensor:
    """Surface samples ``[P, 3]`` (metres) of the reference room."""
    lx, ly, lz = ROOM
    rects = [
        ((0, 0, 0), (lx, 0, 0), (0, ly, 0)),  # floor
        ((0, 0, 0), (lx, 0, 0), (0, 0, lz)),
        ((0, ly, 0), (lx, 0, 0), (0, 0, lz)),
        ((0, 0, 0), (0, ly, 0), (0, 0, lz)),
        ((lx, 0, 0), (0, ly, 0), (0, 0, lz)),
    ]
    for x0, y0, x1, y1, h in BOXES:  # top and four sides (the bottom lies on the floor)
        dx, dy = x1 - x0, y1 - y0
        rects += [
            ((x0, y0, h), (dx, 0, 0), (0, dy, 0)),
            ((x0, y0, 0), (dx, 0, 0), (0, 0, h)),
            ((x0, y1, 0), (dx, 0, 0), (0, 0, h)),
            ((x0, y0, 0), (0, dy, 0), (0, 0, h)),
            ((x1, y0, 0), (0, dy, 0), (0, 0, h)),
        ]
    pts = torch.cat([_rect(o, u, v, step) for o, u, v in rects])
    th = math.radians(angle_deg)
    rot = torch.tensor(
        [[math.cos(th), -math.sin(th), 0.0], [math.sin(th), math.cos(th), 0.0], [0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )
    centre = torch.tensor([lx / 2, ly / 2, 0.0], dtype=torch.float64)
    return ((pts - centre) @ rot.T + centre).to(torch.float32)


def room_tensor(channels: int = 1, seed: int = 0, voxel: float = VOXEL) -> tuple[SparseTensor, int]:
    pts = room_points()
    t, _ = voxelize(pts, torch.zeros(pts.shape[0], 1), voxel)
    g = torch.Generator().manual_seed(seed)
    return t.replace(torch.randn(len(t), channels, generator=g)), pts.shape[0]
