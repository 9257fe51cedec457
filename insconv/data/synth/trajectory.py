"""Handheld-scan-like camera trajectories inside a `RoomMesh`.

The walkable free space is rasterised from the mesh itself (floor faces minus everything
standing between 0.1 and 2.0 m, inflated by a body radius). Waypoints spread over the free
space (farthest-point sampling at a comfortable clearance) are ordered into a short tour,
joined by shortest paths through free space, smoothed and re-sampled with a smoothly varying
walking speed. The camera looks sideways at the nearer walls / furniture, with slow yaw sway,
a pitch aimed at a drifting height on the first obstacle ahead, and a small roll, at a
smoothly varying height in 1.2-1.8 m. Poses are camera-to-world 4x4 float64 in the
OpenCV convention (x right, y down, z forward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.ndimage import gaussian_filter1d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from insconv.data.labels import class_index
from insconv.data.synth.mesh import RoomMesh

SCANNET_FX = 577.870605
SCANNET_FY = 577.870605
SCANNET_SIZE = (640, 480)


def scannet_intrinsic(width: int = 640, height: int = 480) -> np.ndarray:
    """ScanNet-like [3,3] float64 depth intrinsics scaled to width x height.

    At 640x480: fx = fy = 577.87, cx = 319.5, cy = 239.5 (pixel centres at integers).
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"scannet_intrinsic: image size must be positive, got {width}x{height}")
    sx, sy = width / SCANNET_SIZE[0], height / SCANNET_SIZE[1]
    return np.array(
        [[SCANNET_FX * sx, 0.0, (width - 1) / 2.0], [0.0, SCANNET_FY * sy, (height - 1) / 2.0], [0.0, 0.0, 1.0]]
    )


@dataclass
class Trajectory:
    """poses [N,4,4] float64 camera-to-world (OpenCV); intrinsic [3,3]; image width x height."""

    poses: np.ndarray
    intrinsic: np.ndarray
    width: int
    height: int


