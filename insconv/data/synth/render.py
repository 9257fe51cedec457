"""Ray-cast RGB-D frames with per-pixel labels from a `RoomMesh` (open3d, headless, CPU).

Pixel (u, v) (column, row, integer = pixel centre) looks along the camera ray
``((u - cx) / fx, (v - cy) / fy, 1)`` in the OpenCV camera frame (x right, y down, z forward),
so the ray parameter of the hit *is* the depth (z in the camera frame, metres).
Colour = face colour x Lambertian shading by two fixed world-space lights plus ambient
(view independent, so fused colours agree across frames). Optional `SensorNoise` models a
structured-light depth camera; labels always describe the noise-free surface hit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from insconv.data.labels import IGNORE_INDEX
from insconv.data.scene import check_intrinsic, check_pose
from insconv.data.synth.mesh import RoomMesh

_LIGHTS = (  # (direction towards the light, weight)
    (np.array([0.35, 0.55, 1.0]) / np.linalg.norm([0.35, 0.55, 1.0]), 0.45),
    (np.array([-0.6, -0.35, 0.45]) / np.linalg.norm([-0.6, -0.35, 0.45]), 0.25),
)
_AMBIENT = 0.38


@dataclass
class RGBDFrame:
    """color [H,W,3] uint8; depth [H,W] float32 m (0 = invalid); semantic [H,W] int64
    (ScanNet-20, -100 where nothing was hit); instance [H,W] int64 (0 = none)."""

    color: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray


@dataclass
class SensorNoise:
    """Depth-camera noise model (defaults: a Kinect / Structure-like sensor at 640x480).

    depth_sigma: axial noise sigma(z) = a + b (z - 0.4)^2, metres (Nguyen et al. 2012).
    baseline / subpixel / native_fx: disparity d = native_fx * baseline / z is quantised to
        1/subpixel pixel (0 disables); native_fx is the sensor's own focal length in pixels,
        independent of the rendered image size.
    edge_threshold / edge_dropout: a pixel whose 4-neighbourhood depth jumps by more than
        edge_threshold * z (or borders a miss) is dropped with probability edge_dropout.
    grazing_deg: pixels seen at an incidence angle above this are dropped.
    random_dropout: probability of dropping any valid pixel.
    min_depth / max_depth: valid range in metres, outside -> 0.
    pose_sigma_t (m) / pose_sigma_r_deg: the frame is rendered from the given pose perturbed
        by this much (the given pose then acts like an imperfect tracker estimate).
    color_sigma: Gaussian colour noise in uint8 levels.
    """

    depth_sigma: tuple[float, float] = (0.0012, 0.0019)
    baseline: float = 0.075
    subpixel: int = 8
    native_fx: float = 577.870605
    edge_threshold: float = 0.05
    edge_dropout: float = 0.5
    grazing_deg: float = 80.0
    random_dropout: float = 0.002
    min_depth: float = 0.2
    max_depth: float = 6.0
    pose_sigma_t: float = 0.002
    pose_sigma_r_deg: float = 0.1
    color_sigma: float = 2.0

    def __post_init__(self) -> None:
        for name in ("baseline", "native_fx", "edge_threshold", "min_depth", "max_depth", "pose_sigma_t",
                     "pose_sigma_r_deg", "color_sigma", "grazing_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"SensorNoise: field '{name}' must be a finite number >= 0, got {v!r}")
        for name in ("edge_dropout", "random_dropout"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"SensorNoise: field '{name}' must be a probability in [0, 1], got {v!r}")
        if len(self.depth_sigma) != 2 or min(self.depth_sigma) < 0:
            raise ValueError(f"SensorNoise: field 'depth_sigma' must be two numbers >= 0, got {self.depth_sigma!r}")
        if self.subpixel < 0:
            raise ValueError(f"SensorNoise: field 'subpixel' must be >= 0, got {self.subpixel}")
        if self.max_depth <= self.min_depth:
            raise ValueError("SensorNoise: field 'max_depth' must exceed 'min_depth'")


def _small_rotation(rvec: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(rvec))
    if th < 1e-15:
        return np.eye(3)
    k = rvec / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


class RoomRenderer:
    """Renders `RGBDFrame`s of one room for camera-to-world poses (OpenCV convention).

    Args:
        room: the mesh to render.
        intrinsic: [3,3] pinhole matrix for images of ``width`` x ``height`` pixels.
        noise: optional sensor noise; None renders exact depth and colour.
        seed: seeds the noise; frame k (the k-th `render` call, or ``index=k``) draws from
            ``default_rng([seed, k])``, so results do not depend on worker scheduling.
    """

    def __init__(self, room: RoomMesh, intrinsic: np.ndarray, width: int, height: int,
                 noise: SensorNoise | None = None, seed: int = 0):
        import open3d as o3d  # heavy optional import (the GPU check's machine has none), on first use

        k = check_intrinsic(intrinsic, "RoomRenderer: argument 'intrinsic'")
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f"RoomRenderer: image size must be positive, got {width}x{height}")
        v = np.asarray(room.vertices, dtype=np.float32)
        f = np.asarray(room.faces)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"RoomRenderer: room {room.name!r}: vertices must be [V,3] and faces a non-empty [F,3]")
        if not np.isfinite(v).all():
            raise ValueError(f"RoomRenderer: room {room.name!r}: field 'vertices' has non-finite entries")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"RoomRenderer: room {room.name!r}: field 'faces' indexes outside the vertices")
        nf = len(f)
        for name in ("face_colors", "face_semantic", "face_instance"):
            if len(getattr(room, name)) != nf:
                raise ValueError(f"RoomRenderer: room {room.name!r}: field '{name}' must have {nf} rows")
        self.room = room
        self.intrinsic = k
        self.width, self.height = int(width), int(height)
        self.noise = noise
        self.seed = int(seed)
        self._count = 0
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f.astype(np.uint32)))
        self._o3d = o3d
        self._invalid = self._scene.INVALID_ID
        uu, vv = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        x = (uu - k[0, 2] - k[0, 1] * ((vv - k[1, 2]) / k[1, 1])) / k[0, 0]
        y = (vv - k[1, 2]) / k[1, 1]
        self._dirs = np.stack([x, y, np.ones_like(x)], -1).reshape(-1, 3).astype(np.float32)  # camera, z = 1
        # open3d's ray generator puts pixel centres at u + 0.5: shift the principal point to match
        self._k_o3d = None
        if k[0, 1] == 0 and k[2].tolist() == [0.0, 0.0, 1.0] and k[1, 0] == 0:
            ko = k.copy()
            ko[0, 2] += 0.5
            ko[1, 2] += 0.5
            self._k_o3d = o3d.core.Tensor(ko)
        self._dir_norm = np.linalg.norm(self._dirs, axis=1).reshape(self.height, self.width)
        self._colors = np.ascontiguousarray(room.face_colors, dtype=np.uint8)
        self._sem = np.asarray(room.face_semantic, dtype=np.int64)
        self._inst = np.asarray(room.face_instance, dtype=np.int64)

    def cast(self, pose_c2w: np.ndarray) -> dict[str, np.ndarray]:
        """Noise-free ray cast at ``pose_c2w`` [4,4].

        Returns depth [H,W] float32 m (0 = miss), face [H,W] int64 index into the room faces
        (-1 = miss), normal [H,W,3] unit face normals (world), dir_world [H,W,3] the ray
        directions (world; camera-frame z component 1).
        """
        p = check_pose(pose_c2w, "RoomRenderer.cast: argument 'pose_c2w'")
        if self._k_o3d is not None:
            w2c = np.linalg.inv(p)
            rays = self._scene.create_rays_pinhole(self._k_o3d, self._o3d.core.Tensor(w2c), self.width, self.height)
            ans = self._scene.cast_rays(rays)
            d = rays.numpy().reshape(-1, 6)[:, 3:]
        else:  # general intrinsics (skew): build the rays here
            r, t = p[:3, :3], p[:3, 3]
            dc = self._dirs
            d = np.stack([dc[:, 0] * r[i, 0] + dc[:, 1] * r[i, 1] + dc[:, 2] * r[i, 2] for i in range(3)], 1)
            rays = np.empty((len(d), 6), dtype=np.float32)
            rays[:, :3] = t
            rays[:, 3:] = d
            ans = self._scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
        t_hit = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t_hit) & (prim != self._invalid)
        depth = np.where(hit, t_hit, 0.0).astype(np.float32)
        prim = np.where(hit, prim, -1)
        normals = ans["primitive_normals"].numpy()
        shape = (self.height, self.width)
        return {
            "depth": depth.reshape(shape),
            "face": prim.reshape(shape),
            "normal": normals.reshape(shape + (3,)),
            "dir_world": d.reshape(shape + (3,)),
        }

    def render(self, pose_c2w: np.ndarray, index: int | None = None) -> RGBDFrame:
        """Render one frame. ``index`` (default: call counter) selects the noise stream."""
        pose = check_pose(pose_c2w, "RoomRenderer.render: argument 'pose_c2w'")
        k = self._count if index is None else int(index)
        self._count += 1
        rng = np.random.default_rng([self.seed, k]) if self.noise is not None else None
        if self.noise is not None and (self.noise.pose_sigma_t > 0 or self.noise.pose_sigma_r_deg > 0):
            pose = pose.copy()
            dr = _small_rotation(rng.normal(0, math.radians(self.noise.pose_sigma_r_deg), 3))
            pose[:3, :3] = pose[:3, :3] @ dr
            pose[:3, 3] += rng.normal(0, self.noise.pose_sigma_t, 3)
        c = self.cast(pose)
        face = c["face"]
        hit = face >= 0
        fidx = np.where(hit, face, 0)
        sem = np.where(hit, self._sem[fidx], IGNORE_INDEX)
        inst = np.where(hit, self._inst[fidx], 0)
        n = c["normal"]
        # elementwise on purpose: a BLAS matmul here contends with open3d's worker threads
        shade = np.full(face.shape, _AMBIENT, dtype=np.float32)
        for ldir, w in _LIGHTS:
            lx, ly, lz = (float(x) for x in ldir)
            shade += np.float32(w) * np.abs(n[..., 0] * lx + n[..., 1] * ly + n[..., 2] * lz)
        color = self._colors[fidx].astype(np.float32) * np.minimum(shade, 1.0)[..., None]
        color[~hit] = 0.0
        depth = c["depth"]
        if self.noise is not None:
            depth = self._noisy_depth(depth, c, rng)
            if self.noise.color_sigma > 0:
                color += np.float32(self.noise.color_sigma) * rng.standard_normal(color.shape, dtype=np.float32)
                color[~hit] = 0.0
        return RGBDFrame(
            color=np.clip(np.rint(color), 0, 255).astype(np.uint8),
            depth=depth.astype(np.float32),
            semantic=sem.astype(np.int64),
            instance=inst.astype(np.int64),
        )

    def _noisy_depth(self, z: np.ndarray, c: dict, rng: np.random.Generator) -> np.ndarray:
        nz = self.noise
        valid = z > 0
        z = z.astype(np.float32)
        if nz.grazing_deg < 90:
            d, nrm = c["dir_world"], c["normal"]
            dot = nrm[..., 0] * d[..., 0] + nrm[..., 1] * d[..., 1] + nrm[..., 2] * d[..., 2]
            cos = np.abs(dot) / self._dir_norm
            valid &= cos >= math.cos(math.radians(nz.grazing_deg))
        if nz.edge_dropout > 0:
            zp = np.pad(np.where(c["depth"] > 0, c["depth"], np.inf), 1, mode="edge")
            jump = np.zeros(z.shape, dtype=np.float32)
            for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
                nb = zp[dy : dy + z.shape[0], dx : dx + z.shape[1]]
                np.maximum(jump, np.abs(nb - z), out=jump)
            edge = jump > np.float32(nz.edge_threshold) * np.maximum(z, np.float32(1e-6))
            valid &= ~(edge & (rng.random(z.shape, dtype=np.float32) < nz.edge_dropout))
        a, b = nz.depth_sigma
        sigma = np.float32(a) + np.float32(b) * (z - np.float32(0.4)) ** 2
        z = z + rng.standard_normal(z.shape, dtype=np.float32) * sigma
        if nz.subpixel > 0 and nz.baseline > 0:
            fb = np.float32(nz.native_fx * nz.baseline)
            disp = np.rint(fb / np.maximum(z, np.float32(1e-6)) * nz.subpixel) / np.float32(nz.subpixel)
            z = np.where(disp > 0, fb / np.maximum(disp, np.float32(1e-12)), np.float32(0.0))
        if nz.random_dropout > 0:
            valid &= rng.random(z.shape, dtype=np.float32) >= nz.random_dropout
        valid &= (z >= nz.min_depth) & (z <= nz.max_depth)
        return np.where(valid, z, np.float32(0.0)).astype(np.float32)
