"""The labelled room mesh (`RoomMesh`) and the builder that accumulates its labelled faces."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from insconv.data.synth.geometry import rotate_2d


@dataclass
class RoomMesh:
    """A labelled room mesh.

    vertices [V,3] float32 metres (Z up, world); faces [F,3] int64; face_colors [F,3] uint8;
    face_semantic [F] int64 ScanNet-20 index, -100 = ignore (ceiling); face_instance [F] int64,
    0 = stuff / none, > 0 object id; instances: object id -> ScanNet-20 class.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_colors: np.ndarray
    face_semantic: np.ndarray
    face_instance: np.ndarray
    instances: dict[int, int]
    name: str


class MeshBuilder:
    def __init__(self) -> None:
        self.v: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.c: list[np.ndarray] = []
        self.sem: list[np.ndarray] = []
        self.inst: list[np.ndarray] = []
        self.nv = 0

    def add(self, verts, faces, colors, label: int, instance: int) -> None:
        verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if len(faces) == 0:
            return
        colors = np.asarray(colors, dtype=np.uint8)
        if colors.ndim == 1:
            colors = np.broadcast_to(colors, (len(faces), 3))
        self.v.append(verts)
        self.f.append(faces + self.nv)
        self.c.append(np.ascontiguousarray(colors, dtype=np.uint8))
        self.sem.append(np.full(len(faces), label, dtype=np.int64))
        self.inst.append(np.full(len(faces), instance, dtype=np.int64))
        self.nv += len(verts)

    def quad(self, p0, p1, p2, p3, normal, color, label: int, instance: int = 0) -> None:
        q = np.array([p0, p1, p2, p3], dtype=np.float64)
        faces = np.array([[0, 1, 2], [0, 2, 3]])
        if np.dot(np.cross(q[1] - q[0], q[2] - q[0]), normal) < 0:
            faces = faces[:, ::-1]
        self.add(q, faces, color, label, instance)

    def build(self, instances: dict[int, int], name: str) -> RoomMesh:
        return RoomMesh(
            vertices=np.concatenate(self.v).astype(np.float32),
            faces=np.concatenate(self.f).astype(np.int64),
            face_colors=np.concatenate(self.c).astype(np.uint8),
            face_semantic=np.concatenate(self.sem),
            face_instance=np.concatenate(self.inst),
            instances=dict(instances),
            name=name,
        )


_BOX_FACES = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
     [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]]
)  # fmt: skip


def box_mesh(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box [8,3] vertices and [12,3] outward faces between corners lo and hi."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array(
        [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
         [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=np.float64
    )  # fmt: skip
    return v, _BOX_FACES.copy()


def place_local(verts_local: np.ndarray, center: np.ndarray, yaw: float, z0: float) -> np.ndarray:
    """Local (x width, y depth, z up from 0) -> world: rotate by yaw about z, translate."""
    out = np.empty_like(verts_local, dtype=np.float64)
    out[:, :2] = rotate_2d(verts_local[:, :2], yaw) + center
    out[:, 2] = verts_local[:, 2] + z0
    return out
