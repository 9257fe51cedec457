"""ScanNet v2 on-disk layout: writer (for synthetic rooms) and reader (ours and real ScanNet).

Layout under a data set root::

    scans/<scene>/<scene>_vh_clean_2.ply                  mesh, vertex x,y,z,red,green,blue,alpha
    scans/<scene>/<scene>_vh_clean_2.labels.ply           same + vertex `label` (NYU40 id)
    scans/<scene>/<scene>_vh_clean_2.0.010000.segs.json   {"segIndices": [V]}
    scans/<scene>/<scene>.aggregation.json                {"segGroups": [{objectId, label, segments}]}
    scans/<scene>/<scene>.txt                             "key = value" scan metadata
    scans/<scene>/{color/<i>.jpg, depth/<i>.png, pose/<i>.txt, intrinsic/*.txt}  SensReader export
    scans/<scene>/{label-filt,instance-filt}/<i>.png      per-frame 2D labels (optional)
    scannetv2_train.txt, scannetv2_val.txt                split files (also Tasks/Benchmark/)
    scannetv2-labels.combined.tsv                         raw category -> nyu40id (real ScanNet)

Semantic labels: with the tsv, a vertex's NYU40 id comes from its aggregation group's raw
category; without it, from the `label` property of the labels PLY. NYU40 -> ScanNet-20 via
`insconv.data.labels`. Instance id = objectId + 1 for vertices of thing classes, else 0.
"""

from __future__ import annotations

import csv
import json
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from PIL import Image

from insconv.data.labels import (
    IGNORE_INDEX,
    SCANNET20_CLASSES,
    SCANNET20_COLORS,
    THING_CLASSES,
    colorize,
    instance_colors,
    nyu40_to_scannet20,
    scannet20_to_nyu40,
)
from insconv.data.ply import ply_mesh, read_ply, vertex_normals, write_ply
from insconv.data.reconstruct import MeshLabeler
from insconv.data.scene import (
    Frame,
    FrameSequence,
    Scene,
    check_frame,
    check_intrinsic,
    check_pose,
)

# --------------------------------------------------------------------------------------------
# small readers
# --------------------------------------------------------------------------------------------


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise ValueError(f"{path}: missing file")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: invalid JSON ({e})") from None


def read_matrix(path: str | Path, shape: tuple[int, int] = (4, 4), field: str = "matrix") -> np.ndarray:
    """A whitespace-separated float matrix text file (SensReader export) as float64 `shape`."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: missing file")
    try:
        vals = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: field '{field}' is not numeric") from None
    if vals.size != shape[0] * shape[1]:
        raise ValueError(f"{path}: field '{field}' must have {shape[0]}x{shape[1]} values, got {vals.size}")
    return vals.reshape(shape)


def write_matrix(path: str | Path, m: np.ndarray) -> None:
    """Write a matrix the way SensReader does (one row per line, '%f')."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        for row in np.asarray(m, dtype=np.float64):
            f.write(" ".join(f"{x:f}" for x in row) + "\n")


def read_scan_info(path: str | Path) -> dict[str, str]:
    """The `<scene>.txt` metadata file as a dict of strings."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: missing file")
    out = {}
    for ln in path.read_text(errors="replace").splitlines():
        if "=" in ln:
            k, v = ln.split("=", 1)
            out[k.strip()] = v.strip()
    return out


def axis_alignment(info: dict[str, str], path: Path | str = "<scene>.txt") -> np.ndarray:
    """The scan's `axisAlignment` 4x4 (identity when absent)."""
    if "axisAlignment" not in info:
        return np.eye(4)
    try:
        m = np.array(info["axisAlignment"].split(), dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: field 'axisAlignment' is not numeric") from None
    if m.size != 16 or not np.isfinite(m).all():
        raise ValueError(f"{path}: field 'axisAlignment' must be 16 finite numbers")
    return m.reshape(4, 4)


@dataclass
class LabelMap:
    """`scannetv2-labels.combined.tsv`: raw category -> nyu40id and ScanNet label id -> nyu40id."""

    raw_to_nyu40: dict[str, int]
    id_to_nyu40: dict[int, int]

    @classmethod
    def read(cls, path: str | Path) -> LabelMap:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"{path}: missing file")
        raw, ids = {}, {}
        with open(path, newline="") as f:
            rd = csv.DictReader(f, delimiter="\t")
            for col in ("raw_category", "nyu40id"):
                if col not in (rd.fieldnames or []):
                    raise ValueError(f"{path}: missing column '{col}'")
            for i, row in enumerate(rd, start=2):
                try:
                    n = int(row["nyu40id"])
                except (TypeError, ValueError):
                    raise ValueError(f"{path}: line {i}: field 'nyu40id' is not an integer") from None
                if not 0 <= n <= 40:
                    raise ValueError(f"{path}: line {i}: field 'nyu40id' = {n} outside 0..40")
                raw[row["raw_category"]] = n
                if row.get("id", "").strip().isdigit():
                    ids[int(row["id"])] = n
        return cls(raw, ids)

    def ids_to_nyu40(self, ids: np.ndarray) -> np.ndarray:
        """Map ScanNet label ids (2D label-filt values) to NYU40 ids; unknown -> 0."""
        lut_n = max(max(self.id_to_nyu40, default=0), int(ids.max(initial=0))) + 1
        lut = np.zeros(lut_n, np.int64)
        for k, v in self.id_to_nyu40.items():
            lut[k] = v
        return lut[np.clip(ids, 0, lut_n - 1)]


