"""SceneNN reader (public layout of hkust-vgd/scenenn).

Layout under a root::

    <id>/<id>.ply            mesh; vertex x,y,z,(nx,ny,nz),red,green,blue,(alpha),label
    <id>/<id>.xml            <annotation><label id=".." nyu_class=".." text=".." .../>...</annotation>
    <id>/trajectory.log      camera-to-world poses, Redwood format (or trajectory/<id>_trajectory.log)
    <id>/depth/depthNNNNN.png, <id>/image/imageNNNNN.png   frames extracted from the .oni
                             (1-based: log entry k is frame k+1), depth uint16 mm

A vertex's `label` is an annotation id of the XML; its `nyu_class` (NYU40 class name) gives
the NYU40 id, mapped to ScanNet-20 via `insconv.data.labels`. Instance ids are the 1-based order
of the labels in the XML (0 for stuff classes and unannotated vertices).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from functools import partial
from pathlib import Path

import numpy as np
from PIL import Image

from insconv.data.cache import BatchReport, CacheParams, build_scene_cache, is_fresh, run_batch
from insconv.data.datasets.images import read_image
from insconv.data.datasets.ply import ply_mesh, read_ply
from insconv.data.datasets.scannet import ScanNetMesh
from insconv.data.labels import THING_CLASSES, nyu40_to_scannet20
from insconv.data.scene import Frame, FrameSequence, Scene, check_frame, check_intrinsic, check_pose

# NYU40 class names, index = NYU40 id (0 = unannotated).
NYU40_CLASSES: tuple[str, ...] = (
    "unannotated", "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window",
    "bookshelf", "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow",
    "mirror", "floor mat", "clothes", "ceiling", "books", "refridgerator", "television", "paper",
    "towel", "shower curtain", "box", "whiteboard", "person", "night stand", "toilet", "sink", "lamp",
    "bathtub", "bag", "otherstructure", "otherfurniture", "otherprop",
)  # fmt: skip
_ALIASES = {"refrigerator": 24, "fridge": 24, "prop": 40, "nightstand": 32, "tv": 25, "unknown": 0}
_NAME_TO_NYU40 = {n.replace(" ", ""): i for i, n in enumerate(NYU40_CLASSES)} | _ALIASES

# Asus Xtion PRO depth intrinsics used by SceneNN (640x480).
SCENENN_INTRINSIC = np.array([[544.47329, 0.0, 320.0], [0.0, 544.47329, 240.0], [0.0, 0.0, 1.0]])


def nyu40_id(name: str) -> int:
    """NYU40 id of a class name (case / space / '_' insensitive; unknown names -> 0)."""
    key = name.strip().lower().replace("_", "").replace(" ", "")
    return _NAME_TO_NYU40.get(key, 0)


def read_scenenn_xml(path: str | Path) -> list[tuple[int, int, str]]:
    """Annotations of a SceneNN `<id>.xml` as (label id, NYU40 id, text) in file order."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: missing file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ValueError(f"{path}: invalid XML ({e})") from None
    out = []
    for i, el in enumerate(root.iter("label")):
        lid = el.get("id")
        if lid is None or not lid.strip().lstrip("-").isdigit():
            raise ValueError(f"{path}: <label> #{i} field 'id' must be an integer, got {lid!r}")
        name = el.get("nyu_class") or el.get("text") or ""
        out.append((int(lid), nyu40_id(name), el.get("text", "")))
    return out


def read_scenenn_mesh(scene_dir: str | Path) -> ScanNetMesh:
    """Mesh and labels of one SceneNN scene folder (per-vertex labels, like ScanNet)."""
    d = Path(scene_dir)
    ply_path, xml_path = d / f"{d.name}.ply", d / f"{d.name}.xml"
    ply = read_ply(ply_path)
    xyz, faces, colors = ply_mesh(ply_path, ply)
    if colors is None:
        raise ValueError(f"{ply_path}: element 'vertex' has no property 'red'/'green'/'blue'")
    v = ply.elements["vertex"]
    if "label" not in v:
        raise ValueError(f"{ply_path}: element 'vertex' has no property 'label'")
    lab = np.asarray(v["label"]).astype(np.int64)
    ann = read_scenenn_xml(xml_path)
    ids = np.array([a[0] for a in ann], np.int64)
    nyu = np.array([a[1] for a in ann], np.int64)
    known = np.zeros(len(lab), bool)
    idx = np.zeros(len(lab), np.int64)
    if len(ids):
        order = np.argsort(ids, kind="stable")
        pos = np.clip(np.searchsorted(ids[order], lab), 0, len(ids) - 1)
        known = ids[order][pos] == lab
        idx = order[pos]
    semantic = nyu40_to_scannet20(np.where(known, nyu[idx] if len(ids) else 0, 0))
    instance = np.where(known & np.isin(semantic, THING_CLASSES), idx + 1, 0).astype(np.int64)
    return ScanNetMesh(vertices=xyz, faces=faces, colors=colors, semantic=semantic, instance=instance,
                       segments=np.where(known, idx, -1).astype(np.int64), name=d.name,
                       axis_alignment=np.eye(4))  # fmt: skip


def read_scenenn_scene(scene_dir: str | Path) -> Scene:
    """The mesh vertices of one SceneNN scene as a labelled point `Scene`."""
    return read_scenenn_mesh(scene_dir).to_scene()


