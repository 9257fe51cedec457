"""Test helpers: a tiny box room (RoomMesh-compatible) and a minimal RaycastingScene renderer.

Independent of the room generator / renderer modules so the data-format and reconstruction
tests stand on their own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import open3d.core as o3c
import trimesh

from insconv.data.scene import Frame, InMemorySequence

WALL, FLOOR, CABINET, CHAIR, TABLE = 0, 1, 2, 4, 6


@dataclass
class TinyRoom:
    """Same fields as insconv.data.synth.rooms.RoomMesh."""

    vertices: np.ndarray
    faces: np.ndarray
    face_colors: np.ndarray
    face_semantic: np.ndarray
    face_instance: np.ndarray
    instances: dict[int, int] = field(default_factory=dict)
    name: str = "tiny"


def tiny_room(seed: int = 0, size: tuple[float, float] = (3.0, 2.6)) -> TinyRoom:
    """A closed box room (walls, floor, ceiling = ignore) with a table, a chair and a cabinet."""
    rng = np.random.default_rng(seed)
    sx, sy = size
    h = 2.4
    parts = []  # (mesh, colour, semantic, instance)

    def box(ext, centre, colour, sem, inst):
        b = trimesh.creation.box(extents=ext)
        b.apply_translation(centre)
        parts.append((b, colour, sem, inst))

    box([sx, sy, 0.1], [0, 0, -0.05], [150, 120, 90], FLOOR, 0)
    box([sx, sy, 0.1], [0, 0, h + 0.05], [240, 240, 240], -100, 0)
    for x in (-sx / 2 - 0.05, sx / 2 + 0.05):
        box([0.1, sy + 0.2, h], [x, 0, h / 2], [200, 200, 190], WALL, 0)
    for y in (-sy / 2 - 0.05, sy / 2 + 0.05):
        box([sx, 0.1, h], [0, y, h / 2], [190, 200, 200], WALL, 0)
    jitter = rng.uniform(-0.15, 0.15, size=2)
    box([1.0, 0.6, 0.05], [0.3 + jitter[0], 0.2 + jitter[1], 0.72], [120, 70, 30], TABLE, 1)
    for lx in (-0.45, 0.45):
        for ly in (-0.25, 0.25):
            box([0.05, 0.05, 0.7], [0.3 + jitter[0] + lx, 0.2 + jitter[1] + ly, 0.35], [100, 60, 25], TABLE, 1)
    box([0.45, 0.45, 0.45], [-0.6, -0.5, 0.225], [30, 60, 160], CHAIR, 2)
    box([0.5, 0.4, 1.2], [sx / 2 - 0.25, -sy / 2 + 0.2, 0.6], [200, 180, 60], CABINET, 3)

    verts, faces, cols, sem, inst = [], [], [], [], []
    off = 0
    for m, c, s, i in parts:
        verts.append(np.asarray(m.vertices))
        faces.append(np.asarray(m.faces) + off)
        off += len(m.vertices)
        nf = len(m.faces)
        cols.append(np.tile(np.asarray(c, np.uint8), (nf, 1)))
        sem.append(np.full(nf, s, np.int64))
        inst.append(np.full(nf, i, np.int64))
    return TinyRoom(
        vertices=np.concatenate(verts).astype(np.float32),
        faces=np.concatenate(faces).astype(np.int64),
        face_colors=np.concatenate(cols),
        face_semantic=np.concatenate(sem),
        face_instance=np.concatenate(inst),
        instances={1: TABLE, 2: CHAIR, 3: CABINET},
        name=f"tiny{seed}",
    )


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) at `eye` looking at `target`, Z up."""
    f = target - eye
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([r, d, f], axis=1)
    pose[:3, 3] = eye
    return pose


def orbit_poses(n: int, radius: float = 0.6, height: float = 1.5) -> np.ndarray:
    """n poses walking a circle and looking outward-down at the room, float64 [n,4,4]."""
    out = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height])
        tgt = np.array([2.0 * np.cos(a + 0.6), 2.0 * np.sin(a + 0.6), 0.5])
        out.append(look_at(eye, tgt))
    return np.stack(out)


def intrinsic_for(width: int, height: int) -> np.ndarray:
    """ScanNet-like depth intrinsic (577.9 px focal at 640x480) scaled to width x height."""
    s = width / 640.0
    return np.array([[577.87 * s, 0, width / 2 - 0.5], [0, 577.87 * s, height / 2 - 0.5], [0, 0, 1.0]])


class BoxRenderer:
    """Ray-cast depth (camera z, metres), face colours and labels of a TinyRoom."""

    def __init__(self, room: TinyRoom, intrinsic: np.ndarray, width: int, height: int) -> None:
        self.room, self.k, self.w, self.h = room, intrinsic, width, height
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3c.Tensor(room.vertices.astype(np.float32)), o3c.Tensor(room.faces.astype(np.uint32))
        )

    def render(self, pose: np.ndarray) -> Frame:
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3c.Tensor(self.k), o3c.Tensor(np.linalg.inv(pose)), self.w, self.h
        )
        ans = self.scene.cast_rays(rays)
        t = ans["t_hit"].numpy()
        dirs = rays.numpy()[..., 3:]
        z = t * (dirs @ pose[:3, 2])
        hit = np.isfinite(z)
        prim = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), 0)
        depth = np.where(hit, z, 0).astype(np.float32)
        color = np.where(hit[..., None], self.room.face_colors[prim], 0).astype(np.uint8)
        sem = np.where(hit, self.room.face_semantic[prim], -100)
        inst = np.where(hit, self.room.face_instance[prim], 0)
        return Frame(color=color, depth=depth, semantic=sem, instance=inst)


def tiny_sequence(room: TinyRoom, n: int = 24, width: int = 80, height: int = 60) -> InMemorySequence:
    """An in-memory rendered sequence of `n` frames of `room`."""
    k = intrinsic_for(width, height)
    poses = orbit_poses(n)
    r = BoxRenderer(room, k, width, height)
    frames = [r.render(p) for p in poses]
    return InMemorySequence(k, poses, frames, width, height, name=room.name)


def write_tiny_scan(root, name: str = "scene0000_00", seed: int = 0, n: int = 12, width: int = 80, height: int = 60):
    """Write a TinyRoom and its rendered frames as a ScanNet scan under root/scans/name.

    Returns (room, sequence, scan_dir)."""
    from pathlib import Path

    from insconv.data.datasets.scannet_write import write_scannet_frames, write_scannet_mesh

    room = tiny_room(seed)
    seq = tiny_sequence(room, n, width, height)
    d = Path(root) / "scans" / name
    write_scannet_mesh(d, room, "office")
    write_scannet_frames(d, seq.intrinsic, width, height, iter(seq))
    return room, seq, d
