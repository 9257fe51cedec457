"""Our rooms written in the ScanNet v2 layout (mesh, labels, segments, aggregation, scan
metadata, exported frames, split files), so that one reader serves real ScanNet and the
synthetic set; the layout is in :mod:`insconv.data.datasets.scannet`."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from PIL import Image

from insconv.data.datasets.ply import vertex_normals, write_ply
from insconv.data.datasets.scannet import read_scan_info, scan_files, write_matrix
from insconv.data.labels import (
    IGNORE_INDEX,
    SCANNET20_CLASSES,
    SCANNET20_COLORS,
    scannet20_to_nyu40,
)
from insconv.data.scene import (
    Frame,
    check_frame,
    check_intrinsic,
    check_pose,
)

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
        Image.fromarray(np.clip(np.rint(dm), 0, 65535).astype(np.uint16)).save(
            d / "depth" / f"{i}.png", compress_level=1)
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