def read_trajectory_log(path: str | Path) -> np.ndarray:
    """Redwood `trajectory.log`: blocks of one metadata line + 4 matrix rows -> float64 [T,4,4]."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: missing file")
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) % 5:
        raise ValueError(f"{path}: field 'trajectory' has {len(lines)} lines, not a multiple of 5")
    try:
        mats = np.array([lines[i + 1 : i + 5] for i in range(0, len(lines), 5)], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: field 'trajectory' has malformed matrix rows") from None
    if mats.ndim != 3 or mats.shape[1:] != (4, 4):
        raise ValueError(f"{path}: field 'trajectory' matrices must be 4x4")
    return mats


class SceneNNFrames(FrameSequence):
    """Frames of a SceneNN scene extracted from its .oni (depth/, image/) with trajectory.log.

    Args:
        scene_dir: the scene folder. trajectory: log path (default: `<dir>/trajectory.log`, else
            `<root>/trajectory/<id>_trajectory.log`). intrinsic: depth intrinsic [3,3].
        frame_step: keep every k-th frame; max_frames: at most this many.
    """

    def __init__(
        self,
        scene_dir: str | Path,
        trajectory: str | Path | None = None,
        intrinsic: np.ndarray = SCENENN_INTRINSIC,
        frame_step: int = 1,
        max_frames: int | None = None,
        depth_shift: float = 1000.0,
    ) -> None:
        self.dir = Path(scene_dir)
        self.name = self.dir.name
        if trajectory is None:
            trajectory = self.dir / "trajectory.log"
            if not trajectory.is_file():
                trajectory = self.dir.parent / "trajectory" / f"{self.name}_trajectory.log"
        self.traj_path = Path(trajectory)
        self._poses = read_trajectory_log(self.traj_path)
        self.intrinsic = check_intrinsic(intrinsic, f"SceneNNFrames {self.dir}")
        if frame_step < 1:
            raise ValueError(f"SceneNNFrames {self.dir}: argument 'frame_step' must be >= 1")
        ids = [k for k in range(len(self._poses)) if self._depth_path(k).is_file()][::frame_step]
        self.ids = ids[:max_frames] if max_frames is not None else ids
        self.depth_shift = float(depth_shift)
        if self.ids:
            d = read_image(self._depth_path(self.ids[0]), "depth")
            self.height, self.width = d.shape[:2]
        else:
            self.width, self.height = 640, 480

    def _depth_path(self, k: int) -> Path:
        return self.dir / "depth" / f"depth{k + 1:05d}.png"

    def __len__(self) -> int:
        return len(self.ids)

    def pose(self, i: int) -> np.ndarray:
        k = self.ids[self._index(i)]
        return check_pose(self._poses[k], f"{self.traj_path} entry {k}")

    def frame(self, i: int) -> Frame:
        k = self.ids[self._index(i)]
        dpath = self._depth_path(k)
        d = read_image(dpath, "depth")
        if d.shape != (self.height, self.width):
            raise ValueError(f"{dpath}: field 'depth' size mismatch: got {d.shape[::-1]}, expected "
                             f"{(self.width, self.height)}")  # fmt: skip
        cpath = self.dir / "image" / f"image{k + 1:05d}.png"
        c = read_image(cpath, "color")
        if c.ndim != 3 or c.shape[2] < 3:
            raise ValueError(f"{cpath}: field 'color' must be an RGB image")
        c = c[..., :3]
        if c.shape[:2] != (self.height, self.width):
            c = np.array(Image.fromarray(c).resize((self.width, self.height), Image.BILINEAR))
        depth = d.astype(np.float32) / np.float32(self.depth_shift)
        return check_frame(Frame(c, depth), self.width, self.height, str(dpath))


def scenenn_names(root: str | Path) -> list[str]:
    """Scene ids under a SceneNN root (folders holding `<id>.ply`)."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root}: missing data set folder")
    return sorted(p.name for p in root.iterdir() if p.is_dir() and (p / f"{p.name}.ply").is_file())


def preprocess_scenenn_scene(scene_dir: str | Path, out_root: str | Path, params: CacheParams,
                             force: bool = False, intrinsic: np.ndarray | None = None) -> str:  # fmt: skip
    """Cache one SceneNN scene (mesh points + reconstructions when frames exist); `intrinsic`
    [3,3] overrides the Asus Xtion default (e.g. for Kinect v2 scenes)."""
    d = Path(scene_dir)
    out = Path(out_root) / d.name
    if not force and is_fresh(out, params):
        return "skipped"
    mesh = read_scenenn_mesh(d)
    seq = None
    if params.reconstruct and (d / "depth").is_dir():
        k = SCENENN_INTRINSIC if intrinsic is None else intrinsic
        seq = SceneNNFrames(d, intrinsic=k, frame_step=params.frame_step, max_frames=params.max_frames)
    tol = params.recon_config().label_tolerance * params.voxel_size
    build_scene_cache(out, mesh.to_scene(), params, seq, mesh.labeler(tol), {"source": str(d)})
    return "done"


def _one(name: str, root: str, out: str, params: CacheParams, force: bool, intrinsic) -> str:
    return preprocess_scenenn_scene(Path(root) / name, out, params, force, intrinsic)


def preprocess_scenenn(
    root: str | Path,
    out_root: str | Path,
    params: CacheParams | None = None,
    names: list[str] | None = None,
    workers: int = 1,
    force: bool = False,
    progress: bool = True,
    intrinsic: np.ndarray | None = None,
) -> BatchReport:
    """Cache every scene of a SceneNN root (or `names`), resumably; failures are reported."""
    params = params or CacheParams()
    names = names if names is not None else scenenn_names(root)
    fn = partial(_one, root=str(root), out=str(out_root), params=params, force=force, intrinsic=intrinsic)
    return run_batch(fn, names, workers, desc="preprocess SceneNN", progress=progress)
