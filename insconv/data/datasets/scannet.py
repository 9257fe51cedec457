"""ScanNet v2 on-disk layout: the reader (real ScanNet and our synthetic rooms written in its
layout by :mod:`insconv.data.datasets.scannet_write`).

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
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from insconv.data.datasets.images import read_image, resize_image
from insconv.data.datasets.ply import ply_mesh, read_ply, vertex_normals
from insconv.data.datasets.sens import SensFrames
from insconv.data.labels import (
    IGNORE_INDEX,
    THING_CLASSES,
    nyu40_to_scannet20,
)
from insconv.data.recon.tsdf import MeshLabeler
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
                inst = resize_image(read_image(ipath, "instance").astype(np.int64), self.width, self.height,
                                    Image.NEAREST)
                inst = np.where(np.isin(sem, THING_CLASSES), inst, 0)
        return check_frame(Frame(color, depth, sem, inst), self.width, self.height, str(dpath))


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
