"""Online TSDF reconstruction on a fixed voxel grid, with per-frame change sets.

Frames are integrated into an open3d `VoxelBlockGrid` (tsdf, weight, colour). Voxel (i,j,k)
is the TSDF sample at world position (i,j,k) * voxel_size, so every reconstruction at one voxel
size shares one grid: a partial scene (any frame prefix) matches the complete one by integer
coordinate. A voxel joins the reconstructed surface the first time the surface, as its TSDF
and TSDF gradient estimate it, passes through the voxel's cube (the voxels a ground-truth
voxelization rounds surface points to), and stays in it afterwards (the set only grows, as the
input of an incremental network does); its features (colour, tsdf, weight) keep being updated.
Each `integrate` call returns the frame's change set: new surface voxels plus
old ones whose colour or tsdf moved beyond a threshold since they were last reported. Only the
blocks the frame touches are examined, so the per-frame cost is proportional to the frustum,
not to the scene. Labels are transferred once per voxel from a ground-truth mesh.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from insconv.data.labels import IGNORE_INDEX
from insconv.data.scene import (
    FrameSequence,
    Scene,
    SkippedFrameWarning,
    check_intrinsic,
    check_pose,
    frame_label,
)
from insconv.sparse.coords import pack_grid, unpack_grid


def _open3d():
    """``(open3d, open3d.core)``: only the TSDF and the mesh queries need them, so a machine
    without open3d (the GPU check's) imports the reconstruction's types and checks."""
    import open3d as o3d  # heavy optional import, on first use

    return o3d, o3d.core


def voxelize_points(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Unique grid voxels (int32 [K,3], sorted) nearest to points float [N,3] (metres)."""
    g = np.round(np.asarray(points, dtype=np.float64) / voxel_size).astype(np.int32)
    return unpack_grid(np.unique(pack_grid(g)))


def grid_coverage(reconstructed: np.ndarray, reference: np.ndarray) -> float:
    """Fraction of reference voxels (int32 [K,3]) present in reconstructed voxels (int32 [N,3])."""
    ref = np.unique(pack_grid(reference))
    if ref.size == 0:
        raise ValueError("grid_coverage: argument 'reference' is empty")
    return float(np.isin(ref, pack_grid(reconstructed)).mean())


def is_subset(part: np.ndarray, whole: np.ndarray) -> bool:
    """Whether every voxel of `part` (int32 [N,3]) is in `whole` (int32 [M,3])."""
    return bool(np.isin(pack_grid(part), pack_grid(whole)).all())


class MeshLabeler:
    """Label transfer from a ground-truth triangle mesh to query points.

    Each query gets the label of its closest face (per-face labels), or of the closest vertex of
    its closest face (per-vertex labels, as ScanNet stores them); queries farther than
    `tolerance` metres from the mesh get semantic -100 and instance 0.

    Args:
        vertices: float [V,3] metres; faces: int [F,3].
        semantic, instance: int64 [F] (per face) or [V] (per vertex, with `per_vertex=True`).
        tolerance: maximum point-to-mesh distance in metres.
    """

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        semantic: np.ndarray,
        instance: np.ndarray,
        tolerance: float,
        per_vertex: bool = False,
    ) -> None:
        vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"MeshLabeler: argument 'faces' must be a non-empty [F,3] array, got {list(faces.shape)}")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError("MeshLabeler: argument 'faces' indexes outside 'vertices'")
        n = len(vertices) if per_vertex else len(faces)
        semantic, instance = np.asarray(semantic, np.int64), np.asarray(instance, np.int64)
        if semantic.shape != (n,) or instance.shape != (n,):
            raise ValueError(
                f"MeshLabeler: arguments 'semantic'/'instance' must have length {n} "
                f"({'vertices' if per_vertex else 'faces'})"
            )
        if not tolerance > 0:
            raise ValueError("MeshLabeler: argument 'tolerance' must be > 0")
        self.faces = faces.astype(np.int64)
        self.semantic, self.instance = semantic, instance
        self.tolerance = float(tolerance)
        self.per_vertex = per_vertex
        o3d, o3c = _open3d()
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3c.Tensor(vertices), o3c.Tensor(faces.astype(np.uint32)))

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points float [N,3] m -> (semantic int64 [N], instance int64 [N], distance float32 [N] m)."""
        q = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        if len(q) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
        _, o3c = _open3d()
        ans = self._scene.compute_closest_points(o3c.Tensor(q))
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        dist = np.linalg.norm(ans["points"].numpy() - q, axis=1).astype(np.float32)
        if self.per_vertex:
            uv = ans["primitive_uvs"].numpy()
            bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
            vid = self.faces[prim, np.argmax(bary, axis=1)]
            sem, inst = self.semantic[vid], self.instance[vid]
        else:
            sem, inst = self.semantic[prim], self.instance[prim]
        far = dist > self.tolerance
        return np.where(far, IGNORE_INDEX, sem), np.where(far, 0, inst), dist


@dataclass
class ReconstructionConfig:
    """TSDF reconstruction parameters (lengths in voxels unless stated).

    voxel_size: grid spacing, metres. block_resolution: voxels per block edge.
    trunc_voxels: TSDF truncation distance. depth_min/depth_max: valid depth range, metres.
    surface_margin: an observed voxel is a surface voxel when its estimated distance to the
        surface (projective sdf / its gradient norm) is at most 0.5 * |n|_1 + surface_margin
        (n = unit TSDF gradient; 0.5 * |n|_1 = the half-width of the voxel cube along n).
    surface_band: upper bound on that estimated distance, voxels.
    max_obliquity: voxels with projective |sdf| above max_obliquity voxels are not tested.
    min_weight: observations needed before a voxel can join the surface.
    color_threshold: max per-channel colour change (0..255) that is not reported as a change.
    tsdf_threshold: |tsdf change| (normalised, [-1,1] units) that is not reported; None = ignore.
    label_tolerance: maximum voxel-to-mesh distance for label transfer.
    initial_blocks: initial hash map capacity (grows on demand).
    """

    voxel_size: float = 0.05
    block_resolution: int = 8
    trunc_voxels: float = 4.0
    depth_min: float = 0.1
    depth_max: float = 4.0
    surface_margin: float = 0.15
    surface_band: float = 1.0
    max_obliquity: float = 3.0
    min_weight: float = 1.0
    color_threshold: float = 4.0
    tsdf_threshold: float | None = 0.1
    label_tolerance: float = 2.0
    initial_blocks: int = 4096

    def __post_init__(self) -> None:
        if not self.voxel_size > 0:
            raise ValueError("ReconstructionConfig: field 'voxel_size' must be > 0")
        if self.block_resolution < 2:
            raise ValueError("ReconstructionConfig: field 'block_resolution' must be >= 2")
        if not 0 <= self.surface_margin < self.trunc_voxels:
            raise ValueError("ReconstructionConfig: field 'surface_margin' must be in [0, trunc_voxels)")
        if not self.surface_band > 0:
            raise ValueError("ReconstructionConfig: field 'surface_band' must be > 0")
        if not 1 <= self.max_obliquity <= self.trunc_voxels:
            raise ValueError("ReconstructionConfig: field 'max_obliquity' must be in [1, trunc_voxels]")
        if not 0 <= self.depth_min < self.depth_max:
            raise ValueError("ReconstructionConfig: fields 'depth_min' < 'depth_max' required")


@dataclass
class ChangeSet:
    """Surface voxels a frame added or changed, sorted by grid coordinate.

    grid int32 [M,3]; colors uint8 [M,3]; tsdf float32 [M] ([-1,1]); weight float32 [M];
    semantic, instance int64 [M]; is_new bool [M] (False = existing voxel whose features changed);
    blocks int32 [B,3]: the voxel blocks the frame touched (block edge = block_resolution voxels).
    """

    frame: int
    grid: np.ndarray
    colors: np.ndarray
    tsdf: np.ndarray
    weight: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    is_new: np.ndarray
    blocks: np.ndarray
    voxel_size: float

    @property
    def new(self) -> np.ndarray:
        """int32 [Nn,3] grid coordinates of voxels new in this frame."""
        return self.grid[self.is_new]

    @property
    def changed(self) -> np.ndarray:
        """int32 [Nc,3] grid coordinates of old voxels whose features changed."""
        return self.grid[~self.is_new]

    def __len__(self) -> int:
        return int(self.grid.shape[0])

    def to_scene(self, name: str = "") -> Scene:
        """The change set as a voxel `Scene` (no normals)."""
        return Scene(
            coords=(self.grid * self.voxel_size).astype(np.float32),
            colors=self.colors,
            semantic=self.semantic,
            instance=self.instance,
            tsdf=self.tsdf,
            weight=self.weight,
            grid=self.grid,
            voxel_size=self.voxel_size,
            name=name,
        )


Labeler = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


class TSDFReconstructor:
    """Incremental TSDF reconstruction with a monotone surface-voxel set.

    Args:
        config: `ReconstructionConfig`.
        labeler: callable points float32 [N,3] -> (semantic [N], instance [N], distance [N]),
            typically a `MeshLabeler`; without one all labels are -100 / 0.
    """

    _ATTRS = ("tsdf", "weight", "color", "ref", "flag", "label")

    def __init__(self, config: ReconstructionConfig | None = None, labeler: Labeler | None = None) -> None:
        self.config = c = config or ReconstructionConfig()
        self.labeler = labeler
        o3d, o3c = _open3d()
        self._vbg = o3d.t.geometry.VoxelBlockGrid(
            list(self._ATTRS),
            [o3c.float32, o3c.float32, o3c.float32, o3c.float32, o3c.uint8, o3c.int32],
            [[1], [1], [3], [4], [1], [2]],
            c.voxel_size,
            c.block_resolution,
            c.initial_blocks,
            o3c.Device("CPU:0"),
        )
        r = c.block_resolution
        self._r3 = r**3
        zz, yy, xx = np.meshgrid(np.arange(r), np.arange(r), np.arange(r), indexing="ij")
        # buffer order inside a block is (z, y, x) with x fastest
        self._local = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1).astype(np.int32)
        # projective-distance band of the voxels tested for the surface, normalised tsdf units
        self._cand_band = c.max_obliquity / c.trunc_voxels
        self.num_frames = 0
        self.num_voxels = 0

    def nbytes(self) -> int:
        """Bytes of the voxel-block attribute buffers (allocated hash-map capacity: it starts at
        ``initial_blocks`` blocks and grows on demand)."""
        return sum(self._vbg.attribute(name).numpy().nbytes for name in self._ATTRS)

    # -- buffer views (re-fetched after every integration: the hash map may have grown) --
    def _views(self) -> dict[str, np.ndarray]:
        """Attribute buffers as [capacity, R^3] (scalars) or [capacity, R^3, C] arrays."""
        out = {}
        for name in self._ATTRS:
            a = self._vbg.attribute(name).numpy()
            c = a.shape[-1]
            out[name] = a.reshape(a.shape[0], self._r3) if c == 1 else a.reshape(a.shape[0], self._r3, c)
        return out

    def _grid_of(self, keys: np.ndarray, rows: np.ndarray, local: np.ndarray) -> np.ndarray:
        return keys[rows] * self.config.block_resolution + self._local[local]

    def integrate(
        self,
        depth: np.ndarray,
        color: np.ndarray,
        intrinsic: np.ndarray,
        pose_c2w: np.ndarray,
        where: str | None = None,
    ) -> ChangeSet:
        """Integrate one frame and return its change set.

        depth float32 [H,W] metres (0 / non-finite = invalid); color uint8 [H,W,3];
        intrinsic [3,3]; pose_c2w [4,4] camera-to-world (OpenCV axes). `where` names the frame
        in error messages.
        """
        c = self.config
        where = where or f"frame {self.num_frames}"
        k = check_intrinsic(intrinsic, where)
        pose = check_pose(pose_c2w, where)
        depth = np.asarray(depth)
        if depth.ndim != 2:
            raise ValueError(f"{where}: field 'depth' must be [H,W], got {list(depth.shape)}")
        color = np.asarray(color)
        if color.shape != depth.shape + (3,):
            raise ValueError(
                f"{where}: field 'depth' size mismatch: depth {list(depth.shape)} vs color "
                f"{list(color.shape)}"
            )
        d = np.where(np.isfinite(depth) & (depth >= c.depth_min), depth, 0).astype(np.float32)
        col = np.ascontiguousarray(color, dtype=np.float32) * np.float32(1.0 / 255.0)
        o3d, o3c = _open3d()
        d_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d)))
        c_img = o3d.t.geometry.Image(o3c.Tensor(col))
        k = k.copy()
        k[:2, 2] += 0.5  # open3d truncates the projected pixel coordinate: this makes it round
        kt = o3c.Tensor(k)
        ext = o3c.Tensor(np.linalg.inv(pose))
        frame_id = self.num_frames
        self.num_frames += 1

        if not ((d > 0) & (d <= c.depth_max)).any():  # open3d aborts on frames touching no block
            return self._empty(frame_id)
        try:
            bc = self._vbg.compute_unique_block_coordinates(d_img, kt, ext, 1.0, c.depth_max, c.trunc_voxels)
        except RuntimeError as e:
            if "No block is touched" in str(e):
                return self._empty(frame_id)
            raise
        if bc.shape[0] == 0:
            return self._empty(frame_id)
        hm = self._vbg.hashmap()
        buf0, existed = hm.find(bc)
        existed = existed.numpy().copy()
        nblk = len(existed)
        w_before = np.zeros((nblk, self._r3), np.float32)
        if existed.any():
            w_before[existed] = self._views()["weight"][buf0.numpy().astype(np.int64)[existed]]
        self._vbg.integrate(bc, d_img, c_img, kt, ext, 1.0, c.depth_max, c.trunc_voxels)
        buf, _ = hm.find(bc)  # again: the hash map may have been rehashed
        b = buf.numpy().astype(np.int64)
        keys = bc.numpy().astype(np.int32)
        v = self._views()
        fresh = b[~existed]
        if fresh.size:  # a reused buffer slot may hold stale bookkeeping values
            v["flag"][fresh] = 0
            v["ref"][fresh] = 0
            v["label"][fresh] = 0

        t = v["tsdf"][b]  # [M, R^3]
        w = v["weight"][b]
        fl = v["flag"][b]
        observed = w > w_before  # only voxels measured by this frame can change
        # candidates: unflagged, observed, near the surface in projective (camera z) distance,
        # which overestimates the Euclidean one by 1/cos(view angle) as the TSDF gradient norm
        # does, so |sdf| / |grad sdf| estimates the true distance d. A voxel is a surface voxel
        # when the surface crosses its cube (the cells ground-truth voxelization rounds to):
        # d <= 0.5 * |n|_1 for the unit normal n = grad / |grad|, plus a margin.
        crow, clin = np.nonzero(observed & (fl == 0) & (w >= c.min_weight) & (np.abs(t) <= self._cand_band))
        if len(crow):
            tc = t[crow, clin]
            g = self._gradient(v, b, self._neighbour_blocks(keys), crow, clin, tc)
            gnorm = np.linalg.norm(g, axis=1)
            dist = np.abs(tc) * c.trunc_voxels / np.maximum(gnorm * c.trunc_voxels, 1.0)
            half = np.where(gnorm > 1e-12, 0.5 * np.abs(g).sum(axis=1) / np.maximum(gnorm, 1e-12), 0.5)
            keep = dist <= np.minimum(half + c.surface_margin, c.surface_band)
            nrow, nlin = crow[keep], clin[keep]
        else:
            nrow, nlin = crow, clin
        orow, olin = np.nonzero(observed & (fl != 0))
        ob = b[orow]
        ref = v["ref"][ob, olin]
        delta = np.abs(v["color"][ob, olin] - ref[:, :3]).max(axis=1) > c.color_threshold
        if c.tsdf_threshold is not None:
            delta |= np.abs(t[orow, olin] - ref[:, 3]) > c.tsdf_threshold
        rows = np.concatenate([nrow, orow[delta]])
        lin = np.concatenate([nlin, olin[delta]])
        nn = len(nrow)
        grid = self._grid_of(keys, rows, lin)
        is_new = np.zeros(len(rows), bool)
        is_new[:nn] = True
        bb = b[rows]
        if nn:
            v["flag"][bb[:nn], lin[:nn]] = 1
            v["label"][bb[:nn], lin[:nn]] = self._labels(grid[:nn])
            self.num_voxels += nn
        colors_f = v["color"][bb, lin]
        tsdf = t[rows, lin]
        v["ref"][bb, lin, :3] = colors_f
        v["ref"][bb, lin, 3] = tsdf
        lab = v["label"][bb, lin]
        order = np.argsort(pack_grid(grid), kind="stable")
        return ChangeSet(
            frame=frame_id,
            grid=grid[order],
            colors=_to_u8(colors_f[order]),
            tsdf=tsdf[order],
            weight=w[rows, lin][order],
            semantic=lab[order, 0].astype(np.int64),
            instance=lab[order, 1].astype(np.int64),
            is_new=is_new[order],
            blocks=unpack_grid(np.sort(pack_grid(keys))),
            voxel_size=c.voxel_size,
        )

    def _labels(self, grid: np.ndarray) -> np.ndarray:
        out = np.zeros((len(grid), 2), np.int32)
        if self.labeler is None:
            out[:, 0] = IGNORE_INDEX
            return out
        sem, inst, _ = self.labeler((grid * self.config.voxel_size).astype(np.float32))
        out[:, 0], out[:, 1] = sem, inst
        return out

    def _empty(self, frame_id: int) -> ChangeSet:
        z3 = np.zeros((0, 3), np.int32)
        return ChangeSet(
            frame_id, z3, np.zeros((0, 3), np.uint8), np.zeros(0, np.float32), np.zeros(0, np.float32),
            np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, bool), z3, self.config.voxel_size,
        )

    def extract(self, name: str = "", normals: bool = True) -> Scene:
        """All surface voxels so far as a voxel `Scene` sorted by grid coordinate.

        coords = grid * voxel_size (metres); normals from the TSDF gradient when requested.
        """
        c = self.config
        hm = self._vbg.hashmap()
        act = hm.active_buf_indices().numpy().astype(np.int64)
        if act.size == 0:
            return _empty_scene(name, c.voxel_size, normals)
        keys = hm.key_tensor().numpy()[act].astype(np.int32)
        v = self._views()
        rows, lin = np.nonzero(v["flag"][act])
        grid = self._grid_of(keys, rows, lin)
        order = np.argsort(pack_grid(grid), kind="stable")
        rows, lin, grid = rows[order], lin[order], grid[order]
        bb = act[rows]
        lab = v["label"][bb, lin]
        nrm = None
        if normals:
            g = self._gradient(v, act, self._neighbour_blocks(keys), rows, lin, v["tsdf"][bb, lin])
            norm = np.linalg.norm(g, axis=1, keepdims=True)
            nrm = np.where(norm > 1e-8, g / np.maximum(norm, 1e-8), np.array([0, 0, 1], np.float32))
            nrm = nrm.astype(np.float32)
        return Scene(
            coords=(grid * c.voxel_size).astype(np.float32),
            colors=_to_u8(v["color"][bb, lin]),
            semantic=lab[:, 0].astype(np.int64),
            instance=lab[:, 1].astype(np.int64),
            normals=nrm,
            tsdf=v["tsdf"][bb, lin],
            weight=v["weight"][bb, lin],
            grid=grid,
            voxel_size=c.voxel_size,
            name=name,
        )

    def _neighbour_blocks(self, keys: np.ndarray) -> np.ndarray:
        """Buffer indices int64 [B,6] of the face neighbours (-x,+x,-y,+y,-z,+z) of blocks
        `keys` int32 [B,3]; -1 where not allocated."""
        hm = self._vbg.hashmap()
        _, o3c = _open3d()
        out = np.empty((len(keys), 6), np.int64)
        for j, (a, s) in enumerate((a, s) for a in range(3) for s in (-1, 1)):
            off = np.zeros(3, np.int32)
            off[a] = s
            buf, mask = hm.find(o3c.Tensor(np.ascontiguousarray(keys + off)))
            out[:, j] = np.where(mask.numpy(), buf.numpy().astype(np.int64), -1)
        return out

    def _gradient(
        self, v: dict, bufs: np.ndarray, nb: np.ndarray, rows: np.ndarray, lin: np.ndarray, centre: np.ndarray
    ) -> np.ndarray:
        """TSDF gradient float32 [N,3] (normalised tsdf per voxel) at voxels (block row into
        `bufs` / `nb`, local linear index); central differences, one-sided where a neighbour
        is unobserved."""
        r = self.config.block_resolution
        local = self._local[lin]
        own = bufs[rows]
        grad = np.zeros((len(rows), 3), np.float32)
        for a, stride in enumerate((1, r, r * r)):
            vals, ok = [], []
            for j, s in enumerate((-1, 1)):
                nl = local[:, a] + s
                cross = (nl < 0) | (nl >= r)
                blk = np.where(cross, nb[rows, 2 * a + j], own)
                nlin = lin + s * stride - np.where(cross, s * r * stride, 0)
                safe = np.maximum(blk, 0)
                good = (blk >= 0) & (v["weight"][safe, nlin] > 0)
                vals.append(np.where(good, v["tsdf"][safe, nlin], centre))
                ok.append(good)
            span = ok[0].astype(np.float32) + ok[1].astype(np.float32)
            grad[:, a] = np.where(span > 0, (vals[1] - vals[0]) / np.maximum(span, 1), 0)
        return grad


def _to_u8(colors: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(colors), 0, 255).astype(np.uint8)


def _empty_scene(name: str, voxel_size: float, normals: bool) -> Scene:
    return Scene(
        coords=np.zeros((0, 3), np.float32), colors=np.zeros((0, 3), np.uint8),
        semantic=np.zeros(0, np.int64), instance=np.zeros(0, np.int64),
        normals=np.zeros((0, 3), np.float32) if normals else None,
        tsdf=np.zeros(0, np.float32), weight=np.zeros(0, np.float32),
        grid=np.zeros((0, 3), np.int32), voxel_size=voxel_size, name=name,
    )


def prefix_lengths(num_frames: int, levels: Iterable[float]) -> dict[float, int]:
    """Completeness level (fraction of the trajectory in (0,1]) -> number of frames integrated."""
    out = {}
    for lv in levels:
        lv = float(lv)
        if not 0 < lv <= 1:
            raise ValueError(f"argument 'levels': {lv} is not in (0, 1]")
        out[lv] = max(1, math.ceil(round(lv * num_frames, 6)))
    return out


@dataclass
class ReconstructionResult:
    """Output of `reconstruct_sequence`.

    complete: voxel Scene after all frames; partials: level -> voxel Scene after that prefix;
    prefix: level -> number of frames; new_counts / changed_counts: int64 [T] per frame;
    seconds_per_frame: float64 [T] integration + change-set time (0 for skipped frames);
    skipped: ``{frame, file, reason}`` of every frame that could not be integrated.
    """

    complete: Scene
    partials: dict[float, Scene]
    prefix: dict[float, int]
    new_counts: np.ndarray
    changed_counts: np.ndarray
    seconds_per_frame: np.ndarray
    stats: dict = field(default_factory=dict)
    skipped: list[dict] = field(default_factory=list)


def check_frame_input(depth: np.ndarray, pose: np.ndarray, config: ReconstructionConfig, where: str) -> None:
    """Raise ``ValueError`` naming ``where`` for a pose that is not a finite rigid 4x4 transform
    (:func:`~insconv.data.scene.check_pose`) or a frame without valid depth."""
    check_pose(pose, where)
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"{where}: depth must be [H, W], got {list(d.shape)}")
    valid = np.isfinite(d) & (d >= config.depth_min) & (d <= config.depth_max)
    if not bool(valid.any()):
        raise ValueError(f"{where}: no valid depth in [{config.depth_min}, {config.depth_max}] m")


def reconstruct_sequence(
    sequence: FrameSequence,
    config: ReconstructionConfig | None = None,
    labeler: Labeler | None = None,
    levels: Sequence[float] = (),
    name: str | None = None,
    on_frame: Callable[[int, ChangeSet], None] | None = None,
    progress: bool = False,
) -> ReconstructionResult:
    """Integrate every frame of `sequence`; extract partial scenes after the prefixes `levels`.

    A frame that cannot be read or used (missing or corrupt file, non-finite or non-rigid pose,
    no valid depth; :func:`check_frame_input`) is skipped with a :class:`SkippedFrameWarning`
    naming it and recorded in ``skipped`` (the online runner's rule); ValueError when every
    frame is skipped. `on_frame` receives each integrated frame's index and `ChangeSet`.
    Partial scenes are subsets of the complete one by construction (the surface-voxel set only
    grows) and share its grid.
    """
    n = len(sequence)
    if n == 0:
        raise ValueError(f"sequence {sequence.name!r}: has no frames")
    name = sequence.name if name is None else name
    rec = TSDFReconstructor(config, labeler)
    prefix = prefix_lengths(n, levels)
    at = {}
    for lv, p in prefix.items():
        at.setdefault(p, []).append(lv)
    partials: dict[float, Scene] = {}
    new_c, chg_c, secs = np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(n)
    it = range(n)
    if progress:
        it = tqdm(it, desc=f"reconstruct {name}", unit="frame", leave=False)
    skipped: list[dict] = []
    for i in it:
        fid = sequence.frame_id(i)
        where = frame_label(name, i, fid)
        try:
            pose, fr = sequence.pose(i), sequence.frame(i)
            check_frame_input(fr.depth, pose, rec.config, where)
        except (ValueError, OSError) as e:
            warnings.warn(f"skipping {where}: {e}", SkippedFrameWarning, stacklevel=2)
            skipped.append({"frame": i, "file": fid, "reason": str(e)})
        else:
            t0 = time.perf_counter()
            cs = rec.integrate(fr.depth, fr.color, sequence.intrinsic, pose, where=where)
            secs[i] = time.perf_counter() - t0
            new_c[i], chg_c[i] = int(cs.is_new.sum()), int((~cs.is_new).sum())
            if on_frame is not None:
                on_frame(i, cs)
        if i + 1 in at and i + 1 < n:
            s = rec.extract(name=name)
            for lv in at[i + 1]:
                partials[lv] = s
    if len(skipped) == n:
        raise ValueError(f"sequence {name!r}: every frame skipped ({n}); first: {skipped[0]['reason']}")
    complete = rec.extract(name=name)
    for lv in at.get(n, []):
        partials[lv] = complete
    return ReconstructionResult(
        complete=complete,
        partials=dict(sorted(partials.items())),
        prefix=prefix,
        new_counts=new_c,
        changed_counts=chg_c,
        seconds_per_frame=secs,
        stats={"frames": n, "voxels": len(complete)},
        skipped=skipped,
    )


def visible_surface_voxels(
    vertices: np.ndarray,
    faces: np.ndarray,
    intrinsic: np.ndarray,
    poses: np.ndarray,
    width: int,
    height: int,
    voxel_size: float,
    depth_min: float = 0.1,
    depth_max: float = 4.0,
) -> np.ndarray:
    """Ground-truth surface voxels seen from `poses`, int32 [K,3] sorted.

    For each pose, exact ray hits on the mesh (one ray per pixel centre) are voxelized to their
    nearest grid sample; a voxel is kept when that sample itself lies in the same camera's
    image and depth range [depth_min, depth_max] (a sample outside the frustum cannot have been
    measured by any reconstruction). vertices float [V,3] m, faces int [F,3], intrinsic [3,3],
    poses [T,4,4] camera-to-world (OpenCV axes).
    """
    o3d, o3c = _open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3c.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
        o3c.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
    )
    k = check_intrinsic(intrinsic, "visible_surface_voxels")
    keys = []
    for i, p in enumerate(np.asarray(poses, dtype=np.float64)):
        p = check_pose(p, f"visible_surface_voxels pose {i}")
        w2c = np.linalg.inv(p)
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3c.Tensor(k), o3c.Tensor(w2c), int(width), int(height)
        )
        t = scene.cast_rays(rays)["t_hit"].numpy().reshape(-1)
        r = rays.numpy().reshape(-1, 6)
        ok = np.isfinite(t)
        pts = r[ok, :3] + t[ok, None] * r[ok, 3:]
        g = unpack_grid(np.unique(pack_grid(np.round(pts / voxel_size).astype(np.int32))))
        pc = (g * voxel_size) @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = k[0, 0] * pc[:, 0] / z + k[0, 2]
            v = k[1, 1] * pc[:, 1] / z + k[1, 2]
        inside = (z >= depth_min) & (z <= depth_max) & (u > -0.5) & (u < width - 0.5) & (v > -0.5) & (v < height - 0.5)
        keys.append(pack_grid(g[inside]))
    if not keys:
        return np.zeros((0, 3), np.int32)
    return unpack_grid(np.unique(np.concatenate(keys)))