def _check_nyu40(ids: np.ndarray, path: Path, field: str) -> np.ndarray:
    ids = np.asarray(ids).astype(np.int64)
    bad = (ids < 0) | (ids > 40)
    if bad.any():
        raise ValueError(f"{path}: field '{field}' has NYU40 id {int(ids[bad][0])} outside 0..40")
    return ids


# --------------------------------------------------------------------------------------------
# mesh-level reader
# --------------------------------------------------------------------------------------------


def scan_files(scene_dir: str | Path) -> dict[str, Path]:
    """Paths of the ScanNet files of one scan folder, by role."""
    d = Path(scene_dir)
    s = d.name
    return {
        "mesh": d / f"{s}_vh_clean_2.ply",
        "labels": d / f"{s}_vh_clean_2.labels.ply",
        "segs": d / f"{s}_vh_clean_2.0.010000.segs.json",
        "aggregation": d / f"{s}.aggregation.json",
        "info": d / f"{s}.txt",
    }


@dataclass
class ScanNetMesh:
    """A labelled scan mesh. vertices float32 [V,3] m; faces int64 [F,3]; colors uint8 [V,3];
    semantic int64 [V] ScanNet-20 / -100; instance int64 [V] (0 none); segments int64 [V]."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    segments: np.ndarray
    name: str
    axis_alignment: np.ndarray

    def to_scene(self) -> Scene:
        """The vertices as a point `Scene` with area-weighted normals."""
        return Scene(
            coords=self.vertices,
            colors=self.colors,
            semantic=self.semantic,
            instance=self.instance,
            normals=vertex_normals(self.vertices, self.faces),
            name=self.name,
        )

    def labeler(self, tolerance: float):
        """Per-vertex `MeshLabeler` for label transfer to reconstructed voxels."""
        return MeshLabeler(self.vertices, self.faces, self.semantic, self.instance, tolerance, per_vertex=True)


def read_scannet_mesh(
    scene_dir: str | Path,
    label_map: LabelMap | None = None,
    labels: bool = True,
    align: bool = False,
) -> ScanNetMesh:
    """Read one scan folder's mesh and labels.

    label_map: from the tsv; when given, semantics come from aggregation raw categories.
    labels: False for unlabelled scans (test split): semantic -100, instance 0.
    align: apply `axisAlignment` from `<scene>.txt` to the vertices.
    """
    files = scan_files(scene_dir)
    ply = read_ply(files["mesh"])
    xyz, faces, colors = ply_mesh(files["mesh"], ply)
    if colors is None:
        raise ValueError(f"{files['mesh']}: element 'vertex' has no property 'red'/'green'/'blue'")
    nv = len(xyz)
    info = read_scan_info(files["info"]) if files["info"].is_file() else {}
    align_m = axis_alignment(info, files["info"])
    if align:
        xyz = (xyz.astype(np.float64) @ align_m[:3, :3].T + align_m[:3, 3]).astype(np.float32)
    semantic = np.full(nv, IGNORE_INDEX, np.int64)
    instance = np.zeros(nv, np.int64)
    segments = np.zeros(nv, np.int64)
    if labels:
        seg = _read_json(files["segs"])
        if not isinstance(seg, dict) or "segIndices" not in seg:
            raise ValueError(f"{files['segs']}: missing field 'segIndices'")
        try:
            segments = np.asarray(seg["segIndices"], dtype=np.int64)
        except (TypeError, ValueError):
            raise ValueError(f"{files['segs']}: field 'segIndices' must be a list of integers") from None
        if segments.shape != (nv,):
            raise ValueError(
                f"{files['segs']}: field 'segIndices' has {segments.size} entries, mesh has {nv} vertices"
            )
        agg = _read_json(files["aggregation"])
        groups = agg.get("segGroups") if isinstance(agg, dict) else None
        if not isinstance(groups, list):
            raise ValueError(f"{files['aggregation']}: missing field 'segGroups'")
        obj = np.full(nv, -1, np.int64)
        nyu_from_groups = np.zeros(nv, np.int64)
        uniq, inv = np.unique(segments, return_inverse=True)
        for gi, g in enumerate(groups):
            try:
                oid = int(g["objectId"])
                segs = np.asarray(g["segments"], dtype=np.int64).reshape(-1)
                lab = str(g["label"])
            except (KeyError, TypeError, ValueError):
                raise ValueError(
                    f"{files['aggregation']}: segGroups[{gi}] needs fields 'objectId', 'segments', 'label'"
                ) from None
            if oid < 0:
                raise ValueError(f"{files['aggregation']}: segGroups[{gi}] field 'objectId' is negative")
            unknown = np.setdiff1d(segs, uniq)
            if unknown.size:
                raise ValueError(f"{files['aggregation']}: segGroups[{gi}] field 'segments' names segment ids "
                                 f"not in {files['segs'].name}: {unknown[:5].tolist()}")  # fmt: skip
            member = np.isin(uniq, segs)[inv]
            obj[member] = oid
            if label_map is not None:
                nyu_from_groups[member] = label_map.raw_to_nyu40.get(lab, 0)
        if label_map is not None:
            nyu = nyu_from_groups
        else:
            lply = read_ply(files["labels"])
            lv = lply.elements.get("vertex", {})
            if "label" not in lv:
                raise ValueError(f"{files['labels']}: element 'vertex' has no property 'label'")
            if len(lv["label"]) != nv:
                raise ValueError(
                    f"{files['labels']}: field 'label' has {len(lv['label'])} vertices, mesh has {nv}"
                )
            nyu = _check_nyu40(lv["label"], files["labels"], "label")
        semantic = nyu40_to_scannet20(nyu)
        thing = np.isin(semantic, THING_CLASSES) & (obj >= 0)
        instance = np.where(thing, obj + 1, 0)
    return ScanNetMesh(
        vertices=xyz, faces=faces, colors=colors, semantic=semantic, instance=instance,
        segments=segments, name=Path(scene_dir).name, axis_alignment=align_m,
    )  # fmt: skip


def read_scannet_scene(scene_dir: str | Path, label_map: LabelMap | None = None, **kw: Any) -> Scene:
    """The mesh vertices of one scan as a labelled point `Scene` (see `read_scannet_mesh`)."""
    return read_scannet_mesh(scene_dir, label_map, **kw).to_scene()


# --------------------------------------------------------------------------------------------
# frames
# --------------------------------------------------------------------------------------------


def read_image(path: Path, field: str) -> np.ndarray:
    if not path.is_file():
        raise ValueError(f"{path}: missing file")
    try:
        with Image.open(path) as im:
            im.load()
            return np.array(im)
    except (OSError, SyntaxError, ValueError) as e:
        raise ValueError(f"{path}: field '{field}' is not a readable image ({e})") from None


FRAME_FILES = (("pose", ".txt"), ("depth", ".png"), ("color", ".jpg"))
"""Per-frame files of an exported scan: folder and extension (``<folder>/<frame id><ext>``)."""


def _frame_ids(folder: Path, ext: str) -> list[int]:
    ids = []
    for p in folder.glob(f"*{ext}"):
        if re.fullmatch(r"\d+", p.stem):
            ids.append(int(p.stem))
    return sorted(ids)


class ScanNetFrames(FrameSequence):
    """Exported frames of one scan (`color/`, `depth/`, `pose/`, `intrinsic/`, optional
    `label-filt/`, `instance-filt/`). Colour and labels are resampled to the depth size; the
    intrinsic is the depth intrinsic.

    Args:
        scene_dir: the scan folder.
        frame_step: keep every k-th exported frame.
        max_frames: keep at most this many (after the step).
        label_map: maps 2D ScanNet label ids -> NYU40 when given, else PNG values are NYU40 ids.
        depth_shift: depth PNG units per metre.
    """

    def __init__(
        self,
        scene_dir: str | Path,
        frame_step: int = 1,
        max_frames: int | None = None,
        label_map: LabelMap | None = None,
        depth_shift: float = 1000.0,
    ) -> None:
        self.dir = Path(scene_dir)
        self.name = self.dir.name
        if frame_step < 1:
            raise ValueError(f"ScanNetFrames {self.dir}: argument 'frame_step' must be >= 1")
        for sub in ("color", "depth", "pose", "intrinsic"):
            if not (self.dir / sub).is_dir():
                raise ValueError(f"{self.dir / sub}: missing folder")
        self.intrinsic = check_intrinsic(
            read_matrix(self.dir / "intrinsic" / "intrinsic_depth.txt", field="intrinsic"),
            str(self.dir / "intrinsic" / "intrinsic_depth.txt"),
        )
        # a frame with any of its files: one that lacks another is reported when read
        ids = sorted(set().union(*(_frame_ids(self.dir / sub, ext) for sub, ext in FRAME_FILES)))
        ids = ids[::frame_step]
        if max_frames is not None:
            ids = ids[:max_frames]
        self.ids = ids
        self.depth_shift = float(depth_shift)
        self.label_map = label_map
        info_path = self.dir / f"{self.name}.txt"
        info = read_scan_info(info_path) if info_path.is_file() else {}
        if "depthWidth" in info and "depthHeight" in info:
            try:
                self.width, self.height = int(info["depthWidth"]), int(info["depthHeight"])
            except ValueError:
                raise ValueError(f"{info_path}: fields 'depthWidth'/'depthHeight' must be integers") from None
        else:
            first = next((i for i in ids if self._depth_path(i).is_file()), None)
            if first is None:
                self.width = self.height = 0
            else:
                self.height, self.width = read_image(self._depth_path(first), "depth").shape[:2]
        self._has_labels = bool(ids) and bool(_frame_ids(self.dir / "label-filt", ".png"))

    def _pose_path(self, i: int) -> Path:
        return self.dir / "pose" / f"{i}.txt"

    def _depth_path(self, i: int) -> Path:
        return self.dir / "depth" / f"{i}.png"

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def has_labels(self) -> bool:
        return self._has_labels

    def frame_id(self, i: int) -> int:
        return self.ids[self._index(i)]

    def pose(self, i: int) -> np.ndarray:
        fid = self.frame_id(i)
        return check_pose(read_matrix(self._pose_path(fid), field="pose"), str(self._pose_path(fid)))

    def frame(self, i: int) -> Frame:
        fid = self.frame_id(i)
        dpath = self._depth_path(fid)
        d = read_image(dpath, "depth")
        if d.ndim != 2:
            raise ValueError(f"{dpath}: field 'depth' must be a single-channel 16-bit PNG")
        if d.shape != (self.height, self.width):
            raise ValueError(
                f"{dpath}: field 'depth' size mismatch: got {d.shape[1]}x{d.shape[0]}, "
                f"expected {self.width}x{self.height}"
            )
        depth = d.astype(np.float32) / np.float32(self.depth_shift)
        cpath = self.dir / "color" / f"{fid}.jpg"
        color = read_image(cpath, "color")
        if color.ndim != 3 or color.shape[2] < 3:
            raise ValueError(f"{cpath}: field 'color' must be an RGB image")
        color = resize_image(color[..., :3], self.width, self.height, Image.BILINEAR)
        sem = inst = None
        if self._has_labels:
            lpath = self.dir / "label-filt" / f"{fid}.png"
            lab = resize_image(read_image(lpath, "label").astype(np.int64), self.width, self.height, Image.NEAREST)
            if self.label_map is not None:
                lab = self.label_map.ids_to_nyu40(lab)
            sem = nyu40_to_scannet20(_check_nyu40(lab, lpath, "label"))
            ipath = self.dir / "instance-filt" / f"{fid}.png"
            if ipath.is_file():
                inst = resize_image(read_image(ipath, "instance").astype(np.int64), self.width, self.height, Image.NEAREST)
                inst = np.where(np.isin(sem, THING_CLASSES), inst, 0)
        return check_frame(Frame(color, depth, sem, inst), self.width, self.height, str(dpath))


def resize_image(a: np.ndarray, w: int, h: int, resample: int) -> np.ndarray:
    """``a`` ([H,W] or [H,W,C] uint8, or int64 labels) resampled to ``w`` x ``h`` with PIL's ``resample``."""
    if a.shape[:2] == (h, w):
        return a
    if a.dtype == np.int64:
        im = Image.fromarray(a.astype(np.int32), mode="I")
        return np.array(im.resize((w, h), resample)).astype(np.int64)
    return np.array(Image.fromarray(a).resize((w, h), resample))


