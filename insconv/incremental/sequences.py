"""Growing-scene sequences for validating and benchmarking incremental inference.

Until the data package's reconstructed sequences exist these give per-frame change sets:

- :func:`room_sequence`: a procedural room (floor, walls, box furniture) observed by a
  camera that turns and moves; each observed voxel's colour is a running average of noisy
  observations, and a frame's change set is its newly observed voxels plus the voxels whose
  colour estimate moved by more than ``threshold`` (the residual extraction of Sec. 3.4).
- :func:`growth_sequence`: growing subsets of any scene (revealed along a sweep direction,
  so new voxels appear next to old ones) plus random feature changes of old voxels.

A :class:`Sequence` is ``frames[0]`` = the initial scene (for ``reset``) and then the change
sets (coords + new full features) for ``step``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from insconv.sparse.coords import pack_grid, pack_keys, unpack_keys


@dataclass
class FrameInput:
    """The network input of one frame: coords int32 ``[K, 4]`` of its new and changed voxels,
    their new full features ``[K, C]``, and how many of them are new (``num_new``)."""

    coords: Tensor
    feats: Tensor
    num_new: int


@dataclass
class Sequence:
    name: str
    frames: list[FrameInput]

    def __len__(self) -> int:
        return len(self.frames)


@dataclass
class RoomScene:
    """Voxelised room surfaces: coords int32 ``[N, 4]``, colour ``[N, 3]`` in [0, 1],
    normal ``[N, 3]``, centre ``[N, 3]`` (metres), voxel_size (metres)."""

    coords: Tensor
    colour: Tensor
    normal: Tensor
    centre: Tensor
    voxel_size: float


def _rect(axis: int, at: float, lo: tuple[float, float], hi: tuple[float, float], vs: float) -> Tensor:
    """Voxel indices ``[M, 3]`` of an axis-aligned rectangle at ``axis = at``."""
    a, b = [d for d in range(3) if d != axis]
    ia = torch.arange(math.floor(lo[0] / vs), math.floor(hi[0] / vs) + 1)
    ib = torch.arange(math.floor(lo[1] / vs), math.floor(hi[1] / vs) + 1)
    ga, gb = torch.meshgrid(ia, ib, indexing="ij")
    out = torch.empty(ga.numel(), 3, dtype=torch.int64)
    out[:, axis] = math.floor(at / vs)
    out[:, a] = ga.flatten()
    out[:, b] = gb.flatten()
    return out


def room_scene(voxel_size: float = 0.05, seed: int = 0, size: tuple[float, float, float] = (6.0, 5.0, 2.8),
               num_objects: int = 6) -> RoomScene:
    """A box room with ``num_objects`` box furniture pieces, voxelised at ``voxel_size``."""
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    g = torch.Generator().manual_seed(seed)
    w, d, h = size
    parts: list[tuple[Tensor, list[float], list[float]]] = []

    def add(axis, at, lo, hi, normal, colour):
        parts.append((_rect(axis, at, lo, hi, voxel_size), normal, colour))

    def rand_colour():
        return torch.rand(3, generator=g).tolist()

    add(2, 0.0, (0.0, 0.0), (w, d), [0, 0, 1], [0.55, 0.45, 0.35])
    add(0, 0.0, (0.0, 0.0), (d, h), [1, 0, 0], [0.85, 0.85, 0.8])
    add(0, w, (0.0, 0.0), (d, h), [-1, 0, 0], [0.8, 0.85, 0.85])
    add(1, 0.0, (0.0, 0.0), (w, h), [0, 1, 0], [0.85, 0.8, 0.85])
    add(1, d, (0.0, 0.0), (w, h), [0, -1, 0], [0.8, 0.8, 0.75])
    for _ in range(num_objects):
        sx, sy = (0.4 + 1.2 * torch.rand(2, generator=g)).tolist()
        sz = (0.4 + 1.4 * torch.rand(1, generator=g)).item()
        x0 = (0.1 + (w - sx - 0.2) * torch.rand(1, generator=g)).item()
        y0 = (0.1 + (d - sy - 0.2) * torch.rand(1, generator=g)).item()
        col = rand_colour()
        add(2, sz, (x0, y0), (x0 + sx, y0 + sy), [0, 0, 1], col)
        add(0, x0, (y0, 0.0), (y0 + sy, sz), [-1, 0, 0], col)
        add(0, x0 + sx, (y0, 0.0), (y0 + sy, sz), [1, 0, 0], col)
        add(1, y0, (x0, 0.0), (x0 + sx, sz), [0, -1, 0], col)
        add(1, y0 + sy, (x0, 0.0), (x0 + sx, sz), [0, 1, 0], col)
    idx = torch.cat([p[0] for p in parts])
    normal = torch.cat([torch.tensor(p[1], dtype=torch.float32).expand(p[0].shape[0], 3) for p in parts])
    base = torch.cat([torch.tensor(p[2], dtype=torch.float32).expand(p[0].shape[0], 3) for p in parts])
    coords = torch.cat([torch.zeros(idx.shape[0], 1, dtype=torch.int64), idx], 1)
    keys, inverse = torch.unique(pack_keys(coords), return_inverse=True)
    first = torch.full((keys.numel(),), idx.shape[0], dtype=torch.int64).scatter_reduce(
        0, inverse, torch.arange(idx.shape[0]), reduce="amin")
    coords = unpack_keys(keys)
    centre = (coords[:, 1:].to(torch.float32) + 0.5) * voxel_size
    texture = 0.08 * torch.sin(centre * (2 * math.pi / 0.6)).sum(dim=1, keepdim=True)
    colour = (base[first] + texture + 0.04 * torch.randn(keys.numel(), 3, generator=g)).clamp(0, 1)
    return RoomScene(coords, colour, normal[first], centre, voxel_size)


def room_features(colour: Tensor, normal: Tensor, centre: Tensor, channels: int) -> Tensor:
    """Network input ``[N, channels]``: colour in [-1, 1], then normal, height, ones."""
    cols = [colour * 2 - 1, normal, centre[:, 2:3] / 3.0]
    feats = torch.cat(cols, dim=1)
    if channels > feats.shape[1]:
        feats = torch.cat([feats, torch.ones(feats.shape[0], channels - feats.shape[1])], dim=1)
    return feats[:, :channels].contiguous()


def room_sequence(voxel_size: float = 0.05, num_frames: int = 20, seed: int = 0, channels: int = 3,
                  fov_deg: float = 60.0, yaw_step_deg: float = 5.0, start_span_deg: float = 90.0,
                  noise: float = 0.03, threshold: float = 0.03, max_range: float = 8.0,
                  scene: RoomScene | None = None) -> Sequence:
    """Camera sweep through :func:`room_scene` (``num_frames`` frames including frame 0).

    The camera turns by ``yaw_step_deg`` per frame on a 0.5 m circle around the room centre
    at 1.4 m height. Frame 0 integrates the poses of the first ``start_span_deg``.
    """
    sc = scene if scene is not None else room_scene(voxel_size, seed)
    g = torch.Generator().manual_seed(seed + 7919)
    n = sc.coords.shape[0]
    room = sc.centre.max(dim=0).values
    est = torch.zeros(n, 3)
    count = torch.zeros(n, dtype=torch.int64)
    half_h, half_v = math.radians(fov_deg) / 2, math.radians(fov_deg * 0.75) / 2

    def observe(yaw: float) -> tuple[Tensor, Tensor]:
        cam = torch.tensor([room[0] / 2 + 0.5 * math.cos(yaw / 2), room[1] / 2 + 0.5 * math.sin(yaw / 2), 1.4])
        v = sc.centre - cam
        dist = v.norm(dim=1)
        az = torch.atan2(v[:, 1], v[:, 0]) - yaw
        az = torch.atan2(torch.sin(az), torch.cos(az))
        el = torch.asin((v[:, 2] / dist.clamp(min=1e-6)).clamp(-1, 1))
        vis = (az.abs() <= half_h) & (el.abs() <= half_v) & (dist <= max_range) & (dist > 0.2)
        idx = vis.nonzero(as_tuple=True)[0]
        obs = (sc.colour[idx] + noise * torch.randn(idx.numel(), 3, generator=g)).clamp(0, 1)
        prev = est[idx].clone()
        c = count[idx]
        est[idx] = torch.where((c == 0)[:, None], obs, prev + (obs - prev) / (c + 1)[:, None].to(obs.dtype))
        count[idx] = c + 1
        changed = (c == 0) | ((est[idx] - prev).abs().max(dim=1).values > threshold)
        return idx[changed], c[changed] == 0

    def frame(idx: Tensor, new: Tensor) -> FrameInput:
        feats = room_features(est[idx], sc.normal[idx], sc.centre[idx], channels)
        return FrameInput(sc.coords[idx].clone(), feats, int(new.sum()))

    steps = max(1, int(round(start_span_deg / yaw_step_deg)))
    for i in range(steps + 1):
        observe(math.radians(i * yaw_step_deg))
    seen = (count > 0).nonzero(as_tuple=True)[0]
    frames = [frame(seen, torch.ones(seen.numel(), dtype=torch.bool))]
    for t in range(1, num_frames):
        idx, new = observe(math.radians(start_span_deg + t * yaw_step_deg))
        frames.append(frame(idx, new))
    return Sequence(f"room(vs={voxel_size},seed={seed})", frames)


def random_scene(size: int = 12, num_rects: int = 6, seed: int = 0, channels: int = 3,
                 scatter: float = 0.02) -> tuple[Tensor, Tensor]:
    """Small surface-like scene: ``num_rects`` random axis-aligned rectangles in a ``size^3``
    grid plus a ``scatter`` fraction of isolated voxels. Returns coords int32 ``[N, 4]``
    (shuffled) and feats ``[N, channels]``."""
    g = torch.Generator().manual_seed(seed)
    parts = []
    for _ in range(num_rects):
        axis = int(torch.randint(0, 3, (1,), generator=g))
        at = int(torch.randint(0, size, (1,), generator=g))
        lo = torch.randint(0, size // 2, (2,), generator=g)
        hi = lo + torch.randint(2, size // 2 + 1, (2,), generator=g)
        parts.append(_rect(axis, at + 0.5, (lo[0] + 0.5, lo[1] + 0.5), (hi[0] - 0.5, hi[1] - 0.5), 1.0))
    k = max(1, int(scatter * size**3))
    parts.append(torch.randint(0, size, (k, 3), generator=g))
    idx = torch.cat(parts)
    coords = torch.cat([torch.zeros(idx.shape[0], 1, dtype=torch.int64), idx], 1)
    coords = unpack_keys(torch.unique(pack_keys(coords)))
    coords = coords[torch.randperm(coords.shape[0], generator=g)]
    feats = torch.randn(coords.shape[0], channels, generator=g)
    return coords, feats


def growth_sequence(coords: Tensor, feats: Tensor, num_frames: int = 20, seed: int = 0,
                    initial: float = 0.3, change_frac: float = 0.05, change_scale: float = 0.3,
                    name: str = "growth", change: str = "random", patch_radius: float = 3.0) -> Sequence:
    """Reveal ``coords [N, 4]`` / ``feats [N, C]`` along a random sweep direction in
    ``num_frames`` frames (frame 0 holds the first ``initial`` fraction; ``initial=1`` gives
    no growth) and change features of old voxels in every later frame; the change set holds
    both, with their new features.

    change ``"random"``: ``change_frac`` of the old voxels, each by ``change_scale * N(0, 1)``;
    ``"patch"``: every old voxel within ``patch_radius`` voxels of a random old voxel, all by
    one shared offset ``change_scale * N(0, 1)`` (a spatially coherent change such as a
    re-lit surface).
    """
    if change not in ("random", "patch"):
        raise ValueError(f"change must be 'random' or 'patch', got {change!r}")
    g = torch.Generator().manual_seed(seed)
    n = coords.shape[0]
    direction = torch.randn(3, generator=g)
    proj = coords[:, 1:].to(torch.float32) @ direction + 0.5 * torch.randn(n, generator=g)
    order = torch.argsort(proj)
    coords, cur = coords[order], feats[order].clone()
    n0 = min(n, max(1, int(initial * n)))
    bounds = torch.linspace(n0, n, num_frames).round().to(torch.int64).tolist()
    frames = [FrameInput(coords[:n0].clone(), cur[:n0].clone(), n0)]
    pos = coords[:, 1:].to(torch.float32)
    for t in range(1, num_frames):
        lo, hi = bounds[t - 1], bounds[t]
        if change == "random":
            k = max(1, int(change_frac * lo))
            changed = torch.randperm(lo, generator=g)[:k]
            cur[changed] += change_scale * torch.randn(k, cur.shape[1], generator=g, dtype=cur.dtype)
        else:
            centre = pos[int(torch.randint(0, lo, (1,), generator=g))]
            changed = ((pos[:lo] - centre).norm(dim=1) <= patch_radius).nonzero(as_tuple=True)[0]
            cur[changed] += change_scale * torch.randn(cur.shape[1], generator=g, dtype=cur.dtype)
        idx = torch.cat([torch.arange(lo, hi), changed])
        frames.append(FrameInput(coords[idx].clone(), cur[idx].clone(), hi - lo))
    return Sequence(name, frames)


def reconstructed_sequence(voxel_size: float = 0.05, num_frames: int = 30, room_seed: int = 0,
                           room_type: str | None = "living_room", width: int = 160, height: int = 120,
                           features: tuple[str, ...] = ("color",), frame_step: int = 1,
                           start_frames: int = 1, image2d=None) -> Sequence:  # fmt: skip
    """A synthetic furnished room (:mod:`insconv.data.synth.rooms`) scanned along a handheld
    trajectory, rendered and integrated by the TSDF reconstructor of :mod:`insconv.data`:
    each frame's change set (new surface voxels + voxels whose colour / tsdf changed) becomes
    a :class:`FrameInput` with the online input features ``features`` (``color``, ``tsdf``,
    ``image2d``: the aggregate of the 2D network ``image2d``'s class probabilities, an
    :class:`~insconv.image.scene_features.ImageFeatures`, over the rendered frames so far, read at
    the change set's voxels; a voxel outside the change sets keeps its earlier features).

    The trajectory has ``(num_frames + start_frames - 1) * frame_step`` poses; every
    ``frame_step`` integrations close a frame (their change sets merged, latest features
    win). Frame 0 is the reconstruction after the first ``start_frames * frame_step``
    integrations. Needs open3d (imported here only).
    """
    # the room generator, renderer, TSDF and feature builder only for this builder (the
    # runtime's import stays light)
    from insconv.data.recon.tsdf import ReconstructionConfig, TSDFReconstructor
    from insconv.data.synth.render import RoomRenderer
    from insconv.data.synth.rooms import generate_room
    from insconv.data.synth.trajectory import generate_trajectory
    from insconv.data.train.groups import change_set_channels, change_set_features

    if ("image2d" in features) != (image2d is not None):
        raise ValueError(f"features {list(features)}: the 'image2d' input needs its 2D network (image2d) and back")
    room = generate_room(room_seed, room_type)
    total = (num_frames + max(0, start_frames - 1)) * frame_step
    traj = generate_trajectory(room, total, room_seed, width, height)
    renderer = RoomRenderer(room, traj.intrinsic, traj.width, traj.height)
    rc = ReconstructionConfig(voxel_size=voxel_size)
    rec = TSDFReconstructor(rc)
    views = None if image2d is None else image2d.views(voxel_size, rc.depth_min, rc.depth_max)
    frames: list[FrameInput] = []
    pending: list = []

    def close() -> None:
        grid = np.concatenate([cs.grid for cs in pending])
        col = np.concatenate([cs.colors for cs in pending])
        tsdf = np.concatenate([cs.tsdf for cs in pending])
        new = np.concatenate([cs.is_new for cs in pending])
        keys = pack_grid(grid)
        _, last = np.unique(keys[::-1], return_index=True)  # the latest entry of each voxel
        last = keys.shape[0] - 1 - last
        _, inverse = np.unique(keys, return_inverse=True)
        is_new = np.zeros(last.shape[0], dtype=bool)
        np.logical_or.at(is_new, inverse, new)
        coords = torch.cat([torch.zeros(last.shape[0], 1, dtype=torch.int32),
                            torch.from_numpy(grid[last].astype(np.int32))], dim=1)
        image = None if views is None else views.query(coords[:, 1:])
        feats = change_set_features(features, col[last], tsdf[last], image)
        frames.append(FrameInput(coords, feats, int(is_new.sum())))
        pending.clear()

    first = start_frames * frame_step
    for i, pose in enumerate(traj.poses):
        fr = renderer.render(pose, index=i)
        cs = rec.integrate(fr.depth, fr.color, traj.intrinsic, pose)
        if views is not None and i % image2d.frame_step == 0:
            views.add([fr.color], [fr.depth], [pose], traj.intrinsic)
        if len(cs):
            pending.append(cs)
        if i + 1 >= first and (i + 1 - first) % frame_step == 0:
            if pending:
                close()
            else:
                frames.append(FrameInput(torch.zeros(0, 4, dtype=torch.int32),
                                         torch.zeros(0, change_set_channels(features)), 0))
    return Sequence(f"reconstructed({room.name},vs={voxel_size})", frames)
