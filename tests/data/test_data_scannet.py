"""ScanNet v2 layout: writer -> reader round trips, label mapping, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from data.roomkit import CHAIR, TABLE, WALL, tiny_room, write_tiny_scan
from PIL import Image

from insconv.data.datasets.ply import read_ply, write_ply, write_scene_ply
from insconv.data.datasets.scannet import (
    LabelMap,
    ScanNetDataset,
    ScanNetFrames,
    read_scannet_mesh,
    read_split,
    scan_files,
)
from insconv.data.datasets.scannet_write import subdivide_faces, write_scannet_mesh, write_split
from insconv.data.labels import SCANNET20_CLASSES
from insconv.data.recon.tsdf import MeshLabeler


def test_scannet_mesh_roundtrip_equals_written(tmp_path):
    room = tiny_room(3)
    d = write_scannet_mesh(tmp_path / "scans" / "scene0003_00", room, "office")
    files = scan_files(d)
    for f in files.values():
        assert f.is_file(), f
    head = files["mesh"].read_bytes()[:400].decode("ascii", "replace")
    assert "format binary_little_endian 1.0" in head and "property uchar alpha" in head
    m = read_scannet_mesh(d)
    # faces keep their order; every corner carries its face's attributes
    assert len(m.faces) == len(room.faces)
    np.testing.assert_array_equal(m.vertices[m.faces], room.vertices[room.faces])
    np.testing.assert_array_equal(m.colors[m.faces], np.repeat(room.face_colors[:, None], 3, 1))
    np.testing.assert_array_equal(m.semantic[m.faces], np.repeat(room.face_semantic[:, None], 3, 1))
    np.testing.assert_array_equal(m.instance[m.faces], np.repeat(room.face_instance[:, None], 3, 1))
    agg = json.loads(files["aggregation"].read_text())
    labels = {g["objectId"] + 1: g["label"] for g in agg["segGroups"]}
    for inst, cls in room.instances.items():
        assert labels[inst] == SCANNET20_CLASSES[cls]
    seg = json.loads(files["segs"].read_text())["segIndices"]
    assert len(seg) == len(m.vertices)
    # a segment never mixes instances
    segs = np.asarray(seg)
    for s in np.unique(segs):
        assert len(np.unique(m.instance[segs == s])) == 1
    scene = m.to_scene()
    assert np.allclose(np.linalg.norm(scene.normals, axis=1), 1, atol=1e-5)


def test_subdivided_mesh_keeps_surface_and_labels(tmp_path):
    room = tiny_room(0)
    v, f, parent = subdivide_faces(room.vertices, room.faces, 0.3)
    tri = v[f].astype(np.float64)
    assert np.linalg.norm(tri - tri[:, [1, 2, 0]], axis=2).max() <= 0.3 + 1e-6
    t0 = room.vertices[room.faces].astype(np.float64)
    n0 = np.cross(t0[:, 1] - t0[:, 0], t0[:, 2] - t0[:, 0])
    n1 = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.isclose(np.linalg.norm(n0, axis=1).sum(), np.linalg.norm(n1, axis=1).sum(), rtol=1e-5)
    assert ((n1 * n0[parent]).sum(1) > -1e-9).all()  # winding kept
    d = write_scannet_mesh(tmp_path / "scans" / "scene0000_00", room, max_edge=0.3)
    m = read_scannet_mesh(d)
    assert len(m.vertices) > 3 * len(room.vertices)
    lab = MeshLabeler(room.vertices, room.faces, room.face_semantic, room.face_instance, tolerance=1e-3)
    cen = m.vertices[m.faces].mean(axis=1)
    sem, inst, dist = lab(cen)
    assert dist.max() < 1e-4
    # face centroids lie on the original surface, and their labels match the written ones
    agree = (m.semantic[m.faces[:, 0]] == sem) & (m.instance[m.faces[:, 0]] == inst)
    assert agree.mean() > 0.97  # centroids on shared box edges may pick the neighbour face


def test_frames_roundtrip(tmp_path):
    room, seq, d = write_tiny_scan(tmp_path, n=6)
    fr = ScanNetFrames(d)
    assert len(fr) == 6 and (fr.width, fr.height) == (80, 60) and fr.has_labels
    np.testing.assert_allclose(fr.intrinsic, seq.intrinsic, atol=1e-6)
    for i in range(6):
        np.testing.assert_allclose(fr.pose(i), seq.pose(i), atol=2e-6)
        a, b = fr.frame(i), seq.frame(i)
        assert np.abs(a.depth - b.depth).max() <= 0.0005 + 1e-6  # mm quantisation
        assert np.abs(a.color.astype(int) - b.color).mean() < 3  # jpeg
        np.testing.assert_array_equal(a.semantic, b.semantic)
        np.testing.assert_array_equal(a.instance, b.instance)
    for f in ("intrinsic_color.txt", "intrinsic_depth.txt", "extrinsic_color.txt", "extrinsic_depth.txt"):
        assert (d / "intrinsic" / f).is_file()
    info = (d / f"{d.name}.txt").read_text()
    assert "numDepthFrames = 6" in info and "axisAlignment" in info and "depthWidth = 80" in info
    sub = ScanNetFrames(d, frame_step=2, max_frames=2)
    assert sub.ids == [0, 2]


def test_dataset_splits_and_tsv_mapping(tmp_path):
    for i, name in enumerate(["scene0000_00", "scene0001_00"]):
        write_tiny_scan(tmp_path, name, seed=i, n=2)
    write_split(tmp_path, "train", ["scene0000_00"])
    write_split(tmp_path, "val", ["scene0001_00"])
    assert read_split(tmp_path, "val") == ["scene0001_00"]
    ds = ScanNetDataset(tmp_path, "train")
    assert ds.names == ["scene0000_00"] and ds.label_map is None
    base = ds.scene("scene0000_00")
    # with the tsv, semantics come from aggregation raw categories
    agg_path = scan_files(tmp_path / "scans" / "scene0000_00")["aggregation"]
    agg = json.loads(agg_path.read_text())
    for g in agg["segGroups"]:
        if g["label"] == "table":
            g["label"] = "office desk"
    agg_path.write_text(json.dumps(agg))
    (tmp_path / "scannetv2-labels.combined.tsv").write_text(
        "id\traw_category\tcategory\tcount\tnyu40id\tnyu40class\n"
        "1\twall\twall\t1\t1\twall\n2\tfloor\tfloor\t1\t2\tfloor\n3\tchair\tchair\t1\t5\tchair\n"
        "4\toffice desk\tdesk\t1\t14\tdesk\n5\tcabinet\tcabinet\t1\t3\tcabinet\n"
    )
    ds2 = ScanNetDataset(tmp_path, None)
    assert ds2.names == ["scene0000_00", "scene0001_00"] and ds2.label_map is not None
    s = ds2.scene("scene0000_00")
    desk = SCANNET20_CLASSES.index("desk")
    np.testing.assert_array_equal(s.semantic == desk, base.semantic == TABLE)
    np.testing.assert_array_equal(s.semantic == CHAIR, base.semantic == CHAIR)
    np.testing.assert_array_equal(s.instance, base.instance)
    assert (s.semantic[base.semantic == WALL] == WALL).all()
    assert ScanNetDataset(tmp_path, "train", use_tsv=False).label_map is None


def test_write_scene_ply_modes(tmp_path):
    room, _, d = write_tiny_scan(tmp_path, n=1)
    scene = read_scannet_mesh(d).to_scene()
    for mode in ("rgb", "semantic", "instance"):
        p = write_scene_ply(tmp_path / f"{mode}.ply", scene, mode)
        v = read_ply(p).elements["vertex"]
        np.testing.assert_array_equal(v["label"], scene.semantic)
        assert len(v["x"]) == len(scene)
    with pytest.raises(ValueError, match="mode"):
        write_scene_ply(tmp_path / "x.ply", scene, "depth")


# ------------------------------------------------------------------------------ bad input


@pytest.fixture
def scan(tmp_path):
    return write_tiny_scan(tmp_path, n=3)[2]


def test_missing_and_corrupt_ply(scan):
    f = scan_files(scan)["mesh"]
    data = f.read_bytes()
    f.write_bytes(data[: len(data) - 40])
    with pytest.raises(ValueError, match=rf"{f.name}.*element 'face' truncated"):
        read_scannet_mesh(scan)
    f.write_bytes(b"plx\n" + data[4:])
    with pytest.raises(ValueError, match=rf"{f.name}.*magic"):
        read_scannet_mesh(scan)
    f.write_bytes(data.replace(b"property float x", b"property flot x"))
    with pytest.raises(ValueError, match=rf"{f.name}.*unknown type 'flot'.*'x'"):
        read_scannet_mesh(scan)
    f.unlink()
    with pytest.raises(ValueError, match=rf"{f.name}: missing file"):
        read_scannet_mesh(scan)


def test_label_ids_out_of_range(scan):
    f = scan_files(scan)["labels"]
    ply = read_ply(f)
    v = dict(ply.elements["vertex"])
    v["label"] = v["label"].copy()
    v["label"][3] = 77
    write_ply(f, v, ply.elements["face"]["vertex_indices"])
    with pytest.raises(ValueError, match=rf"{f.name}: field 'label' has NYU40 id 77"):
        read_scannet_mesh(scan)


def test_corrupt_json(scan):
    files = scan_files(scan)
    files["segs"].write_text('{"segIndices": [1, 2')
    with pytest.raises(ValueError, match=rf"{files['segs'].name}: invalid JSON"):
        read_scannet_mesh(scan)
    files["segs"].write_text('{"segIndices": [1, 2]}')
    with pytest.raises(ValueError, match=rf"{files['segs'].name}: field 'segIndices' has 2 entries"):
        read_scannet_mesh(scan)
    files["segs"].write_text("{}")
    with pytest.raises(ValueError, match="missing field 'segIndices'"):
        read_scannet_mesh(scan)


def test_corrupt_aggregation(scan):
    f = scan_files(scan)["aggregation"]
    f.write_text(json.dumps({"segGroups": [{"objectId": 0, "segments": [0]}]}))
    with pytest.raises(ValueError, match=rf"{f.name}: segGroups\[0\] needs fields"):
        read_scannet_mesh(scan)
    f.write_text(json.dumps({"sceneId": "x"}))
    with pytest.raises(ValueError, match=rf"{f.name}: missing field 'segGroups'"):
        read_scannet_mesh(scan)
    f.write_text(json.dumps({"segGroups": [{"objectId": 0, "segments": [0, 987654], "label": "chair"}]}))
    with pytest.raises(ValueError, match=rf"{f.name}: segGroups\[0\] field 'segments' names segment ids not in "
                                         rf".*segs\.json: \[987654\]"):  # fmt: skip
        read_scannet_mesh(scan)


def test_bad_tsv(tmp_path):
    p = tmp_path / "scannetv2-labels.combined.tsv"
    p.write_text("id\traw_category\tnyu40id\n1\twall\t55\n")
    with pytest.raises(ValueError, match=r"line 2: field 'nyu40id' = 55 outside 0..40"):
        LabelMap.read(p)
    p.write_text("id\traw\tnyu40id\n")
    with pytest.raises(ValueError, match="missing column 'raw_category'"):
        LabelMap.read(p)


def test_bad_frames(scan):
    fr = ScanNetFrames(scan)
    dp = scan / "depth" / "1.png"
    Image.fromarray(np.zeros((30, 40), np.uint16)).save(dp)
    with pytest.raises(ValueError, match=r"1\.png: field 'depth' size mismatch: got 40x30, expected 80x60"):
        fr.frame(1)
    dp.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(ValueError, match=r"1\.png: field 'depth' is not a readable image"):
        fr.frame(1)
    (scan / "color" / "2.jpg").unlink()
    with pytest.raises(ValueError, match=r"2\.jpg: missing file"):
        fr.frame(2)
    pose = scan / "pose" / "0.txt"
    pose.write_text("-inf -inf -inf -inf\n" * 4)
    with pytest.raises(ValueError, match=r"0\.txt: field 'pose' contains non-finite values"):
        ScanNetFrames(scan).pose(0)
    assert ScanNetFrames(scan).ids == [0, 1, 2]  # listed: the readers skip it and count it
    pose.write_text("1 0 0\n")
    with pytest.raises(ValueError, match=r"0\.txt: field 'pose' must have 4x4 values"):
        ScanNetFrames(scan).pose(0)
    (scan / "pose" / "2.txt").unlink()  # a frame whose pose file is missing is listed, and fails when read
    assert ScanNetFrames(scan).ids == [0, 1, 2]
    with pytest.raises(ValueError, match=r"pose/2\.txt: missing file"):
        ScanNetFrames(scan).pose(2)
    (scan / "intrinsic" / "intrinsic_depth.txt").write_text("a b c")
    with pytest.raises(ValueError, match=r"intrinsic_depth\.txt: field 'intrinsic' is not numeric"):
        ScanNetFrames(scan)


def test_frames_are_listed_from_every_frame_folder(scan):
    """A frame with only some of its files is listed (and reported when read), never dropped
    silently; the size comes from the first frame that has a depth image."""
    (scan / "pose" / "0.txt").unlink()
    (scan / "depth" / "0.png").unlink()
    (scan / f"{scan.name}.txt").unlink(missing_ok=True)
    fr = ScanNetFrames(scan)
    assert fr.ids == [0, 1, 2] and (fr.width, fr.height) == (80, 60)
    with pytest.raises(ValueError, match=r"pose/0\.txt: missing file"):
        fr.pose(0)
    with pytest.raises(ValueError, match=r"depth/0\.png: missing file"):
        fr.frame(0)
    assert fr.frame(1).depth.shape == (60, 80)


def test_bad_frame_labels(scan):
    lp = scan / "label-filt" / "0.png"
    Image.fromarray(np.full((60, 80), 99, np.uint16)).save(lp)
    with pytest.raises(ValueError, match=r"0\.png: field 'label' has NYU40 id 99"):
        ScanNetFrames(scan).frame(0)


def test_missing_split_and_scan(tmp_path):
    with pytest.raises(ValueError, match="scannetv2_val.txt: missing split file"):
        read_split(tmp_path, "val")
    (tmp_path / "scans").mkdir()
    ds = ScanNetDataset(tmp_path)
    with pytest.raises(ValueError, match="scene0009_00: missing scan folder"):
        ds.mesh("scene0009_00")