def look_pose(position: np.ndarray, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world [4,4] at ``position`` looking along yaw (about +z from +x) and pitch
    (up positive), rolled by ``roll`` about the viewing axis; radians, OpenCV axes."""
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    if roll:
        cr, sr = math.cos(roll), math.sin(roll)
        r, d = cr * r + sr * d, -sr * r + cr * d
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = r, d, f, position
    return pose


def _sample_surface(room: RoomMesh, mask: np.ndarray, density: float, rng: np.random.Generator) -> np.ndarray:
    """Points [N,3] on the faces selected by ``mask``, ~density per m^2 (>= 1 per face)."""
    tri = room.vertices[room.faces[mask]].astype(np.float64)
    if len(tri) == 0:
        return np.zeros((0, 3))
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = np.maximum(1, np.ceil(area * density)).astype(np.int64)
    idx = np.repeat(np.arange(len(tri)), n)
    a, b = rng.random(len(idx)), rng.random(len(idx))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = tri[idx]
    return t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])


def free_space(room: RoomMesh, cell: float = 0.05, body_radius: float = 0.25):
    """Rasterised walkable space on a grid of ``cell`` m, indexed [i, j] = (x, y).

    Returns (free bool [X,Y], floor bool [X,Y], origin xy [2] of cell (0, 0), cell,
    clearance float [X,Y] = distance in m to the nearest blocked cell). floor: cells under
    floor faces; blocked: not floor, or any wall / object surface between 0.1 and 2.0 m;
    free: clearance > ``body_radius``.
    """
    rng = np.random.default_rng(0)
    floor_id = class_index("floor")
    sem = room.face_semantic
    fmask = sem == floor_id
    if not fmask.any():
        raise ValueError(f"room {room.name!r}: no floor faces (semantic == floor), cannot plan a trajectory")
    dens = 4.0 / cell**2
    fp = _sample_surface(room, fmask, dens, rng)
    omask = (~fmask) & (sem != -100)
    tri_z = room.vertices[room.faces][:, :, 2]
    omask &= (tri_z.max(1) > 0.1) & (tri_z.min(1) < 2.0)
    op = _sample_surface(room, omask, dens, rng)
    op = op[(op[:, 2] > 0.1) & (op[:, 2] < 2.0)]
    lo = fp[:, :2].min(0) - 2 * cell
    hi = fp[:, :2].max(0) + 2 * cell
    shape = tuple(np.ceil((hi - lo) / cell).astype(int) + 1)
    floor = np.zeros(shape, dtype=bool)
    ij = np.floor((fp[:, :2] - lo) / cell).astype(int)
    floor[ij[:, 0], ij[:, 1]] = True
    floor = ndimage.binary_closing(floor, iterations=2) | floor
    occ = np.zeros(shape, dtype=bool)
    if len(op):
        ij = np.floor((op[:, :2] - lo) / cell).astype(int)
        ok = (ij >= 0).all(1) & (ij[:, 0] < shape[0]) & (ij[:, 1] < shape[1])
        occ[ij[ok, 0], ij[ok, 1]] = True
    blocked = occ | ~floor
    dist = ndimage.distance_transform_edt(~blocked) * cell
    return dist > body_radius, floor, lo, cell, dist


def _smooth(pts: np.ndarray, sigma: float, closed: bool = True) -> np.ndarray:
    """Gaussian smoothing of a polyline [N,D] along N (sigma in samples; closed = periodic)."""
    if sigma <= 0:
        return pts
    return gaussian_filter1d(pts, sigma, axis=0, mode="wrap" if closed else "nearest")


def _resample_closed(pts: np.ndarray, step: float) -> np.ndarray:
    closed = np.vstack([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(8, int(s[-1] / step))
    q = np.linspace(0, s[-1], n, endpoint=False)
    return np.stack([np.interp(q, s, closed[:, d]) for d in range(pts.shape[1])], 1)


def _smooth_noise(rng: np.random.Generator, t: np.ndarray, n_terms: int = 3, max_freq: float = 3.0) -> np.ndarray:
    """A smooth zero-mean periodic signal in [-1, 1] over t in [0, 1)."""
    out = np.zeros_like(t)
    tot = 0.0
    for _ in range(n_terms):
        f = int(rng.integers(1, int(max_freq) + 1))
        a = rng.uniform(0.4, 1.0)
        out += a * np.sin(2 * math.pi * f * t + rng.uniform(0, 2 * math.pi))
        tot += a
    return out / tot


def generate_trajectory(
    room: RoomMesh,
    num_frames: int = 300,
    seed: int = 0,
    width: int = 640,
    height: int = 480,
    *,
    height_range: tuple[float, float] = (1.2, 1.8),
    pitch_deg: tuple[float, float] = (-50.0, 0.0),
    target_height: tuple[float, float] = (0.3, 1.2),
    sway_deg: float = 40.0,
    roll_deg: float = 3.0,
    loops: float = 1.0,
    wall_distance: float | None = None,
) -> Trajectory:
    """A smooth handheld-scan trajectory of ``num_frames`` poses walking around ``room``.

    Args:
        num_frames: number of poses (>= 2; a few hundred to ~1500 is typical).
        seed: seeds waypoints, pace, height, sway.
        width, height: image size the intrinsics are scaled to (`scannet_intrinsic`).
        height_range: camera height range in metres.
        pitch_deg: pitch limits in degrees (negative = looking down).
        target_height: the camera looks at the first wall / object along its heading at a
            height drifting smoothly within this range (m); this sets the pitch.
        sway_deg: amplitude of the slow yaw sway around the sideways viewing direction.
        roll_deg: amplitude of the roll.
        loops: number of times the loop is walked (fractions allowed: the walk then ends
            part way round).
        wall_distance: preferred clearance of the path from walls / furniture (m); None picks
            half the largest clearance, within 0.6-1.6 m.
    """
    if int(num_frames) < 2:
        raise ValueError(f"generate_trajectory: argument 'num_frames' must be >= 2, got {num_frames}")
    lo_h, hi_h = height_range
    if not (0 < lo_h <= hi_h):
        raise ValueError(f"generate_trajectory: argument 'height_range' must be 0 < lo <= hi, got {height_range}")
    if loops <= 0:
        raise ValueError(f"generate_trajectory: argument 'loops' must be > 0, got {loops}")
    rng = np.random.default_rng([int(seed), 11])
    free, floor, origin, cell, dist = free_space(room)
    path = _plan_loop(free, dist, cell, rng, wall_distance)  # [M,2] grid units
    path_xy = origin + (path + 0.5) * cell
    # smooth the loop, keeping it in free space (reduce smoothing where it cuts corners)
    dense = _resample_closed(path_xy, 0.05)
    for sigma_m in (0.6, 0.4, 0.25, 0.12, 0.0):
        sm = _smooth(dense, sigma_m / 0.05)
        ij = np.floor((sm - origin) / cell).astype(int)
        ij = np.clip(ij, 0, np.array(free.shape) - 1)
        if dist[ij[:, 0], ij[:, 1]].min() > 0.15 or sigma_m == 0.0:
            break
    step = 0.02
    loop = _resample_closed(sm, step)
    # the whole walk, sampled every ~2 cm; `periodic` when it ends where it started
    periodic = float(loops).is_integer()
    m = max(2, int(round(len(loop) * loops)))
    walk = np.tile(loop, (int(math.ceil(loops)), 1))[:m]
    nxt = np.roll(walk, -1, axis=0) if periodic else np.vstack([walk[1:], 2 * walk[-1:] - walk[-2:-1]])
    seg = np.linalg.norm(nxt - walk, axis=1)
    s_walk = np.concatenate([[0.0], np.cumsum(seg[:-1])])
    total = float(seg.sum() if periodic else s_walk[-1])
    u = s_walk / max(total, 1e-9)
    # look sideways at the nearer wall / furniture; switching sides turns through "forward"
    tan = _smooth(nxt - walk, 0.3 / step, closed=periodic)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
    left = np.stack([-tan[:, 1], tan[:, 0]], 1)
    side = np.where(_march(dist, origin, cell, walk, left) <= _march(dist, origin, cell, walk, -left), 1.0, -1.0)
    phi = _smooth(side[:, None] * (math.pi / 2), 0.8 / step, closed=periodic)[:, 0]
    tan_yaw = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
    turns = float(np.round((tan_yaw[-1] - tan_yaw[0]) / (2 * math.pi))) if periodic else 0.0
    ramp = u * turns * 2 * math.pi  # removes the net turning so the periodic smoothing sees no jump
    base_yaw = _smooth((tan_yaw - ramp)[:, None], 0.25 / step, closed=periodic)[:, 0] + ramp + phi
    if total < 2.5:  # hardly room to walk (small bathroom): turn around on the spot instead
        turns = float(max(1, round(loops)))
        base_yaw = tan_yaw[0] + 2 * math.pi * turns * u

    def wiggle(wavelength: float, terms: int = 3) -> np.ndarray:  # smooth, in [-1, 1], periodic in u
        return _smooth_noise(rng, u, terms, max(1.0, total / wavelength))

    yaw = base_yaw + math.radians(sway_deg) * wiggle(3.0)
    roll = math.radians(roll_deg) * wiggle(3.0, 2)
    zc = 0.5 * (lo_h + hi_h) + 0.5 * (hi_h - lo_h) * 0.95 * wiggle(4.0)
    # pitch: look at the first obstacle along the heading, at a drifting target height
    heading = np.stack([np.cos(yaw), np.sin(yaw)], 1)
    reach = _march(dist, origin, cell, walk, heading)
    zt = 0.5 * sum(target_height) + 0.5 * (target_height[1] - target_height[0]) * wiggle(2.5)
    pitch = _smooth(np.arctan2(zt - zc, np.maximum(reach, 0.5))[:, None], 0.2 / step, closed=periodic)[:, 0]
    pitch = np.clip(pitch, math.radians(pitch_deg[0]), math.radians(pitch_deg[1]))
    # pacing: frames are spread evenly in "effort" (walking ~0.35 m/s, turning ~35 deg/s, with a
    # varying pace), so the camera slows down where it turns
    wrap_yaw = yaw[0] + 2 * math.pi * turns
    yaw_n = np.append(yaw[1:], wrap_yaw) if periodic else np.append(yaw[1:], yaw[-1])
    pitch_n = np.roll(pitch, -1) if periodic else np.append(pitch[1:], pitch[-1])
    turn = np.hypot(yaw_n - yaw, pitch_n - pitch)
    effort = np.hypot(seg / 0.35, turn / math.radians(35.0)) * (1.0 + 0.5 * wiggle(2.0))
    if not periodic:
        effort = effort[:-1]
    e_cum = np.concatenate([[0.0], np.cumsum(effort)])
    n = int(num_frames)
    e_k = np.arange(n) / n * e_cum[-1] if periodic else np.linspace(0.0, e_cum[-1], n)
    idx = np.interp(e_k, e_cum, np.arange(len(e_cum)))

    def at(values: np.ndarray, wrap_value=None) -> np.ndarray:
        ext = np.append(values, values[0] if wrap_value is None else wrap_value) if periodic else values
        return np.interp(idx, np.arange(len(ext)), ext)

    x, y = at(walk[:, 0]), at(walk[:, 1])
    yaw_f, pitch_f, roll_f, z_f = at(yaw, wrap_yaw), at(pitch), at(roll), at(zc)
    poses = np.stack(
        [look_pose(np.array([x[i], y[i], z_f[i]]), yaw_f[i], pitch_f[i], roll_f[i]) for i in range(n)]
    )
    return Trajectory(poses=poses, intrinsic=scannet_intrinsic(width, height), width=int(width), height=int(height))


def _march(dist: np.ndarray, origin: np.ndarray, cell: float, xy: np.ndarray, heading: np.ndarray,
           max_range: float = 8.0) -> np.ndarray:
    """Distance [N] from xy [N,2] along unit headings [N,2] to the first blocked cell (sphere tracing)."""
    t = np.zeros(len(xy))
    done = np.zeros(len(xy), dtype=bool)
    hi = np.array(dist.shape) - 1
    for _ in range(64):
        p = xy + heading * t[:, None]
        ij = np.floor((p - origin) / cell).astype(int)
        inside = (ij >= 0).all(1) & (ij <= hi).all(1)
        d = np.where(inside, dist[np.clip(ij[:, 0], 0, hi[0]), np.clip(ij[:, 1], 0, hi[1])], 0.0)
        done |= (d < cell) | (t > max_range)
        t = np.where(done, t, t + np.maximum(d, cell))
    return np.minimum(t, max_range)


def _plan_loop(free: np.ndarray, dist: np.ndarray, cell: float, rng: np.random.Generator,
               wall_distance: float | None) -> np.ndarray:
    """Closed path [M,2] of grid cells through the largest free component."""
    lab, nlab = ndimage.label(free, structure=np.ones((3, 3)))
    if nlab == 0:
        raise ValueError("generate_trajectory: the room has no walkable free space (furniture blocks the floor)")
    sizes = ndimage.sum(free, lab, index=np.arange(1, nlab + 1))
    comp = lab == (int(np.argmax(sizes)) + 1)
    cells = np.argwhere(comp)
    d = dist[comp]
    target = wall_distance if wall_distance is not None else float(np.clip(0.5 * d.max(), 0.6, 1.6))
    target = min(target, d.max())
    band = np.flatnonzero(np.abs(d - target) < 0.25)
    if len(band) < 20:
        band = np.arange(len(cells))
    area = len(cells) * cell * cell
    n_way = int(np.clip(round(area / 2.0), 4, 14))
    # farthest-point sampling of waypoints in the clearance band (covers every part of the room)
    way = [int(band[rng.integers(len(band))])]
    mind = np.linalg.norm(cells[band] - cells[way[0]], axis=1)
    for _ in range(n_way - 1):
        j = int(np.argmax(mind))
        if mind[j] * cell < 0.5:
            break
        way.append(int(band[j]))
        mind = np.minimum(mind, np.linalg.norm(cells[band] - cells[band[j]], axis=1))
    if len(way) < 2:
        return cells[way].astype(np.float64)
    # graph over component cells (8-connected), shortest paths between consecutive waypoints
    index = -np.ones(free.shape, dtype=np.int64)
    index[comp] = np.arange(len(cells))
    rows, cols, wts = [], [], []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        src = cells
        dst = cells + np.array([dx, dy])
        ok = (dst[:, 0] >= 0) & (dst[:, 1] >= 0) & (dst[:, 0] < free.shape[0]) & (dst[:, 1] < free.shape[1])
        s_i = index[src[ok, 0], src[ok, 1]]
        d_i = index[dst[ok, 0], dst[ok, 1]]
        good = d_i >= 0
        # prefer cells with more clearance: cost grows near obstacles
        c = math.hypot(dx, dy) * (1.0 + 0.5 / (0.1 + dist[dst[ok, 0], dst[ok, 1]][good]))
        rows += [s_i[good], d_i[good]]
        cols += [d_i[good], s_i[good]]
        wts += [c, c]
    g = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))),
                   shape=(len(cells), len(cells))).tocsr()
    geo, pred = dijkstra(g, indices=way, return_predecessors=True)
    dm = geo[:, way]
    order = _tour(dm)
    path: list[int] = []
    for k in range(len(order)):
        a, b = order[k], order[(k + 1) % len(order)]
        seg = [way[b]]
        cur = way[b]
        while cur != way[a] and cur >= 0:
            cur = pred[a, cur]
            if cur >= 0:
                seg.append(cur)
        path += seg[::-1][:-1]
    return cells[np.array(path)].astype(np.float64)


def _tour(dm: np.ndarray) -> list[int]:
    """A short closed tour through all nodes of the symmetric distance matrix dm (NN + 2-opt)."""
    n = len(dm)
    dm = np.where(np.isfinite(dm), dm, 1e9)
    dm = 0.5 * (dm + dm.T)
    order = [0]
    left = set(range(1, n))
    while left:
        last = order[-1]
        nxt = min(left, key=lambda j: dm[last, j])
        order.append(nxt)
        left.remove(nxt)
    improved = True
    while improved:
        improved = False
        for i in range(1, n - 1):
            for j in range(i + 1, n):
                a, b = order[i - 1], order[i]
                c, d = order[j], order[(j + 1) % n]
                if dm[a, c] + dm[b, d] < dm[a, b] + dm[c, d] - 1e-9:
                    order[i : j + 1] = order[i : j + 1][::-1]
                    improved = True
    return order