# --------------------------------------------------------------------------------------------
# writer
# --------------------------------------------------------------------------------------------


def subdivide_faces(
    vertices: np.ndarray, faces: np.ndarray, max_edge: float, max_iter: int = 40
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Longest-edge bisection until no edge exceeds `max_edge` (m), keeping the winding;
    coincident vertices are merged (split edges may leave T-junctions, harmless here).

    Returns vertices float32 [V',3], faces int64 [F',3], parent face index int64 [F'].
    """
    if not max_edge > 0:
        raise ValueError(f"subdivide_faces: argument 'max_edge' must be > 0, got {max_edge}")
    verts = [np.asarray(vertices, np.float64)]
    nv = len(verts[0])
    f = np.asarray(faces, np.int64)
    parent = np.arange(len(f))
    done_f, done_p = [], []
    allv = verts[0]
    for _ in range(max_iter):
        tri = allv[f]
        el = np.linalg.norm(tri - tri[:, [1, 2, 0]], axis=2)  # edge e: corner e -> corner e+1
        longest = el.argmax(axis=1)
        big = el[np.arange(len(f)), longest] > max_edge
        done_f.append(f[~big])
        done_p.append(parent[~big])
        f, parent, longest = f[big], parent[big], longest[big]
        if not len(f):
            break
        rows = np.arange(len(f))
        a, b, c = f[rows, longest], f[rows, (longest + 1) % 3], f[rows, (longest + 2) % 3]
        mid = 0.5 * (allv[a] + allv[b])
        m = nv + np.arange(len(f))
        nv += len(f)
        allv = np.concatenate([allv, mid])
        f = np.concatenate([np.stack([a, m, c], 1), np.stack([m, b, c], 1)])
        parent = np.concatenate([parent, parent])
    done_f.append(f)
    done_p.append(parent)
    fo, po = np.concatenate(done_f), np.concatenate(done_p)
    _, first, inv = np.unique(np.round(allv / 1e-6).astype(np.int64), axis=0, return_index=True,
                              return_inverse=True)  # fmt: skip
    order = np.argsort(po, kind="stable")
    return allv[first].astype(np.float32), inv.reshape(-1)[fo][order], po[order]


def _unshare(room: Any) -> dict[str, np.ndarray]:
    """Per-face attributes -> per-vertex ones by splitting vertices shared by differently
    attributed faces. Returns vertices, faces (same order as the input), colors, semantic, instance."""
    faces = np.asarray(room.faces, np.int64)
    nf = len(faces)
    if nf == 0:
        raise ValueError(f"room {room.name!r}: field 'faces' is empty")
    verts = np.asarray(room.vertices, np.float32)
    if faces.min() < 0 or faces.max() >= len(verts):
        raise ValueError(f"room {room.name!r}: field 'faces' indexes outside 'vertices'")
    fc = np.asarray(room.face_colors, np.uint8)
    fs = np.asarray(room.face_semantic, np.int64)
    fi = np.asarray(room.face_instance, np.int64)
    for f, a in (("face_colors", fc), ("face_semantic", fs), ("face_instance", fi)):
        if len(a) != nf:
            raise ValueError(f"room {room.name!r}: field '{f}' has {len(a)} rows, expected {nf} faces")
    bad = (fs != IGNORE_INDEX) & ((fs < 0) | (fs >= len(SCANNET20_CLASSES)))
    if bad.any():
        raise ValueError(f"room {room.name!r}: field 'face_semantic' has id {int(fs[bad][0])} outside 0..19 / -100")
    if (fi < 0).any():
        raise ValueError(f"room {room.name!r}: field 'face_instance' has negative ids")
    key = np.column_stack(
        [faces.reshape(-1), np.repeat(fc.astype(np.int64), 3, axis=0), np.repeat(fs, 3), np.repeat(fi, 3)]
    )
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    return {
        "vertices": verts[uniq[:, 0]],
        "faces": inv.reshape(nf, 3).astype(np.int64),
        "colors": uniq[:, 1:4].astype(np.uint8),
        "semantic": uniq[:, 4],
        "instance": uniq[:, 5],
    }


def _segments(v: dict[str, np.ndarray], cell: float = 0.5) -> np.ndarray:
    """Over-segmentation: vertices grouped by (instance, class, dominant normal axis, cell)."""
    n = vertex_normals(v["vertices"], v["faces"])
    ax = np.argmax(np.abs(n), axis=1)
    bucket = ax * 2 + (n[np.arange(len(n)), ax] > 0)
    c = np.floor(v["vertices"] / cell).astype(np.int64)
    key = np.column_stack([v["instance"], v["semantic"], bucket, c])
    return np.unique(key, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int64)


SCENE_TYPES = {
    "bedroom": "Bedroom / Hotel",
    "living_room": "Living room / Lounge",
    "office": "Office",
    "kitchen": "Kitchen",
    "bathroom": "Bathroom",
    "classroom": "Classroom",
}


def write_scannet_mesh(
    scene_dir: str | Path, room: Any, scene_type: str | None = None, max_edge: float | None = None
) -> Path:
    """Write a room mesh (RoomMesh fields) as the ScanNet mesh, labels, segments, aggregation
    and `<scene>.txt` files in `scene_dir` (its name is the scene id). Returns `scene_dir`.

    Per-face labels / colours become per-vertex ones (vertices shared by differently labelled
    faces are split). `max_edge` (m): first subdivide long triangles so the vertices sample the
    surface densely, as a ScanNet scan mesh does; None keeps the mesh (faces in input order).
    """
    d = Path(scene_dir)
    d.mkdir(parents=True, exist_ok=True)
    name = d.name
    files = scan_files(d)
    if max_edge is not None:
        sv, sf, parent = subdivide_faces(room.vertices, room.faces, max_edge)
        room = SimpleNamespace(vertices=sv, faces=sf, face_colors=np.asarray(room.face_colors)[parent],
                               face_semantic=np.asarray(room.face_semantic)[parent],
                               face_instance=np.asarray(room.face_instance)[parent],
                               instances=getattr(room, "instances", {}), name=room.name)  # fmt: skip
    v = _unshare(room)
    x, y, z = v["vertices"].T
    r, g, b = v["colors"].T
    alpha = np.full(len(x), 255, np.uint8)
    write_ply(files["mesh"], {"x": x, "y": y, "z": z, "red": r, "green": g, "blue": b, "alpha": alpha},
              v["faces"], comments=["insconv synthetic room"])  # fmt: skip
    nyu = scannet20_to_nyu40(v["semantic"]).astype(np.uint16)
    pal = np.zeros((len(x), 3), np.uint8)
    ok = v["semantic"] >= 0
    pal[ok] = SCANNET20_COLORS[v["semantic"][ok]]
    write_ply(files["labels"], {"x": x, "y": y, "z": z, "red": pal[:, 0], "green": pal[:, 1],
              "blue": pal[:, 2], "alpha": alpha, "label": nyu}, v["faces"],
              comments=["insconv synthetic room"])  # fmt: skip
    seg = _segments(v)
    files["segs"].write_text(
        json.dumps({"params": {"kThresh": "0.01", "segMinVerts": "20"}, "sceneId": name,
                    "segIndices": seg.tolist()})
    )  # fmt: skip
    groups = []
    inst_ids = sorted(int(i) for i in np.unique(v["instance"]) if i > 0)
    instances = dict(getattr(room, "instances", {}) or {})
    for i in inst_ids:
        m = v["instance"] == i
        cls = instances.get(i)
        if cls is None:
            vals, cnt = np.unique(v["semantic"][m], return_counts=True)
            cls = int(vals[np.argmax(cnt)])
        groups.append({"id": len(groups), "objectId": i - 1, "segments": np.unique(seg[m]).tolist(),
                       "label": SCANNET20_CLASSES[cls] if cls >= 0 else "unknown"})  # fmt: skip
    next_obj = (inst_ids[-1] if inst_ids else 0)
    for cls in sorted(int(c) for c in np.unique(v["semantic"][(v["instance"] == 0) & ok])):
        m = (v["instance"] == 0) & (v["semantic"] == cls)
        groups.append({"id": len(groups), "objectId": next_obj, "segments": np.unique(seg[m]).tolist(),
                       "label": SCANNET20_CLASSES[cls]})  # fmt: skip
        next_obj += 1
    files["aggregation"].write_text(
        json.dumps({"sceneId": f"scannet.{name}", "appId": "insconv.synthetic.v1", "segGroups": groups,
                    "segmentsFile": f"scannet.{files['segs'].name}"})
    )  # fmt: skip
    info = {"axisAlignment": " ".join(f"{x:f}" for x in np.eye(4).reshape(-1)),
            "sceneType": SCENE_TYPES.get(scene_type or "", scene_type or "Misc.")}  # fmt: skip
    _update_info(files["info"], info)
    return d


def _update_info(path: Path, values: dict[str, Any]) -> None:
    info = read_scan_info(path) if path.is_file() else {}
    info.update({k: str(v) for k, v in values.items()})
    path.write_text("".join(f"{k} = {info[k]}\n" for k in sorted(info)))


def write_scannet_frames(
    scene_dir: str | Path,
    intrinsic: np.ndarray,
    width: int,
    height: int,
    frames: Iterable[tuple[np.ndarray, Frame]],
    depth_shift: float = 1000.0,
    jpeg_quality: int = 95,
) -> int:
    """Write posed frames as SensReader's export does (plus label-filt / instance-filt PNGs when
    frames carry labels). `frames` yields (pose_c2w [4,4], frame); returns the frame count.
    PNGs use zlib level 1 (lossless; 3x faster to write than the default, ~15 % larger)."""
    d = Path(scene_dir)
    k = check_intrinsic(intrinsic, f"{d}: intrinsic")
    for sub in ("color", "depth", "pose", "intrinsic"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    k4 = np.eye(4)
    k4[:3, :3] = k
    for f in ("intrinsic_color.txt", "intrinsic_depth.txt"):
        write_matrix(d / "intrinsic" / f, k4)
    for f in ("extrinsic_color.txt", "extrinsic_depth.txt"):
        write_matrix(d / "intrinsic" / f, np.eye(4))
    n = 0
    for i, (pose, fr) in enumerate(frames):
        where = f"{d.name} frame {i}"
        pose = check_pose(pose, where)
        check_frame(fr, width, height, where)
        Image.fromarray(fr.color).save(d / "color" / f"{i}.jpg", quality=jpeg_quality)
        dm = np.where(np.isfinite(fr.depth), fr.depth, 0) * depth_shift
        Image.fromarray(np.clip(np.rint(dm), 0, 65535).astype(np.uint16)).save(d / "depth" / f"{i}.png", compress_level=1)
        write_matrix(d / "pose" / f"{i}.txt", pose)
        if fr.semantic is not None:
            (d / "label-filt").mkdir(exist_ok=True)
            nyu = scannet20_to_nyu40(fr.semantic).astype(np.uint16)
            Image.fromarray(nyu).save(d / "label-filt" / f"{i}.png", compress_level=1)
        if fr.instance is not None:
            (d / "instance-filt").mkdir(exist_ok=True)
            if fr.instance.max(initial=0) > 65535 or fr.instance.min(initial=0) < 0:
                raise ValueError(f"{where}: field 'instance' ids must be in 0..65535")
            Image.fromarray(fr.instance.astype(np.uint16)).save(d / "instance-filt" / f"{i}.png", compress_level=1)
        n += 1
    info_path = d / f"{d.name}.txt"
    _update_info(info_path, {
        "colorWidth": width, "colorHeight": height, "depthWidth": width, "depthHeight": height,
        "fx_color": k[0, 0], "fy_color": k[1, 1], "mx_color": k[0, 2], "my_color": k[1, 2],
        "fx_depth": k[0, 0], "fy_depth": k[1, 1], "mx_depth": k[0, 2], "my_depth": k[1, 2],
        "numColorFrames": n, "numDepthFrames": n, "numIMUmeasurements": 0,
    })  # fmt: skip
    return n


def write_split(root: str | Path, split: str, names: Iterable[str]) -> Path:
    """Write `scannetv2_<split>.txt` (one scene per line) under `root`."""
    p = Path(root) / f"scannetv2_{split}.txt"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text("".join(f"{n}\n" for n in names))
    return p


# --------------------------------------------------------------------------------------------
# data set
# --------------------------------------------------------------------------------------------


class ScanNetDataset:
    """A ScanNet v2 root (real or synthetic).

    Args:
        root: folder holding `scans/` (and `scans_test/`), split files, optional tsv.
        split: 'train' | 'val' | 'test' | None (all scans found).
        use_tsv: map labels via `scannetv2-labels.combined.tsv` when it exists.
    """

    TSV = "scannetv2-labels.combined.tsv"

    def __init__(self, root: str | Path, split: str | None = None, use_tsv: bool = True) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise ValueError(f"{self.root}: missing data set folder")
        tsv = self.root / self.TSV
        self.label_map = LabelMap.read(tsv) if use_tsv and tsv.is_file() else None
        self.split = split
        if split is None:
            self.names = sorted(
                p.name for sub in ("scans", "scans_test") if (self.root / sub).is_dir()
                for p in (self.root / sub).iterdir() if p.is_dir()
            )  # fmt: skip
        else:
            self.names = read_split(self.root, split)

    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self) -> Iterator[str]:
        return iter(self.names)

    def scan_dir(self, name: str) -> Path:
        for sub in ("scans", "scans_test"):
            p = self.root / sub / name
            if p.is_dir():
                return p
        raise ValueError(f"{self.root / 'scans' / name}: missing scan folder")

    def mesh(self, name: str, **kw: Any) -> ScanNetMesh:
        d = self.scan_dir(name)
        kw.setdefault("labels", d.parent.name != "scans_test")
        return read_scannet_mesh(d, self.label_map, **kw)

    def scene(self, name: str, **kw: Any) -> Scene:
        return self.mesh(name, **kw).to_scene()

    def frames(self, name: str, **kw: Any) -> FrameSequence:
        kw.setdefault("label_map", self.label_map)
        seq = scan_frames(self.scan_dir(name), **kw)
        if seq is None:
            d = self.scan_dir(name)
            raise ValueError(f"{d}: no frames (neither exported pose/ color/ depth/ folders nor {d.name}.sens)")
        return seq


def scan_frames(scan_dir: str | Path, frame_step: int = 1, max_frames: int | None = None,
                label_map: LabelMap | None = None) -> FrameSequence | None:
    """The posed RGB-D frames of a scan folder: its exported frames (``pose/``, ``color/``,
    ``depth/``, ``intrinsic/``; with labels when ``label-filt/`` exists) when present, else its
    ``<scene>.sens`` stream (no labels), else None."""
    from insconv.data.sens import SensFrames  # sens builds on this module (resize_image)

    scan_dir = Path(scan_dir)
    if (scan_dir / "pose").is_dir():
        return ScanNetFrames(scan_dir, frame_step=frame_step, max_frames=max_frames, label_map=label_map)
    sens = scan_dir / f"{scan_dir.name}.sens"
    if sens.is_file():
        return SensFrames(sens, frame_step=frame_step, max_frames=max_frames)
    return None


def read_split(root: str | Path, split: str) -> list[str]:
    """Scene names of `scannetv2_<split>.txt` in `root` or `root/Tasks/Benchmark`."""
    root = Path(root)
    for p in (root / f"scannetv2_{split}.txt", root / "Tasks" / "Benchmark" / f"scannetv2_{split}.txt"):
        if p.is_file():
            names = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
            for n in names:
                if not re.fullmatch(r"[\w.-]+", n):
                    raise ValueError(f"{p}: invalid scene name {n!r}")
            return names
    raise ValueError(f"{root / f'scannetv2_{split}.txt'}: missing split file")


# --------------------------------------------------------------------------------------------
# inspection
# --------------------------------------------------------------------------------------------


def scene_colors(scene: Scene, mode: str) -> np.ndarray:
    """RGB uint8 [N,3] of a scene by `mode`: 'rgb', 'semantic' (ScanNet palette) or 'instance'."""
    if mode == "rgb":
        return scene.colors
    if mode == "semantic":
        return colorize(scene.semantic)
    if mode == "instance":
        return instance_colors(scene.instance)
    raise ValueError(f"scene_colors: argument 'mode' must be 'rgb', 'semantic' or 'instance', got {mode!r}")


def write_scene_ply(path: str | Path, scene: Scene, mode: str = "rgb") -> Path:
    """Write a scene's points as a coloured binary PLY (x,y,z,red,green,blue[,nx,ny,nz],label,instance)."""
    c = scene_colors(scene, mode)
    props: dict[str, np.ndarray] = {"x": scene.coords[:, 0], "y": scene.coords[:, 1], "z": scene.coords[:, 2],
                                    "red": c[:, 0], "green": c[:, 1], "blue": c[:, 2]}  # fmt: skip
    if scene.normals is not None:
        props.update(nx=scene.normals[:, 0], ny=scene.normals[:, 1], nz=scene.normals[:, 2])
    props["label"] = scene.semantic.astype(np.int32)
    props["instance"] = scene.instance.astype(np.int32)
    write_ply(path, props, None, comments=[f"insconv scene {scene.name} coloured by {mode}"])
    return Path(path)
